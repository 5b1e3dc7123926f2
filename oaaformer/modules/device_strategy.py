"""Which form of a computation suits a device.

A GPU training step of these models is bound by the host dispatching kernels, so there the form
with the fewest ops wins (one padded batch for all clouds, fused log-sum-exps). A CPU step is
bound by arithmetic and memory traffic, so there the cache-friendly form wins (per-cloud
embeddings without padding, Sinkhorn rounds in place). Both forms compute the same numbers.
"""

from __future__ import annotations

import torch

__all__ = ["CACHE_FRIENDLY_DEVICES", "fewest_ops"]

# device types that take the cache-friendly form (tools/count_ops.py --gpu-path empties the set
# to count on the CPU what a GPU step dispatches)
CACHE_FRIENDLY_DEVICES = {"cpu"}


def fewest_ops(device: torch.device) -> bool:
    """True where the fewest-ops form should run (every device type but the CPU by default)."""
    return device.type not in CACHE_FRIENDLY_DEVICES
