"""The Python episode writer: round trip, validation, and (when SAMTM_DATASET_CHECK names the
Rust `samtm-dataset-check` binary) that Rust reads what Python wrote."""
import os
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import samtm_episode as se  # noqa: E402

H, W, T = 12, 16, 4


def meta(actions=True):
    return {
        "task": "Synthetic-v0", "instruction": "move the square", "seed": 1, "control_hz": 20.0,
        "views": [{"name": "ext", "role": "external", "width": W, "height": H}],
        "classes": [{"label": 1, "name": "square", "prompt": "red square"}],
        "proprio_names": ["x", "y"],
        "action_space": {"control_mode": "delta", "names": ["dx"], "low": [-1.0], "high": [1.0]} if actions else None,
        "success": True, "num_steps": 0, "source": "synthetic",
    }


def write(path, actions=True, shift=0.0):
    """A 3x3 square moving right; its 9 pixel centres are tracked (shifted by `shift` px)."""
    w = se.EpisodeWriter(meta(actions), {"ext": np.ones(9, np.uint8)})
    for t in range(T):
        seg = np.zeros((H, W), np.uint8)
        seg[4:7, 2 + t:5 + t] = 1
        rgb = np.repeat(seg[..., None] * 200, 3, axis=2).astype(np.uint8)
        rows, cols = np.nonzero(seg)
        pts = np.stack([(cols + 0.5 + shift) / W, (rows + 0.5) / H], 1)
        frame = {"rgb": rgb, "seg": seg, "points": pts, "visible": np.ones(9, np.uint8)}
        w.push_step({"ext": frame}, proprio=[t, 0.0], action=[1.0] if actions else None)
    return w.finish(path)


def test_round_trip(tmp_path):
    p = tmp_path / "ep.safetensors"
    m = write(p)
    assert m["num_steps"] == T
    assert os.listdir(tmp_path) == ["ep.safetensors"]  # no temporary left
    meta_back, tensors = se.read_episode(p)
    assert meta_back == m
    assert tensors["obs/ext/rgb"].shape == (T, H, W, 3)
    assert tensors["tracks/ext/points"].dtype == np.float32
    assert tensors["actions"].shape == (T, 1)


def test_validation_names_the_field(tmp_path):
    tensors = se.read_episode(write(tmp_path / "a.safetensors") and tmp_path / "a.safetensors")[1]
    bad = dict(tensors)
    bad["obs/ext/seg"] = bad["obs/ext/seg"].copy()
    bad["obs/ext/seg"][0, 0, 0] = 7
    with pytest.raises(se.EpisodeFormatError, match="obs/ext/seg"):
        se.write_episode(tmp_path / "b.safetensors", dict(meta(), num_steps=T), bad)
    assert not os.path.exists(tmp_path / "b.safetensors")
    missing = {k: v for k, v in tensors.items() if k != "proprio"}
    with pytest.raises(se.EpisodeFormatError, match="proprio"):
        se.write_episode(tmp_path / "c.safetensors", dict(meta(), num_steps=T), missing)
    with pytest.raises(se.EpisodeFormatError, match="actions"):
        se.write_episode(tmp_path / "d.safetensors", dict(meta(False), num_steps=T), tensors)


CHECK = os.environ.get("SAMTM_DATASET_CHECK")


@pytest.mark.skipif(not CHECK, reason="SAMTM_DATASET_CHECK (the Rust checker) not given")
def test_rust_reads_python_files_and_the_mask_check_can_fail(tmp_path):
    good, shifted, free = tmp_path / "good.safetensors", tmp_path / "shifted.safetensors", tmp_path / "free.safetensors"
    write(good)
    write(shifted, shift=3.0)  # every point lands 3 px right of its pixel: off the square
    write(free, actions=False)
    ok = subprocess.run([CHECK, str(good), str(free), "--require-on-mask", "square=0.8"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "steps 4" in ok.stdout and "on own mask 1.000" in ok.stdout
    assert "actions none" in ok.stdout
    bad = subprocess.run([CHECK, str(shifted), "--require-on-mask", "square=0.8"], capture_output=True, text=True)
    assert bad.returncode != 0
    assert "FAIL" in bad.stderr


def test_trim_keeps_a_valid_episode(tmp_path):
    import trim_episode

    src, dst = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    write(src)
    m = trim_episode.trim(str(src), str(dst), start=1, stop=3, point_stride=2)
    assert m["num_steps"] == 2 and m["success"] is False
    meta, tensors = se.read_episode(dst)
    assert tensors["tracks/ext/points"].shape == (2, 5, 2)
    assert tensors["tracks/ext/class"].shape == (5,)
    assert tensors["proprio"][0, 0] == 1.0
