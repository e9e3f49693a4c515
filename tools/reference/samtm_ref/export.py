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
