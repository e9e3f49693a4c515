"""samtm checkpoint directories (config.json + planner.safetensors + policy.safetensors) for the
reference: the config the converter writes, and loading one into the reference networks."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import load_file

from .config import PlannerDims, PolicyDims, planner_from_dict, policy_from_dict, to_dict
from .export import load_exported
from .planner import TrackPlanner
from .policy import TrackPolicy

FORMAT = "samtm-checkpoint"
VERSION = 1
# The view names samtm-models' presets use (CheckpointConfig::for_preset); ATM's own data calls
# them agentview / eye_in_hand.
DEFAULT_VIEWS = [{"name": "base_camera", "role": "external"}, {"name": "hand_camera", "role": "wrist"}]


def checkpoint_config(
    planner: PlannerDims, policy: PolicyDims, preset: str, variant: str, views: list[dict] | None = None
) -> dict:
    """config.json in samtm-models' `CheckpointConfig` layout (models/src/checkpoint.rs).

    A converted ATM checkpoint feeds raw proprio and actions (identity normalisation), uses the
    double grid on every view and executes every action (k = 1: period 1, decay 0)."""
    views = views if views is not None else DEFAULT_VIEWS[: policy.num_views]
    if len(views) != policy.num_views:
        raise ValueError(f"{len(views)} views given for num_views {policy.num_views}")
    return {
        "format": FORMAT,
        "version": VERSION,
        "preset": preset,
        "variant": variant,
        "image_size": policy.image_size,
        "views": views,
        "chunk": policy.chunk,
        "ensembling": {"period": 1, "decay": 0.0 if policy.chunk == 1 else 0.01},
        "sampling": {
            "mode": "grid",
            "quotas": [],
            "points_per_view": policy.num_points,
            "grid_roles": [],
            "empty_mask": "redistribute",
            "min_mask_pixels": 1,
        },
        "normalization": {
            "proprio": [{"mean": [0.0] * d, "std": [1.0] * d} for d in policy.proprio_dims],
            "actions": {"mean": [0.0] * policy.action_dim, "std": [1.0] * policy.action_dim},
        },
        "planner": to_dict(planner),
        "policy": to_dict(policy),
    }


def read_config(ckpt_dir: Path) -> tuple[dict, PlannerDims, PolicyDims]:
    path = Path(ckpt_dir) / "config.json"
    cfg = json.loads(path.read_text())
    if cfg.get("format") != FORMAT:
        raise ValueError(f"{path}: format {cfg.get('format')!r}, expected {FORMAT!r}")
    return cfg, planner_from_dict(cfg["planner"]), policy_from_dict(cfg["policy"])


def _recomputed(key: str) -> bool:
    """Fixed tensors a samtm-written checkpoint may leave out: the reference builds the same values."""
    k = key.removeprefix("track.")
    return k == "img_embed" or k.endswith(".norm.beta") or k == "temporal_position_encoding_fn.inv_freq"


def load_checkpoint(ckpt_dir: Path) -> tuple[dict, TrackPlanner, TrackPolicy]:
    """Returns (config, planner, policy), eval mode; policy.track is the same planner's weights."""
    ckpt_dir = Path(ckpt_dir)
    cfg, pd, qd = read_config(ckpt_dir)
    planner = TrackPlanner(pd)
    planner_sd = load_file(str(ckpt_dir / "planner.safetensors"))
    load_exported(planner, planner_sd, _recomputed)
    policy = TrackPolicy(qd, pd)
    policy_sd = {k: v for k, v in load_file(str(ckpt_dir / "policy.safetensors")).items() if not k.startswith("track.")}
    policy_sd.update({f"track.{k}": v for k, v in planner_sd.items()})

    def may_lack(key: str) -> bool:
        unused_text = not qd.language_token and key.startswith(("language_encoder_spatial.", "language_encoder_temporal."))
        return unused_text or _recomputed(key)

    load_exported(policy, policy_sd, may_lack)
    return cfg, planner.eval(), policy.eval()
