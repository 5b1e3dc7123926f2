"""Rigid KPConv (Thomas et al., GeoTransformer's variant), chunked over queries so that large clouds fit in memory.

CPU inference (no gradient) runs the neighbour aggregation in the C++ core
(``oaaformer._ext.kpconv_aggregate``: influences computed inside the neighbour loop, one pass, no
gather); training and other devices use the torch formulation :meth:`KPConv._chunk`, which is also
the reference the C++ path is tested against (float64)."""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from ..device_strategy import fewest_ops
from ..indexing import index_rows
from .kernel_points import kernel_points

SHADOW_COORD = 1e6  # coordinate of the shadow support row (far from every kernel point)
# floats per chunk of the C++ path's (c, K * C_in) aggregate: small enough to stay in cache for
# the matrix product that follows and far below the C allocator's mmap threshold (32 MB), so
# freed chunks are reused instead of being mapped and zeroed again (docs/benchmarks.md)
FUSED_CHUNK_ELEMENTS = 1 << 20
# floats per chunk of the torch path's temporaries when ``chunk_elements`` is not given: on the
# CPU small enough to bound the memory of 100k-point clouds; on a GPU, where each chunk costs its
# ~25 kernel launches and memory is plentiful, large enough for one chunk per layer at 3DMatch
# size (38k points at the first level)
CHUNK_ELEMENTS = 1 << 24
FEWEST_OPS_CHUNK_ELEMENTS = 1 << 26


def _fused_available() -> bool:
    try:
        from oaaformer.ops._ext_loader import ext

        return hasattr(ext(), "kpconv_aggregate")
    except ImportError:  # pragma: no cover - only on a broken install
        return False


class KPConv(nn.Module):
    """Rigid kernel point convolution with the reference's count normalisation.

    ``out(q) = (sum_k W_k^T sum_h h_hk f_h) / n_q + bias`` with the linear influence
    ``h_hk = max(0, 1 - |y_h - x_k| / sigma)``, ``y_h = s_p[idx_h] - q`` and ``n_q`` the number of
    neighbours whose input-feature channel sum is > 0 (at least 1; the reference quirk).

    Args:
        in_channels, out_channels: C_in, C_out.
        kernel_size: K (15).
        radius: kernel radius (kernel points = radius * table).
        sigma: influence radius of each kernel point.
        bias: add a learnable bias (every KPConv of the backbone has one).
        chunk_elements: queries are processed in chunks so that a chunk's (c, H, K, 3) influence
            temporaries hold about this many floats (memory bound for 100k-point clouds); None
            (default): ``CHUNK_ELEMENTS`` on the CPU, ``FEWEST_OPS_CHUNK_ELEMENTS`` on a GPU.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        bias: bool = True,
        chunk_elements: int | None = None,
    ):
        super().__init__()
        if sigma <= 0:
            raise ValueError(f"KPConv: sigma must be positive, got {sigma}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.radius = float(radius)
        self.sigma = float(sigma)
        self.chunk_elements = None if chunk_elements is None else int(chunk_elements)
        self.weights = nn.Parameter(torch.zeros(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", kernel_points(radius, kernel_size), persistent=False)
        self.reset_parameters()

    def store_kernel_points(self) -> None:
        """Make ``kernel_points`` part of the state dict, so that loading weights also loads their
        kernel points (GeoTransformer's are randomly rotated per layer; ours are the fixed table,
        docs/design.md, Design decisions)."""
        self._non_persistent_buffers_set.discard("kernel_points")

    def reset_parameters(self) -> None:
        # torch's fan-in of a (K, C_in, C_out) tensor is C_in * C_out, so both bounds are
        # 1/sqrt(C_in * C_out), as GeoTransformer's initialisation.
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        if self.bias is not None:
            fan_in, _ = nn.init._calculate_fan_in_and_fan_out(self.weights)
            bound = 1.0 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(
        self, s_feats: torch.Tensor, q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor
    ) -> torch.Tensor:
        """Args:
            s_feats: ``(Ns, C_in)`` support features.
            q_points: ``(Nq, 3)`` query points.
            s_points: ``(Ns, 3)`` support points.
            neighbors: ``(Nq, H) int64`` indices into the support, padded with ``Ns``.

        Returns:
            ``(Nq, C_out)`` query features.
        """
        if s_feats.dim() != 2 or s_feats.shape[1] != self.in_channels:
            raise ValueError(f"KPConv.forward: s_feats must be (Ns, {self.in_channels}), got {tuple(s_feats.shape)}")
        if neighbors.dim() != 2 or neighbors.shape[0] != q_points.shape[0]:
            raise ValueError(
                f"KPConv.forward: neighbors must be (Nq={q_points.shape[0]}, H), got {tuple(neighbors.shape)}"
            )
        if self._use_fused(s_feats):
            return self._forward_fused(s_feats, q_points, s_points, neighbors)
        s_points = torch.cat([s_points, s_points.new_full((1, 3), SHADOW_COORD)], 0)
        s_feats = torch.cat([s_feats, s_feats.new_zeros((1, s_feats.shape[1]))], 0)
        num_q, h = neighbors.shape
        k = self.kernel_size
        per_query = max(1, h * max(k + 3, self.in_channels) + k * self.in_channels)
        chunk = max(1, self._chunk_budget(s_feats.device) // per_query)
        weights = self.weights.reshape(k * self.in_channels, self.out_channels)
        outs = []
        for start in range(0, num_q, chunk):
            outs.append(
                self._chunk(
                    s_feats, s_points, q_points[start : start + chunk], neighbors[start : start + chunk], weights
                )
            )
        out = torch.cat(outs, 0) if len(outs) != 1 else outs[0]
        if num_q == 0:
            out = s_feats.new_zeros((0, self.out_channels))
        if self.bias is not None:
            out = out + self.bias
        return out

    def _chunk_budget(self, device: torch.device) -> int:
        if self.chunk_elements is not None:
            return self.chunk_elements
        return FEWEST_OPS_CHUNK_ELEMENTS if fewest_ops(device) else CHUNK_ELEMENTS

    def _use_fused(self, s_feats: torch.Tensor) -> bool:
        """The C++ aggregation serves CPU inference (no gradient, float32/float64, no autocast)."""
        if s_feats.device.type != "cpu" or s_feats.dtype not in (torch.float32, torch.float64):
            return False
        if torch.is_autocast_enabled("cpu") or not _fused_available():
            return False
        return not (torch.is_grad_enabled() and (s_feats.requires_grad or self.weights.requires_grad))

    def _forward_fused(self, s_feats, q_points, s_points, neighbors):
        """:meth:`forward` through ``oaaformer._ext.kpconv_aggregate``: the influences are computed
        on the fly inside the neighbour loop (no ``(c, H, K)`` influence, ``(c, H, C_in)`` gather or
        count temporaries); the same formula as :meth:`_chunk` (tested against it in float64)."""
        from oaaformer.ops._ext_loader import ext

        dtype = s_feats.dtype
        fn = ext().kpconv_aggregate if dtype == torch.float32 else ext().kpconv_aggregate_f64

        def arr(t):
            return t.detach().to(dtype).contiguous().numpy()

        feats = s_feats.detach().contiguous()
        sums, s_np, f_np, kp = arr(feats.sum(-1)), arr(s_points), feats.numpy(), arr(self.kernel_points)
        nb = neighbors.detach().to(torch.int64).contiguous()
        num_q, k = nb.shape[0], self.kernel_size
        weights = self.weights.detach().reshape(k * self.in_channels, self.out_channels).to(dtype)
        chunk = max(1, min(self._chunk_budget(s_feats.device), FUSED_CHUNK_ELEMENTS) // max(1, k * self.in_channels))
        threads = torch.get_num_threads()
        out = torch.empty((num_q, self.out_channels), dtype=dtype)
        for start in range(0, num_q, chunk):
            end = min(start + chunk, num_q)
            agg, count = fn(arr(q_points[start:end]), s_np, f_np, sums, nb[start:end].numpy(), kp, self.sigma, threads)
            torch.mm(torch.from_numpy(agg).view(end - start, -1), weights, out=out[start:end])
            out[start:end].div_(torch.from_numpy(count).to(dtype).unsqueeze(1))
        if self.bias is not None:
            out.add_(self.bias.detach().to(dtype))
        return out

    def _chunk(self, s_feats, s_points, q_points, idx, weights):
        y = s_points[idx] - q_points.unsqueeze(1)  # (c, H, 3)
        # |y - x_k|^2 = |y|^2 - 2 y.x_k + |x_k|^2 without the (c, H, K, 3) difference tensor
        with torch.autocast(device_type=y.device.type, enabled=False):  # geometry stays float32
            y = y if y.dtype == torch.float64 else y.float()
            kp = self.kernel_points.to(y.dtype)
            d2 = (y * y).sum(-1, keepdim=True) - 2.0 * (y @ kp.t()) + (kp * kp).sum(-1)  # (c, H, K)
        influence = torch.clamp(1.0 - torch.sqrt(torch.clamp(d2, min=0.0)) / self.sigma, min=0.0)
        nbr_feats = index_rows(s_feats, idx)  # (c, H, C_in)
        weighted = torch.matmul(influence.transpose(1, 2), nbr_feats)  # (c, K, C_in)
        out = weighted.reshape(weighted.shape[0], -1) @ weights  # (c, C_out)
        count = (nbr_feats.sum(-1) > 0).sum(-1).clamp(min=1)  # (c,)
        return out / count.unsqueeze(1).to(out.dtype)

    def extra_repr(self) -> str:
        return (
            f"kernel_size={self.kernel_size}, in_channels={self.in_channels}, "
            f"out_channels={self.out_channels}, radius={self.radius:g}, sigma={self.sigma:g}, "
            f"bias={self.bias is not None}"
        )
