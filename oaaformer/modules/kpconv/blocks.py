"""KPConv-FPN building blocks (GeoTransformer's): GroupNorm, Unary/LastUnary, Conv and Residual blocks,
max-pooling and nearest upsampling over padded neighbour lists.

Features are ``(N, C)`` rows of a stacked batch. GroupNorm statistics are taken per *pair*
(``seg`` gives each row's pair id), so a pair's features do not depend on the other pairs of the
batch; with one pair this is exactly ``GroupNorm`` over ``(1, C, N)``.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..indexing import index_rows
from .kpconv import KPConv, _fused_available

LEAKY_SLOPE = 0.1


def segment_group_norm(
    x: torch.Tensor,
    num_groups: int,
    weight: torch.Tensor,
    bias: torch.Tensor,
    seg: torch.Tensor | None = None,
    num_segments: int = 1,
    eps: float = 1e-5,
) -> torch.Tensor:
    """GroupNorm of ``x (N, C)`` with statistics per (segment, group).

    Args:
        x: ``(N, C)`` features.
        seg: ``(N,) int64`` segment (pair) id of every row in ``[0, num_segments)``; None: one segment.
        weight, bias: ``(C,)`` affine parameters.

    Returns:
        ``(N, C)`` normalised features (biased variance, as ``nn.GroupNorm``); float32 for the
        multi-segment path (as autocast's ``group_norm``).
    """
    n, c = x.shape
    if seg is None or num_segments == 1:
        return F.group_norm(x.t().unsqueeze(0), num_groups, weight, bias, eps).squeeze(0).t()
    # statistics in float32 (as autocast runs group_norm): bf16 sums over 10^4 rows are too coarse
    x = x if x.dtype == torch.float64 else x.float()
    g = num_groups
    xg = x.reshape(n, g, c // g)
    count = torch.bincount(seg, minlength=num_segments).clamp(min=1).to(x.dtype) * (c // g)  # (S,)
    # the mean is summed in float64: a float32 sum over 10^4 rows loses ~1e-4 of the mean, which is
    # most of the spread of a group whose mean is far from zero (early KPConv layers)
    sums = torch.zeros((num_segments, g), dtype=torch.float64, device=x.device).index_add_(
        0, seg, xg.sum(-1, dtype=torch.float64)
    )
    mean = (sums / count.unsqueeze(1).double()).to(x.dtype)  # (S, G)
    centred = xg - mean[seg].unsqueeze(-1)
    var = x.new_zeros((num_segments, g)).index_add_(0, seg, (centred * centred).sum(-1)) / count.unsqueeze(1)
    out = centred * torch.rsqrt(var + eps)[seg].unsqueeze(-1)
    return out.reshape(n, c) * weight.to(x.dtype) + bias.to(x.dtype)


class GroupNorm(nn.Module):
    """GroupNorm over the rows of a stacked batch, per pair (see :func:`segment_group_norm`)."""

    def __init__(self, num_groups: int, num_channels: int, eps: float = 1e-5):
        super().__init__()
        if num_channels % num_groups != 0:
            raise ValueError(f"GroupNorm: num_channels ({num_channels}) must be divisible by num_groups ({num_groups})")
        self.num_groups = num_groups
        self.num_channels = num_channels
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))

    def forward(self, x: torch.Tensor, seg: torch.Tensor | None = None, num_segments: int = 1) -> torch.Tensor:
        return segment_group_norm(x, self.num_groups, self.weight, self.bias, seg, num_segments, self.eps)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU(0.1) (``has_relu=False``: no activation)."""

    def __init__(self, in_channels: int, out_channels: int, group_norm: int, has_relu: bool = True):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)
        self.norm = GroupNorm(group_norm, out_channels)
        self.has_relu = has_relu

    def forward(self, x: torch.Tensor, seg: torch.Tensor | None = None, num_segments: int = 1) -> torch.Tensor:
        x = self.norm(self.mlp(x), seg, num_segments)
        return F.leaky_relu(x, LEAKY_SLOPE) if self.has_relu else x


class LastUnaryBlock(nn.Module):
    """Linear only (the decoder's last layer)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)

    def forward(self, x: torch.Tensor, seg: torch.Tensor | None = None, num_segments: int = 1) -> torch.Tensor:
        return self.mlp(x)


def maxpool(s_feats: torch.Tensor, neighbors: torch.Tensor, chunk_elements: int = 1 << 24) -> torch.Tensor:
    """Max of ``s_feats (Ns, C)`` over ``neighbors (Nq, H)`` (pad ``Ns`` = a zero shadow row, which
    takes part in the max as in the reference). Returns ``(Nq, C)``.

    Because a padded row includes the zero, the result depends on the list width H (the widest
    row of the stack, capped by the neighbour limit); with calibrated limits every level is
    capped and H does not depend on the other clouds of the batch.

    CPU inference runs ``oaaformer._ext.neighbor_max`` (no ``(Nq, H, C)`` gather; the same max,
    bit for bit); otherwise :func:`_maxpool_torch`."""
    if _fused_ok(s_feats):
        from oaaformer.ops._ext_loader import ext

        fn = ext().neighbor_max if s_feats.dtype == torch.float32 else ext().neighbor_max_f64
        out = fn(
            s_feats.detach().contiguous().numpy(),
            neighbors.detach().to(torch.int64).contiguous().numpy(),
            torch.get_num_threads(),
        )
        return torch.from_numpy(out)
    return _maxpool_torch(s_feats, neighbors, chunk_elements)


def _fused_ok(x: torch.Tensor) -> bool:
    """The C++ kernels serve CPU inference: no gradient, float32/float64, no autocast."""
    return (
        x.device.type == "cpu"
        and x.dtype in (torch.float32, torch.float64)
        and not torch.is_autocast_enabled("cpu")
        and not (torch.is_grad_enabled() and x.requires_grad)
        and _fused_available()
    )


def _maxpool_torch(s_feats: torch.Tensor, neighbors: torch.Tensor, chunk_elements: int = 1 << 24) -> torch.Tensor:
    """:func:`maxpool` as torch ops (training, other devices; the C++ path's reference)."""
    padded = torch.cat([s_feats, s_feats.new_zeros((1, s_feats.shape[1]))], 0)
    chunk = max(1, chunk_elements // max(1, neighbors.shape[1] * s_feats.shape[1]))
    outs = [index_rows(padded, neighbors[i : i + chunk]).max(dim=1)[0] for i in range(0, neighbors.shape[0], chunk)]
    if not outs:
        return s_feats.new_zeros((0, s_feats.shape[1]))
    return outs[0] if len(outs) == 1 else torch.cat(outs, 0)


def nearest_upsample(s_feats: torch.Tensor, upsampling: torch.Tensor) -> torch.Tensor:
    """Copy the features of column 0 of ``upsampling (Nq, H)`` (nearest coarse point; a pad gives
    zeros). ``s_feats (Ns, C)`` -> ``(Nq, C)``."""
    padded = torch.cat([s_feats, s_feats.new_zeros((1, s_feats.shape[1]))], 0)
    return index_rows(padded, upsampling[:, 0])


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU(0.1)."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float, group_norm: int
    ):
        super().__init__()
        self.kpconv = KPConv(in_channels, out_channels, kernel_size, radius, sigma, bias=True)
        self.norm = GroupNorm(group_norm, out_channels)

    def forward(self, s_feats, q_points, s_points, neighbors, seg=None, num_segments: int = 1):
        """``s_feats (Ns, C_in)``, ``q_points (Nq, 3)``, ``s_points (Ns, 3)``, ``neighbors (Nq, H)``,
        ``seg (Nq,)`` pair id of each query -> ``(Nq, C_out)``."""
        x = self.kpconv(s_feats, q_points, s_points, neighbors)
        return F.leaky_relu(self.norm(x, seg, num_segments), LEAKY_SLOPE)


class ResidualBlock(nn.Module):
    """KPConv bottleneck block with ``mid = out / 4``.

    ``x = Unary(in->mid)`` (identity if in == mid), ``x = LReLU(GN(KPConv(x)))``,
    ``x = Unary_noact(mid->out)(x)``; shortcut = maxpool over ``neighbors`` if strided, then
    ``Unary_noact(in->out)`` if in != out; output ``LReLU(x + shortcut)``. A strided block's queries
    are the next (coarser) level and its neighbours are the ``subsampling`` list.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        group_norm: int,
        strided: bool = False,
    ):
        super().__init__()
        mid = out_channels // 4
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid, group_norm) if in_channels != mid else None
        self.kpconv = KPConv(mid, mid, kernel_size, radius, sigma, bias=True)
        self.norm_conv = GroupNorm(group_norm, mid)
        self.unary2 = UnaryBlock(mid, out_channels, group_norm, has_relu=False)
        self.unary_shortcut = (
            UnaryBlock(in_channels, out_channels, group_norm, has_relu=False) if in_channels != out_channels else None
        )

    def forward(self, s_feats, q_points, s_points, neighbors, seg=None, num_segments: int = 1, s_seg=None):
        """``s_feats (Ns, C_in)``, ``neighbors (Nq, H)`` into the support; ``seg (Nq,)`` pair ids of the
        queries and ``s_seg (Ns,)`` of the support (equal to ``seg`` unless strided) -> ``(Nq, C_out)``."""
        s_seg = seg if s_seg is None else s_seg
        x = s_feats if self.unary1 is None else self.unary1(s_feats, s_seg, num_segments)
        x = self.kpconv(x, q_points, s_points, neighbors)
        x = F.leaky_relu(self.norm_conv(x, seg, num_segments), LEAKY_SLOPE)
        x = self.unary2(x, seg, num_segments)
        shortcut = maxpool(s_feats, neighbors) if self.strided else s_feats
        if self.unary_shortcut is not None:
            shortcut = self.unary_shortcut(shortcut, seg, num_segments)
        return F.leaky_relu(x + shortcut, LEAKY_SLOPE)
