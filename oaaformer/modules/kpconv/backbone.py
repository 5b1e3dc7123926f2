"""KPConv-FPN encoder-decoder (GeoTransformer's layer lists) for L = 3, 4 or 5 levels.

Level l (1-based) has width ``C_l = init_dim * 2**l`` and radius/sigma ``r * 2**(l-1)``:
L1 = Conv(in->c0) + Res(c0->2c0); each level l >= 2 = Res-s(C_{l-1}->C_{l-1}, previous radius) +
Res(C_{l-1}->C_l) + Res(C_l->C_l). The decoder walks from level L-1 down to the fine level:
``Unary(up(latent) || F_l -> C_l)``, the fine level itself ending in ``LastUnary(-> output_dim)``.
For 3DMatch (L=4) this gives Unary(1536->512) at L3 and LastUnary(768->256) at L2; for KITTI (L=5)
Unary(3072->1024), Unary(1536->512), LastUnary(768->256); for ModelNet (L=3, fine level 1)
Unary(768->256) and LastUnary(384->256).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn

from .blocks import ConvBlock, LastUnaryBlock, ResidualBlock, UnaryBlock, nearest_upsample


class KPConvFPN(nn.Module):
    """Args:
    num_stages: L (>= 2).
    input_dim: input feature width (1: ones).
    init_dim: c0 (64).
    output_dim: fine feature width (256).
    kernel_size: K (15).
    init_radius, init_sigma: r and sigma of level 1.
    group_norm: GroupNorm groups (32).
    fine_level: 1-based level of the fine features (2 for 3DMatch/KITTI, 1 for ModelNet;
        docs/design.md, Design decisions).
    """

    def __init__(
        self,
        num_stages: int,
        input_dim: int,
        init_dim: int,
        output_dim: int,
        kernel_size: int,
        init_radius: float,
        init_sigma: float,
        group_norm: int,
        fine_level: int,
    ):
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"KPConvFPN: num_stages must be >= 2, got {num_stages}")
        if not 1 <= fine_level < num_stages:
            raise ValueError(f"KPConvFPN: fine_level must be in [1, {num_stages - 1}], got {fine_level}")
        self.num_stages = num_stages
        self.fine_level = fine_level
        c = [init_dim * 2**l for l in range(num_stages + 1)]  # c[l] = C_l, c[0] = c0
        r, s = init_radius, init_sigma
        enc = [
            nn.ModuleList(
                [
                    ConvBlock(input_dim, c[0], kernel_size, r, s, group_norm),
                    ResidualBlock(c[0], c[1], kernel_size, r, s, group_norm),
                ]
            )
        ]
        for l in range(2, num_stages + 1):
            rp, sp = r * 2 ** (l - 2), s * 2 ** (l - 2)
            rl, sl = r * 2 ** (l - 1), s * 2 ** (l - 1)
            enc.append(
                nn.ModuleList(
                    [
                        ResidualBlock(c[l - 1], c[l - 1], kernel_size, rp, sp, group_norm, strided=True),
                        ResidualBlock(c[l - 1], c[l], kernel_size, rl, sl, group_norm),
                        ResidualBlock(c[l], c[l], kernel_size, rl, sl, group_norm),
                    ]
                )
            )
        self.encoder = nn.ModuleList(enc)
        dec = []
        latent = c[num_stages]
        for l in range(num_stages - 1, fine_level - 1, -1):
            if l == fine_level:
                dec.append(LastUnaryBlock(latent + c[l], output_dim))
            else:
                dec.append(UnaryBlock(latent + c[l], c[l], group_norm))
                latent = c[l]
        self.decoder = nn.ModuleList(dec)
        self.coarse_dim = c[num_stages]
        self.output_dim = output_dim

    def forward(
        self,
        feats: torch.Tensor,
        points: Sequence[torch.Tensor],
        neighbors: Sequence[torch.Tensor],
        subsampling: Sequence[torch.Tensor],
        upsampling: Sequence[torch.Tensor],
        segs: Sequence[torch.Tensor | None] | None = None,
        num_segments: int = 1,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args:
            feats: ``(n_0, input_dim)`` input features (ones).
            points, neighbors: per level l = 0..L-1, ``(n_l, 3)`` and ``(n_l, H_l)``.
            subsampling, upsampling: per level 0..L-2, ``(n_{l+1}, H_l)`` and ``(n_l, H_{l+1})``.
            segs: per level ``(n_l,) int64`` pair id of each row (GroupNorm per pair); None: one pair.

        Returns:
            ``feats_c (n_{L-1}, C_L)`` coarse features and ``feats_f (n_{f-1}, output_dim)`` fine features.
        """
        num = self.num_stages
        if len(points) < num or len(neighbors) < num or len(subsampling) < num - 1 or len(upsampling) < num - 1:
            raise ValueError(
                f"KPConvFPN.forward: batch must hold {num} levels of points/neighbors and "
                f"{num - 1} of subsampling/upsampling, got {len(points)}/{len(neighbors)}/"
                f"{len(subsampling)}/{len(upsampling)}"
            )
        segs = list(segs) if segs is not None else [None] * num
        skips: list[torch.Tensor] = []
        x = feats
        for l in range(num):  # 0-based level
            blocks = self.encoder[l]
            if l == 0:
                x = blocks[0](x, points[0], points[0], neighbors[0], segs[0], num_segments)
                x = blocks[1](x, points[0], points[0], neighbors[0], segs[0], num_segments)
            else:
                x = blocks[0](x, points[l], points[l - 1], subsampling[l - 1], segs[l], num_segments, s_seg=segs[l - 1])
                x = blocks[1](x, points[l], points[l], neighbors[l], segs[l], num_segments)
                x = blocks[2](x, points[l], points[l], neighbors[l], segs[l], num_segments)
            skips.append(x)
        feats_c = x
        latent = x
        for i, l in enumerate(range(num - 2, self.fine_level - 2, -1)):  # 0-based target level
            latent = torch.cat([nearest_upsample(latent, upsampling[l]), skips[l]], dim=1)
            latent = self.decoder[i](latent, segs[l], num_segments)
        return feats_c, latent
