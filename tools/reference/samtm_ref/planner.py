"""ATM Track Transformer (the planner), official state_dict key names."""

from __future__ import annotations

import torch
from torch import nn

from .config import PlannerDims
from .layers import PlannerTransformer, sincos_2d


class TrackProjEncoder(nn.Module):
    def __init__(self, width: int, track_patch: int):
        super().__init__()
        self.conv = nn.Conv1d(2, width, kernel_size=track_patch, stride=track_patch)


class ImgProjEncoder(nn.Module):
    def __init__(self, width: int, patch: int):
        super().__init__()
        self.proj = nn.Conv2d(3, width, kernel_size=patch, stride=patch)


class LanguageProjection(nn.Module):
    """`<name>.projection.0.*`: the task-embedding projection."""

    def __init__(self, task_dim: int, width: int):
        super().__init__()
        self.projection = nn.Sequential(nn.Linear(task_dim, width))

    def forward(self, task: torch.Tensor) -> torch.Tensor:
        return self.projection(task)


class TrackPlanner(nn.Module):
    def __init__(self, dims: PlannerDims, dropout: float = 0.2, mask_ratio: float = 0.5):
        super().__init__()
        dims.validate()
        self.dims, self.mask_ratio = dims, mask_ratio
        w = dims.width
        self.track_proj_encoder = TrackProjEncoder(w, dims.track_patch)
        self.track_embed = nn.Parameter(torch.zeros(1, dims.time_tokens, 1, w))
        self.img_proj_encoder = ImgProjEncoder(w, dims.patch_size)
        grid = dims.image_size // dims.patch_size
        # A parameter that is never trained: counted among the parameters, stored in the state_dict.
        self.img_embed = nn.Parameter(sincos_2d(w, grid).unsqueeze(0), requires_grad=False)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, w))
        self.language_encoder = LanguageProjection(dims.task_dim, w)
        self.transformer = PlannerTransformer(w, dims.depth, dims.heads, dims.head_dim, dims.mlp_dim, dropout)
        self.track_decoder = nn.Linear(w, 2 * dims.track_patch)
        self.img_decoder = nn.Linear(w, dims.patch_size * dims.patch_size * 3)

    def track_tokens(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 2) query points -> (B, time_tokens * N, W), time-major."""
        d = self.dims
        b, n, _ = points.shape
        # Every future step of the input track is the query point itself.
        seq = points.reshape(b * n, 2, 1).expand(b * n, 2, d.horizon)
        tok = self.track_proj_encoder.conv(seq)  # (B*N, W, time_tokens)
        tok = tok.reshape(b, n, d.width, d.time_tokens).permute(0, 3, 1, 2)  # (B, tt, N, W)
        tok = tok + self.track_embed
        return tok.reshape(b, d.time_tokens * n, d.width)

    def image_tokens(self, image: torch.Tensor, mask: bool) -> torch.Tensor:
        x = (image / 255.0 - 0.5) / 0.5
        tok = self.img_proj_encoder.proj(x).flatten(2).transpose(1, 2)  # (B, P, W) row-major
        if mask:
            replace = torch.rand(tok.shape[:2], device=tok.device) < self.mask_ratio
            tok = torch.where(replace[..., None], self.mask_token.to(tok.dtype), tok)
        return tok + self.img_embed

    def forward(self, image: torch.Tensor, points: torch.Tensor, task: torch.Tensor):
        """image (B,3,H,W) 0..255, points (B,N,2), task (B,E) -> tracks (B,T,N,2), recon (B,P,p*p*3)."""
        d = self.dims
        b, n, _ = points.shape
        trk = self.track_tokens(points)
        img = self.image_tokens(image, mask=self.training and self.mask_ratio > 0)
        txt = self.language_encoder(task).unsqueeze(1)
        x = self.transformer(torch.cat([trk, img, txt], dim=1))
        nt = trk.shape[1]
        out = self.track_decoder(x[:, :nt])  # (B, tt*N, 2*track_patch)
        tracks = out.reshape(b, d.time_tokens, n, d.track_patch, 2).permute(0, 1, 3, 2, 4)
        tracks = tracks.reshape(b, d.horizon, n, 2)
        recon = self.img_decoder(x[:, nt : nt + d.num_patches])
        return tracks, recon
