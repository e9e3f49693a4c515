"""Python writer/reader of samtm episode files (the format of docs/dataset.md).

One safetensors file per episode; the Rust reader is `samtm_dataset::Episode` (and the CLI
`samtm-dataset-check`). This module depends only on numpy and safetensors.

    w = EpisodeWriter(meta, track_classes={"base_camera": cls_u8_P, ...})
    w.push_step({"base_camera": dict(rgb=..., seg=..., points=..., visible=...), ...},
                proprio=..., action=...)          # action=None for action-free episodes
    w.finish("ep.safetensors")                    # atomic: tmp + fsync + rename
"""
from __future__ import annotations

import json
import os
import re

import numpy as np
from safetensors.numpy import load_file, save_file

FORMAT_NAME = "samtm-episode"
FORMAT_VERSION = 1
_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


class EpisodeFormatError(ValueError):
    """An episode does not follow the format; the message names the field."""


def tensor_names(view: str) -> dict:
    return {
        "rgb": f"obs/{view}/rgb",
        "seg": f"obs/{view}/seg",
        "points": f"tracks/{view}/points",
        "visible": f"tracks/{view}/visible",
        "class": f"tracks/{view}/class",
    }


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise EpisodeFormatError(msg)


def validate(meta: dict, tensors: dict) -> None:
    """Light mirror of the Rust validation (the Rust reader is the authority)."""
    t = meta["num_steps"]
    _check(t >= 1, "meta.num_steps must be >= 1")
    _check(len(meta["views"]) >= 1, "meta.views must not be empty")
    labels = {c["label"] for c in meta["classes"]}
    _check(0 not in labels, "meta.classes: label 0 is background")
    table = np.zeros(256, bool)
    table[list(labels)] = True
    expected = set()

    def get(name, dtype, shape):
        expected.add(name)
        _check(name in tensors, f"missing tensor {name!r}")
        a = tensors[name]
        _check(a.dtype == dtype, f"tensor {name!r} has dtype {a.dtype}, expected {np.dtype(dtype)}")
        _check(tuple(a.shape) == tuple(shape), f"tensor {name!r} has shape {a.shape}, expected {shape}")
        return a

    for v in meta["views"]:
        _check(bool(_NAME.match(v["name"])), f"meta.views[].name {v['name']!r} is not [A-Za-z0-9_-]+")
        n = tensor_names(v["name"])
        h, w = v["height"], v["width"]
        get(n["rgb"], np.uint8, (t, h, w, 3))
        seg = get(n["seg"], np.uint8, (t, h, w))
        bad = (seg != 0) & ~table[seg]
        _check(not bad.any(), f"tensor {n['seg']!r} has labels outside the class table")
        _check(n["class"] in tensors, f"missing tensor {n['class']!r}")
        p = tensors[n["class"]].shape[0]
        cls = get(n["class"], np.uint8, (p,))
        # 0: tracked background points (a moving camera's table).
        _check(bool(((cls == 0) | table[cls]).all()), f"tensor {n['class']!r} has labels outside the class table")
        pts = get(n["points"], np.float32, (t, p, 2))
        _check(bool(np.isfinite(pts).all()), f"tensor {n['points']!r} is not finite")
        vis = get(n["visible"], np.uint8, (t, p))
        _check(bool((vis <= 1).all()), f"tensor {n['visible']!r} must be 0/1")
    prop = get("proprio", np.float32, (t, len(meta["proprio_names"])))
    _check(bool(np.isfinite(prop).all()), "tensor 'proprio' is not finite")
    space = meta.get("action_space")
    if space is not None:
        act = get("actions", np.float32, (t, len(space["names"])))
        _check(bool(np.isfinite(act).all()), "tensor 'actions' is not finite")
    else:
        _check("actions" not in tensors, "tensor 'actions' present but meta.action_space is null")
    if "task_embedding" in tensors:
        expected.add("task_embedding")
        e = tensors["task_embedding"]
        _check(e.dtype == np.float32 and e.ndim == 1, "tensor 'task_embedding' must be f32 (E)")
    extra = sorted(set(tensors) - expected)
    _check(not extra, f"unexpected tensor {extra[:1]}")


def write_episode(path: str, meta: dict, tensors: dict) -> None:
    """Validates and writes atomically: `.<name>.tmp-<pid>` in the same folder, then rename."""
    validate(meta, tensors)
    path = os.fspath(path)
    folder, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(folder, f".{name}.tmp-{os.getpid()}")
    header = {"format": FORMAT_NAME, "version": str(FORMAT_VERSION), "meta": json.dumps(meta)}
    try:
        save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, tmp, metadata=header)
        os.chmod(tmp, 0o644)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_episode(path: str) -> tuple[dict, dict]:
    """(meta, tensors) of an episode file, validated."""
    from safetensors import safe_open

    with safe_open(os.fspath(path), framework="numpy") as f:
        header = f.metadata() or {}
    _check(header.get("format") == FORMAT_NAME, f"{path}: __metadata__.format is not {FORMAT_NAME!r}")
    _check(header.get("version") == str(FORMAT_VERSION), f"{path}: unsupported version {header.get('version')!r}")
    meta = json.loads(header["meta"])
    tensors = load_file(os.fspath(path))
    validate(meta, tensors)
    return meta, tensors


class EpisodeWriter:
    """Accumulates steps; `finish` writes the file. `meta` follows docs/dataset.md
    (num_steps is filled in by finish)."""

    def __init__(self, meta: dict, track_classes: dict):
        self.meta = dict(meta)
        self.views = [v["name"] for v in meta["views"]]
        _check(set(track_classes) == set(self.views), "track_classes must have one entry per view")
        self.track_classes = {k: np.asarray(v, np.uint8) for k, v in track_classes.items()}
        self.frames = {v: {"rgb": [], "seg": [], "points": [], "visible": []} for v in self.views}
        self.proprio, self.actions = [], []
        self.task_embedding = None

    @property
    def num_steps(self) -> int:
        return len(self.proprio)

    def set_task_embedding(self, embedding) -> None:
        self.task_embedding = np.asarray(embedding, np.float32)

    def push_step(self, frames: dict, proprio, action=None) -> None:
        has_space = self.meta.get("action_space") is not None
        _check((action is not None) == has_space, "action must be given exactly when meta.action_space is set")
        for v in self.views:
            f = frames[v]
            p = len(self.track_classes[v])
            pts = np.asarray(f["points"], np.float32).reshape(p, 2)
            vis = np.asarray(f["visible"], np.uint8).reshape(p)
            self.frames[v]["rgb"].append(np.asarray(f["rgb"], np.uint8))
            self.frames[v]["seg"].append(np.asarray(f["seg"], np.uint8))
            self.frames[v]["points"].append(pts)
            self.frames[v]["visible"].append(vis)
        self.proprio.append(np.asarray(proprio, np.float32).reshape(-1))
        if action is not None:
            self.actions.append(np.asarray(action, np.float32).reshape(-1))

    def finish(self, path: str) -> dict:
        self.meta["num_steps"] = self.num_steps
        tensors = {}
        for v in self.views:
            n = tensor_names(v)
            for key in ("rgb", "seg", "points", "visible"):
                tensors[n[key]] = np.stack(self.frames[v][key])
            tensors[n["class"]] = self.track_classes[v]
        tensors["proprio"] = np.stack(self.proprio).astype(np.float32)
        if self.actions:
            tensors["actions"] = np.stack(self.actions).astype(np.float32)
        if self.task_embedding is not None:
            tensors["task_embedding"] = self.task_embedding
        write_episode(path, self.meta, tensors)
        return self.meta
