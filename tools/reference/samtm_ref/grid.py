"""ATM's fixed "double grid" of query points."""

from __future__ import annotations

import math

import torch


def double_grid(num_points: int = 32) -> torch.Tensor:
    """(num_points, 2) points (x, y): grid A = linspace(0.05, 0.85, g), grid B = linspace(0.15, 0.95, g),
    each g x g with x the slow index; A's points then B's. ATM: num_points 32, g 4."""
    g = math.isqrt(num_points // 2)
    if 2 * g * g != num_points:
        raise ValueError(f"double grid needs num_points = 2 g^2, got {num_points}")
    out = []
    for lo, hi in ((0.05, 0.85), (0.15, 0.95)):
        axis = torch.linspace(lo, hi, g)
        xs, ys = torch.meshgrid(axis, axis, indexing="ij")  # x slow
        out.append(torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1))
    return torch.cat(out)
