"""tools/convert_atm_checkpoint.py on fixture-size official-format .ckpt files.

Run: ~/.cache/samtm/venv/bin/python -m pytest -q tools/reference/test_converter.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
from safetensors.torch import load_file  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import convert_atm_checkpoint as conv  # noqa: E402
from samtm_ref import TrackPolicy  # noqa: E402
from samtm_ref.checkpoint import load_checkpoint  # noqa: E402
from samtm_ref.config import planner_from_dict, policy_from_dict  # noqa: E402
from samtm_ref.export import load_exported  # noqa: E402
from samtm_ref.rollout import policy_outputs  # noqa: E402

CASE = HERE.parents[1] / "models" / "tests" / "fixtures" / "policy_atm"
ALIAS = "extra_encoder.proprio_mlp.0."
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    """The policy_atm fixture as official files: policy.ckpt (nested under 'state_dict', int64 BN
    counters, the alias) and planner.ckpt in bf16."""
    d = tmp_path_factory.mktemp("official")
    spec = json.loads((CASE / "spec.json").read_text())
    model = TrackPolicy(policy_from_dict(spec["policy"]), planner_from_dict(spec["planner"]))
    load_exported(model, load_file(str(CASE / "weights.safetensors")))
    sd = dict(model.state_dict())
    assert sd["image_encoders.0.bn.num_batches_tracked"].dtype == torch.int64
    for p in ("weight", "bias"):
        sd[ALIAS + p] = sd[f"extra_encoder.encoders.1.0.{p}"]
    torch.save({"state_dict": sd, "epoch": 3}, d / "policy.ckpt")
    torch.save({k: v.to(torch.bfloat16) for k, v in model.track.state_dict().items()}, d / "planner.ckpt")
    (d / "dims.json").write_text(json.dumps(spec))
    return d, sd


def run(args):
    return conv.main([str(a) for a in args])


def test_round_trip_reproduces_fixture_outputs(official, tmp_path):
    d, _ = official
    out = tmp_path / "ckpt"
    assert run(["--policy", d / "policy.ckpt", "--dims", d / "dims.json", "--out", out]) == 0
    cfg, _planner, policy = load_checkpoint(out)
    assert (cfg["format"], cfg["version"], cfg["preset"], cfg["variant"], cfg["chunk"]) == ("samtm-checkpoint", 1, "atm", "atm", 1)
    assert cfg["normalization"]["actions"]["std"] == [1.0] * 7 and cfg["sampling"]["mode"] == "grid"
    pol = load_file(str(out / "policy.safetensors"))
    assert not any(k.startswith(("track.", ALIAS)) or k.endswith("num_batches_tracked") for k in pol)
    assert "language_encoder_spatial.projection.0.weight" in pol and all(v.dtype == torch.float32 for v in pol.values())
    io = load_file(str(CASE / "io.safetensors"))
    got = policy_outputs(policy, {k: v for k, v in io.items() if not k.startswith(("tracks_", "actions"))})
    assert max((got[k] - io[k]).abs().max().item() for k in got) < 1e-5  # fixtures were made with 2 threads


def test_planner_file_wins_and_bf16_is_upcast(official, tmp_path):
    d, sd = official
    out = tmp_path / "ckpt"
    assert run(["--planner", d / "planner.ckpt", "--policy", d / "policy.ckpt", "--dims", d / "dims.json", "--out", out]) == 0
    pl = load_file(str(out / "planner.safetensors"))
    w = sd["track.track_decoder.weight"]
    assert pl["track_decoder.weight"].dtype == torch.float32
    assert torch.equal(pl["track_decoder.weight"], w.to(torch.bfloat16).float())
    assert not torch.equal(pl["track_decoder.weight"], w)


def test_errors_name_key_and_shapes(official, tmp_path, capsys):
    d, sd = official
    bad = dict(sd)
    bad["spatial_downsample.weight"] = torch.zeros(3, 5)
    del bad["policy_head.net.4.bias"]
    torch.save(bad, tmp_path / "bad.ckpt")
    assert run(["--policy", tmp_path / "bad.ckpt", "--dims", d / "dims.json", "--out", tmp_path / "o"]) == 2
    err = capsys.readouterr().err
    assert "spatial_downsample.weight: shape (3, 5), expected (16, 32)" in err
    assert "missing key policy_head.net.4.bias" in err
    assert not (tmp_path / "o").exists() and not list(tmp_path.glob(".o.*"))


def test_alias_must_really_alias(official, tmp_path, capsys):
    d, sd = official
    bad = dict(sd)
    bad[ALIAS + "bias"] = sd[ALIAS + "bias"] + 1.0
    torch.save(bad, tmp_path / "bad.ckpt")
    assert run(["--policy", tmp_path / "bad.ckpt", "--dims", d / "dims.json", "--out", tmp_path / "o"]) == 2
    assert "expected to alias extra_encoder.encoders.1.0.bias" in capsys.readouterr().err


def test_no_planner_anywhere_and_existing_out(official, tmp_path, capsys):
    d, sd = official
    torch.save({k: v for k, v in sd.items() if not k.startswith("track.")}, tmp_path / "p.ckpt")
    assert run(["--policy", tmp_path / "p.ckpt", "--dims", d / "dims.json", "--out", tmp_path / "o"]) == 2
    assert "no track.* planner" in capsys.readouterr().err
    out = tmp_path / "ckpt"
    args = ["--policy", d / "policy.ckpt", "--dims", d / "dims.json", "--out", out]
    assert run(args) == 0
    assert run(args) == 2 and "exists" in capsys.readouterr().err
    assert run(args + ["--force"]) == 0 and (out / "config.json").is_file()
