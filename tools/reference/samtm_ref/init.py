"""Random weights with non-trivial statistics for fixtures and the full-size check.

Fan-in scaled weights, LayerNorm gammas around 1, learned embeddings large enough to matter,
BatchNorm running statistics calibrated on sample images then perturbed (so eval-mode BN is
a real test, not an identity)."""

from __future__ import annotations

import torch
from torch import nn

from .layers import GammaLayerNorm, PlannerTransformer, PolicyTransformer

EMBED_STD = 0.3
_EMBEDDINGS = {
    "track_embed",
    "mask_token",
    "img_patch_pos_embed",
    "track_patch_pos_embed",
    "modality_embed",
    "spatial_token",
    "action_cls_token",
}


def _normal(shape, std, gen):
    return torch.randn(shape, generator=gen) * std


@torch.no_grad()
def randomize_(model: nn.Module, gen: torch.Generator) -> None:
    for module in model.modules():
        if isinstance(module, (nn.Linear, nn.Conv1d, nn.Conv2d)):
            w = module.weight
            fan_in = w[0].numel()
            w.copy_(_normal(w.shape, fan_in**-0.5, gen))
            if module.bias is not None:
                module.bias.copy_(_normal(module.bias.shape, 0.1, gen))
        elif isinstance(module, nn.LayerNorm):
            module.weight.copy_(1.0 + _normal(module.weight.shape, 0.1, gen))
            module.bias.copy_(_normal(module.bias.shape, 0.05, gen))
        elif isinstance(module, GammaLayerNorm):
            module.gamma.copy_(1.0 + _normal(module.gamma.shape, 0.1, gen))  # beta stays the zero buffer
        elif isinstance(module, nn.BatchNorm2d):
            module.weight.copy_(torch.rand(module.weight.shape, generator=gen) * 0.6 + 0.7)
            module.bias.copy_(_normal(module.bias.shape, 0.1, gen))
        for name, p in module.named_parameters(recurse=False):
            if name in _EMBEDDINGS:
                p.copy_(_normal(p.shape, EMBED_STD, gen))
    # Residual branches end in a down-scaled projection (as GPT-2 does) so that the residual
    # stream of a deep stack stays O(1) instead of growing with depth.
    for module in model.modules():
        if isinstance(module, PlannerTransformer):
            outs = [lin for attn, ff in module.layers for lin in (attn.to_out[0], ff.net[3])]
        elif isinstance(module, PolicyTransformer):
            outs = [lin for _, attn, _, ff in module.layers for lin in (attn.output_layer[0], ff.net[3])]
        else:
            continue
        for lin in outs:
            lin.weight.mul_((2 * len(module.layers)) ** -0.5)


@torch.no_grad()
def calibrate_batchnorm_(encoders, images, gen: torch.Generator) -> None:
    """Set running stats to the statistics of `images` (list per encoder of (B,3,H,W)), perturbed."""
    for enc, img in zip(encoders, images):
        bns = [m for m in enc.modules() if isinstance(m, nn.BatchNorm2d)]
        for bn in bns:
            bn.reset_running_stats()
            bn.momentum = None  # cumulative average: one batch gives its exact statistics
        was_training = enc.training
        enc.train()
        enc(img)
        enc.train(was_training)
        for bn in bns:
            bn.momentum = 0.1
            n = bn.running_mean.shape
            bn.running_mean.mul_(1.0 + _normal(n, 0.2, gen)).add_(_normal(n, 0.05, gen))
            bn.running_var.mul_(torch.rand(n, generator=gen) * 0.9 + 0.6)


@torch.no_grad()
def balance_head_(policy) -> None:
    """Scale the head's CLS input columns so that the CLS (64 of 2112 inputs in ATM) weighs as much
    as all the track inputs together: otherwise the spatial/temporal stacks barely move the action
    (and in BC mode, with zero tracks, a wrong temporal stack would hide inside the tolerance)."""
    dt, d_in = policy.dims.temporal_width, policy.dims.head_in
    policy.policy_head.net[0].weight[:, :dt].mul_((d_in / dt) ** 0.5)


@torch.no_grad()
def scale_output_(linear: nn.Linear, produced: torch.Tensor, target_rms: float) -> None:
    """Rescale a final Linear (weight and bias) so that what it produced gets the target RMS."""
    rms = produced.pow(2).mean().sqrt().item()
    linear.weight.mul_(target_rms / rms)
    linear.bias.mul_(target_rms / rms)
