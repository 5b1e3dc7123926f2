"""KPConv backbone (paper Sec. 3.1, stage S1): fixed kernel points, rigid KPConv, blocks and the KPConv-FPN."""

from .backbone import KPConvFPN
from .blocks import (
    ConvBlock,
    GroupNorm,
    LastUnaryBlock,
    ResidualBlock,
    UnaryBlock,
    maxpool,
    nearest_upsample,
    segment_group_norm,
)
from .kernel_points import KERNEL_POINTS_15, kernel_points
from .kpconv import KPConv

__all__ = [
    "KPConvFPN",
    "ConvBlock",
    "GroupNorm",
    "LastUnaryBlock",
    "ResidualBlock",
    "UnaryBlock",
    "maxpool",
    "nearest_upsample",
    "segment_group_norm",
    "KERNEL_POINTS_15",
    "kernel_points",
    "KPConv",
]
