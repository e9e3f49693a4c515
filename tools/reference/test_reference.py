"""Checks of the reference implementation: parameter counts at full ATM size, internal consistency,
the committed fixtures reproduce, and the fixtures are sensitive to each documented quirk.

Run: ~/.cache/samtm/venv/bin/python -m pytest -q tools/reference/test_reference.py
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
from safetensors.torch import load_file  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from samtm_ref import ATM_BC_POLICY, ATM_PLANNER, ATM_POLICY, TrackPlanner, TrackPolicy  # noqa: E402
from samtm_ref import layers  # noqa: E402
from samtm_ref.config import planner_from_dict, policy_from_dict  # noqa: E402
from samtm_ref.export import load_exported  # noqa: E402

FIXTURES = Path(__file__).resolve().parents[2] / "models" / "tests" / "fixtures"
torch.set_num_threads(1)  # tiny models: threads only add contention


def n_params(params):
    return sum(p.numel() for p in params)


def test_planner_parameter_counts_match_atm():
    with torch.device("meta"):  # shapes only
        m = TrackPlanner(ATM_PLANNER)
    assert n_params(m.parameters()) == 13_032_200
    assert n_params(p for p in m.parameters() if p.requires_grad) == 13_007_624


@pytest.mark.parametrize("dims", [ATM_POLICY, ATM_BC_POLICY])
def test_policy_trainable_parameters_match_atm(dims):
    with torch.device("meta"):
        m = TrackPolicy(dims, ATM_PLANNER)
        planner_keys = len(TrackPlanner(ATM_PLANNER).state_dict())
    assert n_params(p for p in m.parameters() if p.requires_grad) == 8_904_679
    keys = m.state_dict().keys()
    assert "track_patch_pos_embed" in keys and m.track_patch_pos_embed.shape == (1, 2, 112)
    assert "temporal_position_encoding_fn.inv_freq" in keys
    assert sum(1 for k in keys if k.startswith("track.")) == planner_keys


def test_img_embed_is_column_then_row_sincos():
    t = layers.sincos_2d(384, 8)
    r, c = 3, 5
    tok = t[r * 8 + c]
    assert math.isclose(tok[0].item(), math.sin(c), abs_tol=1e-6)
    assert math.isclose(tok[96].item(), math.cos(c), abs_tol=1e-6)
    assert math.isclose(tok[192].item(), math.sin(r), abs_tol=1e-6)
    w1 = 1 / 10000 ** (1 / 96)
    assert math.isclose(tok[193].item(), math.sin(r * w1), abs_tol=1e-6)


def test_mqa_equals_sdpa_with_shared_heads():
    torch.manual_seed(0)
    att = layers.MultiQueryAttention(32, 4, 8, 0.0).eval()
    x = torch.randn(2, 5, 32)
    q = att.to_q(att.norm(x)).reshape(2, 5, 4, 8).transpose(1, 2)
    k, v = att.to_kv(x).chunk(2, -1)
    o = torch.nn.functional.scaled_dot_product_attention(
        q, k[:, None].expand(2, 4, 5, 8), v[:, None].expand(2, 4, 5, 8)
    )
    want = att.to_out(o.transpose(1, 2).reshape(2, 5, 32))
    assert torch.allclose(att(x), want, atol=1e-5)


def load_case(name):
    d = FIXTURES / name
    spec = json.loads((d / "spec.json").read_text())
    pd = planner_from_dict(spec["planner"])
    model = TrackPlanner(pd) if name == "planner" else TrackPolicy(policy_from_dict(spec["policy"]), pd)
    load_exported(model, load_file(str(d / "weights.safetensors")))
    return model.eval(), load_file(str(d / "io.safetensors"))


def run_policy(model, io):
    d = model.dims
    v, g = d.num_views, len(d.proprio_dims)
    steps, b = io["images_v0"].shape[:2]
    pts = [io[f"points_v{i}"] for i in range(v)]
    hist, acts = model.empty_history(b), []
    for s in range(steps):
        a, hist, _ = model.step(
            [io[f"images_v{i}"][s] for i in range(v)], pts, [io[f"proprio_{j}"][s] for j in range(g)], io["task"], hist
        )
        acts.append(a)
    return torch.stack(acts)


def test_planner_fixture_reproduces():
    model, io = load_case("planner")
    with torch.no_grad():
        tracks, recon = model(io["image"], io["points"], io["task"])
    assert (tracks - io["tracks"]).abs().max() < 1e-5
    assert (recon - io["recon"]).abs().max() < 1e-5


@pytest.mark.parametrize("name", ["policy_atm", "policy_bc", "policy_chunk"])
def test_policy_fixture_reproduces_and_window_matches_steps(name):
    model, io = load_case(name)
    acts = run_policy(model, io)
    assert (acts - io["actions"]).abs().max() < 1e-5
    # The batch forward's newest step is the step-wise output of the last step (before the clamp).
    last = io["actions_window"][:, -1]
    inside = last.abs() < 1
    assert inside.any() and (~inside).sum() < inside.sum()
    assert (last[inside] - io["actions"][-1][inside]).abs().max() < 1e-5
    # Window outputs for earlier steps differ from the step-wise ones: history truncation matters.
    assert (io["actions_window"][:, 0] - io["actions"][1]).abs().max() > 1e-3


def mutated_planner_tracks(model, io, patch):
    with patch:
        with torch.no_grad():
            return model(io["image"], io["points"], io["task"])[0]


class _Patch:
    def __init__(self, obj, name, value):
        self.obj, self.name, self.value = obj, name, value

    def __enter__(self):
        self.old = getattr(self.obj, self.name)
        setattr(self.obj, self.name, self.value)

    def __exit__(self, *exc):
        setattr(self.obj, self.name, self.old)


def test_planner_fixture_detects_kv_from_normalised_input():
    model, io = load_case("planner")

    def kv_on_norm(self, x):
        b, n, _ = x.shape
        h = self.norm(x)
        q = self.to_q(h).reshape(b, n, self.heads, self.head_dim).transpose(1, 2)
        k, v = self.to_kv(h).chunk(2, dim=-1)
        a = (q @ k.unsqueeze(1).transpose(-1, -2) * self.head_dim**-0.5).softmax(-1)
        return self.to_out((a @ v.unsqueeze(1)).transpose(1, 2).reshape(b, n, -1))

    tracks = mutated_planner_tracks(model, io, _Patch(layers.MultiQueryAttention, "forward", kv_on_norm))
    assert (tracks - io["tracks"]).abs().max() > 1e-2


def policy_diff(name, patch, _cache={}):
    if name not in _cache:
        _cache[name] = load_case(name)
    model, io = _cache[name]  # every patch restores what it changed
    with patch(model):
        acts = run_policy(model, io)
    return (acts - io["actions"]).abs().max().item()


class _Swap:
    """Temporarily replace a tensor in the model's state (in place)."""

    def __init__(self, tensor, value):
        self.tensor, self.value = tensor, value

    def __enter__(self):
        self.old = self.tensor.detach().clone()
        with torch.no_grad():
            self.tensor.copy_(self.value)

    def __exit__(self, *exc):
        with torch.no_grad():
            self.tensor.copy_(self.old)


@pytest.mark.parametrize("name", ["policy_atm", "policy_bc"])
def test_policy_fixtures_detect_quirks(name):
    def base10000(m):
        dt = m.dims.temporal_width
        inv = 1.0 / (10000.0 ** (torch.arange(0, dt, 2, dtype=torch.float32) / dt))
        return _Swap(m.temporal_position_encoding_fn.inv_freq, inv)

    def no_causal_mask(m):
        return _Patch(sys.modules[TrackPolicy.__module__], "block_causal_mask", lambda s, k: None)

    def modality_interleaved(m):
        orig = m.modality_index

        def wrong(n_img, n_trk):
            idx = orig(n_img, n_trk).clone()
            v = m.dims.num_views
            idx[n_img : n_img + n_trk] = v + torch.arange(n_trk) % v  # per view instead of blocks
            return idx

        return _Patch(m, "modality_index", wrong)

    def eval_bn_as_identity(m):
        bn = m.image_encoders[0].bn
        return _Swap(bn.running_var, torch.ones_like(bn.running_var))

    checks = {"base10000": base10000, "no_mask": no_causal_mask, "modality": modality_interleaved, "bn": eval_bn_as_identity}
    if name == "policy_atm":
        def no_shared_copy(m):
            def wrong(tracks):
                d = m.dims
                b, v, t, n, _ = tracks.shape
                onehot = torch.eye(v).reshape(1, v, 1, 1, v).expand(b, v, t, n, v)
                x = torch.cat([tracks, onehot], -1).permute(0, 1, 3, 4, 2).reshape(b * v * n, 2 + v, t)
                tok = m.track_proj_encoder.conv(x).reshape(b, v, n, d.spatial_width)
                own = d.spatial_width - d.shared_point_dims
                tok = torch.cat([tok[..., :own] + m.track_patch_pos_embed.reshape(1, v, 1, own), tok[..., own:]], -1)
                return tok.transpose(1, 2).reshape(b, n * v, d.spatial_width)

            return _Patch(m, "track_tokens", wrong)

        checks["shared_copy"] = no_shared_copy
    for label, patch in checks.items():
        assert policy_diff(name, patch) > 1e-3, label
