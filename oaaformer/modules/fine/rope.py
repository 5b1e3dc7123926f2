"""Position codes on 3D coordinates for the fine level (paper Section 3.3; construction in
docs/design.md, Design decisions).

Two codes, both built from the same frequencies ``omega_m = 10000 ** (-m / M)`` on the scaled
coordinates ``u = (p - origin) / s_pe`` (``s_pe`` = fine voxel size by default):

* **Rotary (RoPE)**, per attention head of width ``d_h``: ``M = d_h // 6`` channel pairs per axis.
  Pairs ``0..M-1`` (channels ``[0, 2M)``) rotate with x, pairs ``M..2M-1`` (``[2M, 4M)``) with y,
  pairs ``2M..3M-1`` (``[4M, 6M)``) with z; the ``d_h - 6M`` remaining channels pass through
  untouched. Pair ``(2p, 2p+1)`` of axis ``a = p // M``, ``m = p % M`` is rotated by
  ``theta = u_a * omega_m``: ``(x0, x1) -> (x0 cos - x1 sin, x0 sin + x1 cos)``.
  Hence ``(R(p_i) a) . (R(p_j) b) = a . R(p_j - p_i) b``: scores depend on relative position only
  (translation invariant), but **not** rotation invariant (a rotation of the cloud changes
  ``p_j - p_i``), contrary to the paper's wording.
* **Absolute** (Table 7 ablation): ``[sin(u_a w_0), cos(u_a w_0), sin(u_a w_1), ...]`` per axis in
  the same channel layout (axis ``a`` at ``[2aF, 2(a+1)F)``), zero-padded to the feature width.

``origin`` (default: the per-call minimum corner) is subtracted before scaling to keep angles
small in float32; it cancels mathematically in every relative quantity. Pass one shared origin
for both clouds of a pair (``LinearTransformer`` uses the pair's minimum corner).

Usage::

    cos, sin = rope_cos_sin(points, head_dim=64, scale=0.05, origin=corner)  # (N, 30) each
    x_rot = apply_rope(x, cos, sin)            # x (N, H, 64) -> (N, H, 64)
    pe = absolute_position_embedding(points, dim=256, scale=0.05, num_frequencies=10)  # (N, 256)
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["rope_num_pairs", "position_frequencies", "rope_cos_sin", "apply_rope", "absolute_position_embedding"]


def rope_num_pairs(head_dim: int) -> int:
    """``M = head_dim // 6``: rotated channel pairs per axis; 10 for d_h = 64."""
    if not isinstance(head_dim, int) or head_dim < 1:
        raise ValueError(f"rope_num_pairs: head_dim must be a positive int, got {head_dim!r}")
    return head_dim // 6


def position_frequencies(num_frequencies: int, device=None, dtype=torch.float32) -> Tensor:
    """``omega_m = 10000 ** (-m / M)`` for ``m = 0..M-1``. Returns ``(M,)`` of ``dtype``."""
    m = torch.arange(num_frequencies, device=device, dtype=torch.float64)
    return torch.pow(10000.0, -m / max(num_frequencies, 1)).to(dtype)


def _scaled_coordinates(points: Tensor, scale: float, origin: Tensor | None, fn: str) -> Tensor:
    if not isinstance(points, Tensor) or points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(
            f"{fn}: points must be a (N, 3) tensor, got "
            f"{tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__}"
        )
    if not points.is_floating_point():
        raise TypeError(f"{fn}: points must be floating point, got {points.dtype}")
    if not (isinstance(scale, (int, float)) and scale > 0):
        raise ValueError(f"{fn}: scale must be a positive number, got {scale!r}")
    # Angles need float32 at least (half precision loses the phase after a few radians).
    dtype = torch.float64 if points.dtype == torch.float64 else torch.float32
    pts = points.to(dtype)
    if origin is None:
        origin = pts.amin(dim=0) if pts.shape[0] > 0 else pts.new_zeros(3)
    else:
        origin = torch.as_tensor(origin, dtype=dtype, device=pts.device).reshape(3)
    return (pts - origin) / float(scale)


def rope_cos_sin(points: Tensor, head_dim: int, scale: float, origin: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Rotation angles of the 3D RoPE for each point, as cosines and sines.

    Args:
        points: ``(N, 3)`` float coordinates.
        head_dim: per-head channel count ``d_h`` (``M = d_h // 6`` pairs per axis).
        scale: ``s_pe`` (> 0), coordinates are divided by it.
        origin: ``(3,)`` subtracted first; default the minimum corner of ``points``.

    Returns:
        ``(cos, sin)``, each ``(N, 3M)`` float32 (float64 for float64 points); column ``p`` is the
        angle of channel pair ``(2p, 2p+1)``, i.e. axis ``p // M`` and frequency ``p % M``.
    """
    u = _scaled_coordinates(points, scale, origin, "rope_cos_sin")  # (N, 3)
    M = rope_num_pairs(head_dim)
    omega = position_frequencies(M, device=u.device, dtype=u.dtype)  # (M,)
    theta = (u[:, :, None] * omega[None, None, :]).reshape(u.shape[0], 3 * M)  # axis-major
    return torch.cos(theta), torch.sin(theta)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate the channel pairs of ``x`` by the per-point angles of :func:`rope_cos_sin`.

    Args:
        x: ``(..., N, H, D)`` features, ``D >= 2 * P``.
        cos, sin: ``(..., N, P)`` with ``P = 3M``; broadcast over the head axis ``H``.

    Returns:
        ``(..., N, H, D)`` of ``x.dtype``: pairs ``(2p, 2p+1)`` for ``p < P`` rotated, channels
        ``[2P, D)`` returned unchanged (bit-exact). Norms of every pair are preserved.
    """
    if cos.shape != sin.shape:
        raise ValueError(
            f"apply_rope: cos and sin must have the same shape, got {tuple(cos.shape)} and {tuple(sin.shape)}"
        )
    P = cos.shape[-1]
    D = x.shape[-1]
    if x.dim() < 3 or 2 * P > D or x.shape[-3] != cos.shape[-2]:
        raise ValueError(
            f"apply_rope: x must be (..., N, H, D) with N = {cos.shape[-2]} and D >= {2 * P}, got {tuple(x.shape)}"
        )
    rot, rest = x[..., : 2 * P], x[..., 2 * P :]
    x0, x1 = rot[..., 0::2], rot[..., 1::2]  # (..., N, H, P)
    c = cos.unsqueeze(-2).to(x.dtype)
    s = sin.unsqueeze(-2).to(x.dtype)
    y = torch.stack([x0 * c - x1 * s, x0 * s + x1 * c], dim=-1).flatten(-2)
    return torch.cat([y, rest], dim=-1) if rest.shape[-1] else y


def absolute_position_embedding(
    points: Tensor, dim: int, scale: float, num_frequencies: int, origin: Tensor | None = None
) -> Tensor:
    """Absolute 3D sinusoidal code (the ``fine.pe = absolute`` ablation).

    Args:
        points: ``(N, 3)`` float coordinates.
        dim: output width ``d`` (>= ``6 * num_frequencies``).
        scale: ``s_pe`` (> 0).
        num_frequencies: ``F``; frequencies ``omega_m = 10000 ** (-m / F)``. The LTM passes
            ``d_h // 6`` (the RoPE frequencies) unless configured otherwise.
        origin: ``(3,)`` subtracted first; default the minimum corner of ``points``.

    Returns:
        ``(N, dim)`` float32 (float64 for float64 points): channel ``2aF + 2m`` is
        ``sin(u_a omega_m)``, channel ``2aF + 2m + 1`` is ``cos(u_a omega_m)``, the rest zeros.
    """
    if not isinstance(num_frequencies, int) or num_frequencies < 0 or 6 * num_frequencies > dim:
        raise ValueError(
            f"absolute_position_embedding: num_frequencies must be an int in "
            f"[0, dim // 6 = {dim // 6}], got {num_frequencies!r}"
        )
    u = _scaled_coordinates(points, scale, origin, "absolute_position_embedding")
    omega = position_frequencies(num_frequencies, device=u.device, dtype=u.dtype)
    theta = u[:, :, None] * omega[None, None, :]  # (N, 3, F)
    code = torch.stack([torch.sin(theta), torch.cos(theta)], dim=-1).reshape(u.shape[0], 6 * num_frequencies)
    return torch.nn.functional.pad(code, (0, dim - code.shape[1]))
