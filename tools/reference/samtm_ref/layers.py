"""Building blocks shared by the planner and the policy, named like the official modules."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

LN_EPS = 1e-5


def sincos_1d(dim: int, pos: torch.Tensor) -> torch.Tensor:
    """concat(sin(pos * w), cos(pos * w)), w_i = 1 / 10000^(i / (dim / 2)); (len(pos), dim)."""
    half = dim // 2
    omega = 1.0 / (10000.0 ** (torch.arange(half, dtype=torch.float64) / half))
    out = pos.reshape(-1, 1).to(torch.float64) * omega.reshape(1, -1)
    return torch.cat([torch.sin(out), torch.cos(out)], dim=1)


def sincos_2d(dim: int, grid: int) -> torch.Tensor:
    """(grid*grid, dim) table, tokens row-major; first dim/2 channels code the column, last the row."""
    rows, cols = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
    col_emb = sincos_1d(dim // 2, cols.reshape(-1))
    row_emb = sincos_1d(dim // 2, rows.reshape(-1))
    return torch.cat([col_emb, row_emb], dim=1).to(torch.float32)


def attention(q, k, v, mask: torch.Tensor | None, head_dim: int, dropout: nn.Dropout) -> torch.Tensor:
    """softmax(q k^T / sqrt(head_dim), masked where `mask` is False) v; fused kernel when no dropout."""
    if not (dropout.training and dropout.p > 0):
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=head_dim**-0.5)
    attn = torch.matmul(q, k.transpose(-1, -2)) * head_dim**-0.5
    if mask is not None:
        attn = attn.masked_fill(~mask, float("-inf"))
    return torch.matmul(dropout(attn.softmax(dim=-1)), v)


class GammaLayerNorm(nn.Module):
    """LayerNorm with a learned `gamma` and a fixed zero `beta` buffer (the planner's norm)."""

    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))
        self.register_buffer("beta", torch.zeros(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, x.shape[-1:], self.gamma, self.beta, eps=LN_EPS)


class MultiQueryAttention(nn.Module):
    """Planner attention: heads query heads, one shared key/value head.

    Only the queries see the normalised input; keys and values come from the raw residual.
    """

    def __init__(self, width: int, heads: int, head_dim: int, dropout: float):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.norm = GammaLayerNorm(width)
        self.to_q = nn.Linear(width, heads * head_dim, bias=False)
        self.to_kv = nn.Linear(width, 2 * head_dim, bias=False)
        self.to_out = nn.Sequential(nn.Linear(heads * head_dim, width, bias=False), nn.Dropout(dropout))
        self.attn_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        # With one shared key/value head, the (token, head) query rows are independent: one
        # (n*heads, d) x (d, n) product per sample, no per-head copies of k and v.
        q = self.to_q(self.norm(x)).reshape(b, n * self.heads, self.head_dim)
        k, v = self.to_kv(x).chunk(2, dim=-1)  # (b, n, d) each
        out = attention(q, k, v, None, self.head_dim, self.attn_dropout)  # (b, n*heads, d)
        return self.to_out(out.reshape(b, n, self.heads * self.head_dim))


class PlannerFeedForward(nn.Module):
    def __init__(self, width: int, mlp_dim: int, dropout: float):
        super().__init__()
        self.norm = GammaLayerNorm(width)
        self.net = nn.Sequential(
            nn.Linear(width, mlp_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp_dim, width), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(x))


class PlannerTransformer(nn.Module):
    """`transformer.layers.{i}.0` attention, `.1` feed-forward; pre-norm; no final norm."""

    def __init__(self, width, depth, heads, head_dim, mlp_dim, dropout):
        super().__init__()
        self.layers = nn.ModuleList(
            nn.ModuleList(
                [MultiQueryAttention(width, heads, head_dim, dropout), PlannerFeedForward(width, mlp_dim, dropout)]
            )
            for _ in range(depth)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for attn, ff in self.layers:
            x = attn(x) + x
            x = ff(x) + x
        return x


class NormSlot(nn.Module):
    """Holds the LayerNorm at `.0.norm` / `.2.norm` of a policy transformer layer."""

    def __init__(self, width: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, eps=LN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x)


class FusedAttention(nn.Module):
    """Policy attention: fused `qkv` laid out [q all heads | k | v], each head contiguous."""

    def __init__(self, width: int, heads: int, head_dim: int, dropout: float):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        inner = heads * head_dim
        self.qkv = nn.Linear(width, 3 * inner, bias=False)
        self.output_layer = nn.Sequential(nn.Linear(inner, width), nn.Dropout(dropout))
        self.attn_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        b, n, _ = x.shape
        q, k, v = (
            t.reshape(b, n, self.heads, self.head_dim).transpose(1, 2) for t in self.qkv(x).chunk(3, dim=-1)
        )
        out = attention(q, k, v, mask, self.head_dim, self.attn_dropout)
        out = out.transpose(1, 2).reshape(b, n, self.heads * self.head_dim)
        return self.output_layer(out)


class PolicyFeedForward(nn.Module):
    def __init__(self, width: int, mlp_dim: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(width, mlp_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp_dim, width), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def drop_path(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    if not training or p == 0.0:
        return x
    keep = torch.rand(x.shape[0], *([1] * (x.dim() - 1)), device=x.device) >= p
    return x * keep.to(x.dtype) / (1.0 - p)


class PolicyTransformer(nn.Module):
    """Layers [`.0.norm`, `.1` attention, `.2.norm`, `.3` feed-forward]; pre-norm; no final norm.

    Stochastic depth applies to the feed-forward branch only (training).
    """

    def __init__(self, width, depth, heads, head_dim, mlp_dim, dropout=0.1, drop_path_p=0.1):
        super().__init__()
        self.drop_path_p = drop_path_p
        self.layers = nn.ModuleList(
            nn.ModuleList(
                [
                    NormSlot(width),
                    FusedAttention(width, heads, head_dim, dropout),
                    NormSlot(width),
                    PolicyFeedForward(width, mlp_dim, dropout),
                ]
            )
            for _ in range(depth)
        )

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        for norm1, attn, norm2, ff in self.layers:
            x = x + attn(norm1(x), mask)
            x = x + drop_path(ff(norm2(x)), self.drop_path_p, self.training)
        return x


class TemporalPositionEncoding(nn.Module):
    """Base-10 sinusoid per step, emb = concat(sin, cos); `inv_freq` is a state_dict buffer."""

    def __init__(self, dim: int):
        super().__init__()
        inv_freq = 1.0 / (10.0 ** (torch.arange(0, dim, 2, dtype=torch.float32) / dim))
        self.register_buffer("inv_freq", inv_freq)

    def forward(self, steps: int) -> torch.Tensor:
        pos = torch.arange(steps, dtype=self.inv_freq.dtype)
        ang = pos[:, None] * self.inv_freq[None, :]
        return torch.cat([ang.sin(), ang.cos()], dim=-1)  # (steps, dim)


def block_causal_mask(steps: int, tokens_per_step: int) -> torch.Tensor:
    """(L, L) bool, True where attention is allowed: token of step i sees steps <= i."""
    step = torch.arange(steps).repeat_interleave(tokens_per_step)
    return step[None, :] <= step[:, None]
