"""Checking observations and planning the request slice, mirroring
`samtm_shm_schemas::payload::RequestLayout::plan`: per view its RGB8 image then its optional
class-label map, then proprio at a 4-byte aligned offset, then the task bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .errors import InvalidInput, UnknownSession


@dataclass
class ViewInput:
    """One checked view, ready to be copied into shared memory."""

    key: str
    role: int
    width: int
    height: int
    rgb: np.ndarray  # C-contiguous uint8 HxWx3
    seg: np.ndarray | None  # C-contiguous uint8 HxW


@dataclass
class ViewOffsets:
    image_offset: int
    seg_offset: int  # -1 when the view has no segmentation


@dataclass
class RequestPlan:
    views: list[ViewOffsets]
    proprio_offset: int
    task_offset: int
    total_len: int


def _as_array(value: Any) -> np.ndarray:
    # torch tensors (CPU) expose __array__; .numpy() avoids a copy for them as well.
    if hasattr(value, "detach") and hasattr(value, "numpy"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _labels(seg: Any, key: str, h: int, w: int) -> np.ndarray:
    arr = _as_array(seg)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.shape != (h, w):
        raise InvalidInput(f"segmentation {key!r}: shape {arr.shape}, expected ({h}, {w}) like its image")
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.integer) or arr.size and (arr.min() < 0 or arr.max() > 255):
            raise InvalidInput(f"segmentation {key!r}: class labels must be integers 0..255 (got {arr.dtype})")
        arr = arr.astype(np.uint8)  # one copy, only for non-u8 label maps
    return np.ascontiguousarray(arr)


def prepare_views(
    images: Mapping[str, Any],
    segmentation: Mapping[str, Any] | None,
    view_roles: Mapping[str, str],
    roles: Mapping[str, int],
    limits: Mapping[str, int],
) -> list[ViewInput]:
    """Checks the observation and orders the views by role (external first, as checkpoints list them)."""
    if not images:
        raise InvalidInput("at least one image is required")
    if len(images) > limits["max_views"]:
        raise InvalidInput(f"{len(images)} views; at most {limits['max_views']}")
    segmentation = dict(segmentation or {})
    unknown = set(segmentation) - set(images)
    if unknown:
        raise InvalidInput(f"segmentation for views without an image: {sorted(unknown)}")
    role_by_name = {name.lower(): value for name, value in roles.items()}
    out = []
    for key, image in images.items():
        role_name = view_roles.get(key, key)
        role = role_by_name.get(str(role_name).lower())
        if role is None:
            raise InvalidInput(
                f"view {key!r}: unknown role {role_name!r}; use one of {sorted(role_by_name)} "
                "or map the view name with Client(views={name: role})"
            )
        rgb = _as_array(image)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InvalidInput(f"image {key!r}: expected HxWx3 uint8, got shape {rgb.shape} {rgb.dtype}")
        h, w = rgb.shape[:2]
        if not (1 <= w <= limits["max_width"] and 1 <= h <= limits["max_height"]):
            raise InvalidInput(f"image {key!r}: {w}x{h} outside 1x1..{limits['max_width']}x{limits['max_height']}")
        rgb = np.ascontiguousarray(rgb)
        seg = _labels(segmentation[key], key, h, w) if key in segmentation else None
        out.append(ViewInput(key, role, w, h, rgb, seg))
    out.sort(key=lambda v: v.role)
    return out


def require_episode(episode_start: bool, in_episode: bool) -> None:
    """A step outside an episode is refused before anything is sent."""
    if not episode_start and not in_episode:
        raise UnknownSession(
            "no episode in progress on this client (never started, or lost after a service "
            "error): pass episode_start=True"
        )


def prepare_proprio(proprio: Any, limits: Mapping[str, int]) -> np.ndarray:
    """The proprio vector as contiguous little-endian f32, checked."""
    arr = np.ascontiguousarray(np.asarray(proprio, dtype="<f4").reshape(-1))
    if arr.size > limits["max_proprio"]:
        raise InvalidInput(f"{arr.size} proprio values; at most {limits['max_proprio']}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInput("proprio contains NaN or infinity")
    return arr


def prepare_model_name(model: str | None, limits: Mapping[str, int]) -> bytes:
    """A model name for an episode start as its UTF-8 bytes (b"": the service's default)."""
    name = (model or "").encode("utf-8")
    if len(name) >= limits["model_name_len"] or b"\0" in name:
        raise InvalidInput(f"model name {model!r}: at most {limits['model_name_len'] - 1} bytes, no NUL")
    return name


def prepare_embedding(task: Any) -> np.ndarray:
    """A task embedding as contiguous little-endian f32, checked."""
    emb = np.ascontiguousarray(np.asarray(task, dtype="<f4").reshape(-1))
    if not np.all(np.isfinite(emb)):
        raise InvalidInput("task embedding contains NaN or infinity")
    return emb


def plan_request(views: list[ViewInput], proprio_len: int, task_len: int) -> RequestPlan:
    """Byte offsets of every part of the request slice."""
    offsets = []
    at = 0
    for v in views:
        image_offset = at
        at += v.width * v.height * 3
        seg_offset = -1
        if v.seg is not None:
            seg_offset = at
            at += v.width * v.height
        offsets.append(ViewOffsets(image_offset, seg_offset))
    proprio_offset = (at + 3) // 4 * 4
    task_offset = proprio_offset + 4 * proprio_len
    return RequestPlan(offsets, proprio_offset, task_offset, task_offset + task_len)
