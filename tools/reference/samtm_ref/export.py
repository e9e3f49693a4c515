"""State-dict export in the form the Rust side loads: f32, no BatchNorm step counters."""

from __future__ import annotations

import torch
from torch import nn


def export_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in model.state_dict().items():
        if k.endswith("num_batches_tracked"):
            continue
        out[k] = v.detach().to(torch.float32).contiguous().clone()
    return out


def load_exported(model: nn.Module, tensors: dict[str, torch.Tensor], may_lack=lambda key: False) -> None:
    """Load an exported (converter-form) state_dict: step counters, the proprio alias and keys for
    which `may_lack(key)` holds may be absent (the model keeps its own values); any other
    missing, unexpected or mis-shaped key is an error."""
    tensors = {k: v for k, v in tensors.items() if not k.startswith("extra_encoder.proprio_mlp.")}
    own = model.state_dict()
    missing = [k for k in own if k not in tensors and not (k.endswith("num_batches_tracked") or may_lack(k))]
    unexpected = [k for k in tensors if k not in own]
    if missing or unexpected:
        raise KeyError(f"state_dict mismatch: missing {missing[:8]}, unexpected {unexpected[:8]}")
    for k, v in tensors.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise ValueError(f"{k}: file shape {tuple(v.shape)} != model shape {tuple(own[k].shape)}")
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in tensors.items()}, strict=False)
