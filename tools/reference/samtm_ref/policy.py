"""BCViLTPolicy-style track-guided policy, official state_dict key names, with samtm's generalisations
(V views, proprio groups, chunk head, zero_tracks, language_token, explicit query points)."""

from __future__ import annotations

import torch
from torch import nn

from .config import PlannerDims, PolicyDims
from .layers import PolicyTransformer, TemporalPositionEncoding, block_causal_mask
from .planner import LanguageProjection, TrackPlanner


class PatchEncoder(nn.Module):
    """`image_encoders.{v}`: conv(k7 s2 p3, no bias) -> BN -> ReLU -> proj(k8 s8) -> BN."""

    def __init__(self, mid: int, width: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(3, mid, kernel_size=7, stride=2, padding=3, bias=False), nn.BatchNorm2d(mid), nn.ReLU()
        )
        self.proj = nn.Conv2d(mid, width, kernel_size=8, stride=8)
        self.bn = nn.BatchNorm2d(width)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = self.bn(self.proj(self.conv(image / 255.0)))
        return x.flatten(2).transpose(1, 2)  # (B, P, W) row-major


class TrackConvEncoder(nn.Module):
    def __init__(self, in_ch: int, width: int, horizon: int):
        super().__init__()
        self.conv = nn.Conv1d(in_ch, width, kernel_size=horizon, stride=horizon)


class ExtraEncoder(nn.Module):
    """`extra_encoder.encoders.{g}.0`: one Linear token per proprio group.

    The official `extra_encoder.proprio_mlp.0.*` key is an alias of the last group; it is not a
    separate module here (the full-size check adds it to the .ckpt by hand).
    """

    def __init__(self, proprio_dims, width: int):
        super().__init__()
        self.encoders = nn.ModuleList(nn.Sequential(nn.Linear(d, width)) for d in proprio_dims)

    def forward(self, proprio) -> torch.Tensor:
        return torch.stack([enc(p) for enc, p in zip(self.encoders, proprio)], dim=-2)


class PolicyHead(nn.Module):
    def __init__(self, d_in: int, hidden: int, out: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class TrackPolicy(nn.Module):
    def __init__(self, dims: PolicyDims, planner_dims: PlannerDims):
        super().__init__()
        dims.validate()
        for name in ("image_size", "num_points", "horizon", "task_dim"):
            if getattr(dims, name) != getattr(planner_dims, name):
                raise ValueError(f"policy {name}={getattr(dims, name)} != planner {getattr(planner_dims, name)}")
        self.dims = dims
        v, w, dt = dims.num_views, dims.spatial_width, dims.temporal_width
        self.track = TrackPlanner(planner_dims)
        self.track.requires_grad_(False)
        self.image_encoders = nn.ModuleList(PatchEncoder(dims.patch_mid_channels, w) for _ in range(v))
        self.img_patch_pos_embed = nn.Parameter(torch.zeros(1, v * dims.patches_per_view, w))
        self.track_proj_encoder = TrackConvEncoder(2 + v, w, dims.horizon)
        self.track_patch_pos_embed = nn.Parameter(torch.zeros(1, v, w - dims.shared_point_dims))
        self.modality_embed = nn.Parameter(torch.zeros(1, 2 * v + 1, w))
        self.spatial_token = nn.Parameter(torch.zeros(1, 1, w))
        self.language_encoder_spatial = LanguageProjection(dims.task_dim, w)
        self.spatial_transformer = PolicyTransformer(
            w, dims.spatial_depth, dims.spatial_heads, dims.spatial_head_dim, dims.spatial_mlp_dim
        )
        self.spatial_downsample = nn.Linear(w, dims.spatial_out_dim)
        self.action_cls_token = nn.Parameter(torch.zeros(1, 1, dt))
        self.extra_encoder = ExtraEncoder(dims.proprio_dims, dt)
        self.language_encoder_temporal = LanguageProjection(dims.task_dim, dt)
        self.temporal_transformer = PolicyTransformer(
            dt, dims.temporal_depth, dims.temporal_heads, dims.temporal_head_dim, dims.temporal_mlp_dim
        )
        self.temporal_position_encoding_fn = TemporalPositionEncoding(dt)
        self.policy_head = PolicyHead(dims.head_in, dims.head_hidden, dims.chunk * dims.action_dim)

    def train(self, mode: bool = True):
        super().train(mode)
        self.track.eval()  # the planner is frozen
        return self

    # ---- planner ----
    @torch.no_grad()
    def predict_tracks(self, images, points, task) -> torch.Tensor:
        """All views in one planner batch (as ATM's act()): list of V (B,3,H,W), list of V (B,N,2),
        task (B,E) -> (B, V, T, N, 2)."""
        v, b = len(images), images[0].shape[0]
        tracks, _ = self.track(torch.cat(images), torch.cat(points), task.repeat(v, 1))
        return tracks.reshape(v, b, *tracks.shape[1:]).transpose(0, 1)

    def _guided_tracks(self, tracks: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(tracks) if self.dims.zero_tracks else tracks

    # ---- spatial ----
    def track_tokens(self, tracks: torch.Tensor) -> torch.Tensor:
        """(B,V,T,N,2) -> (B, N*V, W), point-major [n0v0, n0v1, ..., n1v0, ...]."""
        d = self.dims
        b, v, t, n, _ = tracks.shape
        onehot = torch.eye(v, dtype=tracks.dtype).reshape(1, v, 1, 1, v).expand(b, v, t, n, v)
        x = torch.cat([tracks, onehot], dim=-1)  # (B,V,T,N,2+V)
        x = x.permute(0, 1, 3, 4, 2).reshape(b * v * n, 2 + v, t)
        tok = self.track_proj_encoder.conv(x).reshape(b, v, n, d.spatial_width)
        own = d.spatial_width - d.shared_point_dims
        per_view = tok[..., :own] + self.track_patch_pos_embed.reshape(1, v, 1, own)
        shared = tok[:, :1, :, own:].expand(b, v, n, d.shared_point_dims)  # view 0's channels
        tok = torch.cat([per_view, shared], dim=-1)
        return tok.transpose(1, 2).reshape(b, n * v, d.spatial_width)

    def modality_index(self, n_img: int, n_trk: int) -> torch.Tensor:
        v = self.dims.num_views
        img = torch.arange(v).repeat_interleave(n_img // v)
        trk = v + torch.arange(v).repeat_interleave(n_trk // v)
        idx = [img, trk]
        if self.dims.language_token:
            idx.append(torch.tensor([2 * v]))
        return torch.cat(idx)

    def spatial(self, images, tracks: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """One control step: list of V (B,3,H,W), guided tracks (B,V,T,N,2) -> (B, spatial_out_dim)."""
        b = images[0].shape[0]
        img = torch.cat([enc(x) for enc, x in zip(self.image_encoders, images)], dim=1) + self.img_patch_pos_embed
        trk = self.track_tokens(tracks)
        toks = [img, trk]
        if self.dims.language_token:
            toks.append(self.language_encoder_spatial(task).unsqueeze(1))
        x = torch.cat(toks, dim=1)
        x = x + self.modality_embed[0, self.modality_index(img.shape[1], trk.shape[1])].unsqueeze(0)
        x = torch.cat([self.spatial_token.expand(b, -1, -1), x], dim=1)
        return self.spatial_downsample(self.spatial_transformer(x)[:, 0])

    # ---- temporal ----
    def step_tokens(self, spatial_out: torch.Tensor, proprio, task: torch.Tensor) -> torch.Tensor:
        """(B,Dt), list of G (B,d_g), (B,E) -> (B, K, Dt): [CLS, (text), spatial, proprio...]."""
        b = spatial_out.shape[0]
        toks = [self.action_cls_token.expand(b, -1, -1)]
        if self.dims.language_token:
            toks.append(self.language_encoder_temporal(task).unsqueeze(1))
        toks.append(spatial_out.unsqueeze(1))
        toks.append(self.extra_encoder(proprio))
        return torch.cat(toks, dim=1)

    def temporal(self, history: torch.Tensor) -> torch.Tensor:
        """(B, L, K, Dt) tokens, oldest step first -> CLS outputs (B, L, Dt)."""
        b, l, k, dt = history.shape
        x = history + self.temporal_position_encoding_fn(l).reshape(1, l, 1, dt)
        x = self.temporal_transformer(x.reshape(b, l * k, dt), block_causal_mask(l, k))
        return x.reshape(b, l, k, dt)[:, :, 0]

    def head(self, cls: torch.Tensor, tracks: torch.Tensor) -> torch.Tensor:
        """CLS (..., Dt) || guided tracks (..., V, T, N, 2) flattened -> (..., k, A)."""
        x = torch.cat([cls, tracks.flatten(-4)], dim=-1)
        return self.policy_head(x).unflatten(-1, (self.dims.chunk, self.dims.action_dim))

    # ---- inference (one control step, explicit history) ----
    def empty_history(self, batch: int) -> torch.Tensor:
        k = 2 + len(self.dims.proprio_dims) + int(self.dims.language_token)
        return torch.zeros(batch, 0, k, self.dims.temporal_width)

    @torch.no_grad()
    def step(self, images, points, proprio, task, history: torch.Tensor, tracks: torch.Tensor | None = None):
        """Returns (actions (B,k,A) clamped, new history, tracks (B,V,T,N,2) as predicted)."""
        if tracks is None:
            tracks = self.predict_tracks(images, points, task)
        return self.policy_step(images, tracks, proprio, task, history) + (tracks,)

    @torch.no_grad()
    def policy_step(self, images, tracks, proprio, task, history):
        """Everything after the planner: (actions clamped, new history)."""
        guided = self._guided_tracks(tracks)
        tok = self.step_tokens(self.spatial(images, guided, task), proprio, task)
        history = torch.cat([history, tok.unsqueeze(1)], dim=1)[:, -self.dims.window :]
        cls = self.temporal(history)[:, -1]
        return self.head(cls, guided).clamp(-1.0, 1.0), history

    # ---- training-style forward over a window ----
    def forward(self, images, points, proprio, task):
        """images: list of V (B,W,3,H,W); points: list of V (B,N,2); proprio: list of G (B,W,d_g);
        task (B,E) -> unclamped actions (B, W, k, A)."""
        b, w = images[0].shape[:2]
        flat = [x.flatten(0, 1) for x in images]
        pts = [p.repeat_interleave(w, dim=0) for p in points]
        guided = self._guided_tracks(self.predict_tracks(flat, pts, task.repeat_interleave(w, dim=0)))
        task_bw = task.repeat_interleave(w, dim=0)
        sp = self.spatial(flat, guided, task_bw)
        tok = self.step_tokens(sp, [p.flatten(0, 1) for p in proprio], task_bw)
        cls = self.temporal(tok.reshape(b, w, *tok.shape[1:]))
        return self.head(cls, guided.reshape(b, w, *guided.shape[1:]))
