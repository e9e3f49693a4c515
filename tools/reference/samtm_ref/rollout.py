"""The policy outputs the golden files record: a step-wise rollout with explicit history, and the
training-style forward over the last `window` steps."""

from __future__ import annotations

import torch

from .policy import TrackPolicy


@torch.no_grad()
def policy_outputs(model: TrackPolicy, io: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """io holds images_v{v} (S,B,3,H,W), points_v{v} (B,N,2), proprio_{g} (S,B,d_g), task (B,E).
    Returns tracks_v{v} (S,B,T,N,2), actions (S,B,k,A) clamped, actions_window (B,W,k,A) unclamped."""
    d = model.dims
    v, g = d.num_views, len(d.proprio_dims)
    steps, batch = io["images_v0"].shape[:2]
    points = [io[f"points_v{i}"] for i in range(v)]
    history = model.empty_history(batch)
    actions, tracks = [], [[] for _ in range(v)]
    for s in range(steps):
        imgs = [io[f"images_v{i}"][s] for i in range(v)]
        prop = [io[f"proprio_{j}"][s] for j in range(g)]
        act, history, trk = model.step(imgs, points, prop, io["task"], history)
        actions.append(act)
        for i in range(v):
            tracks[i].append(trk[:, i])
    w = min(d.window, steps)
    window = model(
        [io[f"images_v{i}"][steps - w :].transpose(0, 1) for i in range(v)],
        points,
        [io[f"proprio_{j}"][steps - w :].transpose(0, 1) for j in range(g)],
        io["task"],
    )
    out = {f"tracks_v{i}": torch.stack(tracks[i]) for i in range(v)}
    out["actions"] = torch.stack(actions)
    out["actions_window"] = window
    return out


TRACK_RMS = 0.7
ACTION_RMS = 0.6


@torch.no_grad()
def calibrate_outputs_(model: TrackPolicy, io: dict[str, torch.Tensor], action_rms: float = ACTION_RMS) -> None:
    """Random-weight fixtures only: scale the planner's track decoder and the last head layer so
    that tracks and (unclamped) actions have a moderate RMS on these inputs: actions then are
    mostly inside the clamp with some saturated. Call in eval mode, after BN calibration."""
    from .init import scale_output_

    v, g = model.dims.num_views, len(model.dims.proprio_dims)
    tracks = model.predict_tracks(
        [io[f"images_v{i}"].flatten(0, 1) for i in range(v)],
        [io[f"points_v{i}"].repeat(io["images_v0"].shape[0], 1, 1) for i in range(v)],
        io["task"].repeat(io["images_v0"].shape[0], 1),
    )
    scale_output_(model.track.track_decoder, tracks, TRACK_RMS)
    acts = model(
        [io[f"images_v{i}"].transpose(0, 1) for i in range(v)],
        [io[f"points_v{i}"] for i in range(v)],
        [io[f"proprio_{j}"].transpose(0, 1) for j in range(g)],
        io["task"],
    )
    scale_output_(model.policy_head.net[4], acts, action_rms)
