"""Float32 islands inside a bf16 autocast (the trainer's GPU path)."""

from __future__ import annotations

import torch


def float32_region(device: torch.device | str) -> torch.autocast:
    """Autocast off on ``device``'s type: the code inside runs in its inputs' dtype (cast them to
    float32 where they may be bf16). Used where bf16 breaks the maths: coordinates (off by
    centimetres), sigmoid scores (exactly 1.0 from a logit of ~7, killing the BCE gradient), the
    Sinkhorn's inputs, SVD/LU (no bf16 kernels)."""
    kind = device.type if isinstance(device, torch.device) else torch.device(device).type
    return torch.autocast(device_type=kind, enabled=False)


def at_least_float32(t: torch.Tensor) -> torch.Tensor:
    """``t`` in float32, or unchanged when it is already float64 (float64 references stay exact)."""
    return t if t.dtype == torch.float64 else t.float()
