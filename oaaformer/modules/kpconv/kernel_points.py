"""Fixed KPConv kernel disposition: no random rotation, no noise (docs/design.md, Design decisions)."""

from __future__ import annotations

import torch

# K = 15 "center" disposition at unit radius; point index = 3 * row + column (the
# table below, equal to GeoTransformer's k_015_center_3D.ply rounded to 6 decimals).
KERNEL_POINTS_15 = (
    (0.000000, 0.000000, 0.000000),
    (-0.498206, 0.418268, 0.117367),
    (-0.241236, -0.342140, -0.511548),
    (-0.282881, -0.586143, 0.115532),
    (0.290540, -0.100932, -0.585091),
    (0.428200, 0.399299, -0.306818),
    (-0.635865, -0.081964, -0.160904),
    (-0.431811, -0.147294, 0.478310),
    (-0.044666, 0.279732, 0.597233),
    (0.225524, -0.344625, 0.507947),
    (0.638892, -0.169149, -0.011901),
    (-0.225524, 0.344625, -0.507947),
    (0.490547, 0.268807, 0.352192),
    (0.252331, -0.597067, -0.129511),
    (0.034154, 0.658583, 0.045140),
)


def kernel_points(radius: float, kernel_size: int = 15) -> torch.Tensor:
    """Kernel point coordinates for one KPConv layer.

    Args:
        radius: the layer's convolution radius (the table is at unit radius).
        kernel_size: number of kernel points; only 15 is tabulated.

    Returns:
        ``(kernel_size, 3) float32`` = ``radius * table``.
    """
    if kernel_size != 15:
        raise ValueError(f"kernel_points: kernel_size must be 15 (the only fixed disposition), got {kernel_size}")
    if not radius > 0:
        raise ValueError(f"kernel_points: radius must be positive, got {radius}")
    return torch.tensor(KERNEL_POINTS_15, dtype=torch.float32) * float(radius)
