"""3D rotary and absolute position codes against hand formulas in float64 numpy."""

import math

import numpy as np
import pytest
import torch

from oaaformer.modules.fine.linear_attention import kernel_scores
from oaaformer.modules.fine.rope import absolute_position_embedding, apply_rope, rope_cos_sin, rope_num_pairs


def _np_rotation_blocks(point, head_dim, scale, origin):
    """(head_dim, head_dim) block-diagonal rotation of the 3D RoPE, built by loops."""
    M = head_dim // 6
    R = np.eye(head_dim)
    u = (np.asarray(point, np.float64) - origin) / scale
    for a in range(3):
        for m in range(M):
            th = u[a] * 10000.0 ** (-m / M)
            c = 2 * (a * M + m)
            R[c : c + 2, c : c + 2] = [[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]
    return R


def test_num_pairs():
    assert rope_num_pairs(64) == 10 and rope_num_pairs(16) == 2 and rope_num_pairs(5) == 0


@pytest.mark.parametrize("head_dim", [64, 16, 13])
def test_rope_matches_hand_rotation(rng, head_dim):
    pts = rng.normal(size=(5, 3)) * 2.0
    x = rng.normal(size=(5, 2, head_dim))
    origin = pts.min(axis=0)
    cos, sin = rope_cos_sin(torch.from_numpy(pts), head_dim, 0.05)  # default origin = min corner
    y = apply_rope(torch.from_numpy(x), cos, sin).numpy()
    for n in range(5):
        R = _np_rotation_blocks(pts[n], head_dim, 0.05, origin)
        for h in range(2):
            np.testing.assert_allclose(y[n, h], R @ x[n, h], rtol=1e-12, atol=1e-12)


def test_rope_preserves_norms_and_passes_through(rng):
    head_dim = 64  # M = 10: 60 rotated channels, 4 pass-through
    pts = torch.from_numpy(rng.normal(size=(20, 3))).float()
    x = torch.from_numpy(rng.normal(size=(20, 4, head_dim))).float()
    y = apply_rope(x, *rope_cos_sin(pts, head_dim, 0.05))
    assert torch.equal(y[..., 60:], x[..., 60:])  # untouched, bit-exact
    pair_x = x[..., :60].reshape(20, 4, 30, 2).norm(dim=-1)
    pair_y = y[..., :60].reshape(20, 4, 30, 2).norm(dim=-1)
    torch.testing.assert_close(pair_y, pair_x, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(y[..., :60], x[..., :60])


def test_relative_position_property(rng):
    """(R(p_i) a).(R(p_j) b) = a . R(p_j - p_i) b."""
    d = 24
    p = rng.normal(size=(2, 3))
    a, b = rng.normal(size=d), rng.normal(size=d)
    cos, sin = rope_cos_sin(torch.from_numpy(p), d, 0.3, origin=torch.zeros(3, dtype=torch.float64))
    ab = apply_rope(torch.from_numpy(np.stack([a, b])[:, None, :]), cos, sin)[:, 0].numpy()
    lhs = ab[0] @ ab[1]
    rhs = a @ _np_rotation_blocks(p[1] - p[0], d, 0.3, np.zeros(3)) @ b
    assert lhs == pytest.approx(rhs, rel=1e-12, abs=1e-12)


def _rope_scores(q, k, qp, kp, head_dim, scale=0.05):
    both = torch.cat([qp, kp])
    origin = both.amin(0)
    return kernel_scores(q, k, rope_cos_sin(qp, head_dim, scale, origin), rope_cos_sin(kp, head_dim, scale, origin))


def test_scores_translation_invariant_not_rotation_invariant(rng):
    head_dim = 64
    q = torch.from_numpy(rng.normal(size=(30, 2, head_dim)))
    k = torch.from_numpy(rng.normal(size=(40, 2, head_dim)))
    qp = torch.from_numpy(rng.uniform(0, 2, size=(30, 3)))
    kp = torch.from_numpy(rng.uniform(0, 2, size=(40, 3)))
    base = _rope_scores(q, k, qp, kp, head_dim)
    t = torch.tensor([13.7, -4.2, 250.0], dtype=torch.float64)
    moved = _rope_scores(q, k, qp + t, kp + t, head_dim)
    torch.testing.assert_close(moved, base, rtol=1e-9, atol=1e-9)
    # Not relying on the min-corner: an explicit fixed origin gives the same scores too.
    fixed = kernel_scores(
        q,
        k,
        rope_cos_sin(qp + t, head_dim, 0.05, torch.zeros(3, dtype=torch.float64)),
        rope_cos_sin(kp + t, head_dim, 0.05, torch.zeros(3, dtype=torch.float64)),
    )
    torch.testing.assert_close(fixed, base, rtol=1e-7, atol=1e-7)
    # RoPE is not rotation invariant (docs/design.md, Design decisions).
    c, s = math.cos(0.7), math.sin(0.7)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    rotated = _rope_scores(q, k, qp @ R.T, kp @ R.T, head_dim)
    assert (rotated - base).abs().max() > 1e-2 * base.abs().max()
    # And the code does carry position: moving one set alone changes the scores.
    shifted = _rope_scores(q, k, qp + 0.3, kp, head_dim)
    assert (shifted - base).abs().max() > 1e-2 * base.abs().max()


def test_translation_invariance_float32(rng):
    """With the pair's min-corner subtracted, float32 scores survive a 1 km translation."""
    head_dim = 64
    q = torch.from_numpy(rng.normal(size=(20, 1, head_dim))).float()
    k = torch.from_numpy(rng.normal(size=(25, 1, head_dim))).float()
    qp = torch.from_numpy(rng.uniform(0, 3, size=(20, 3))).float()
    kp = torch.from_numpy(rng.uniform(0, 3, size=(25, 3))).float()
    base = _rope_scores(q, k, qp, kp, head_dim)
    t = torch.tensor([1000.0, -1000.0, 500.0])
    moved = _rope_scores(q, k, qp + t, kp + t, head_dim)
    # float32 coordinates at 1 km carry ~6e-5 m error, i.e. ~1e-3 rad at s_pe = 0.05.
    torch.testing.assert_close(moved, base, rtol=5e-3, atol=5e-3 * float(base.abs().max()))


def test_absolute_pe_hand_formula(rng):
    pts = rng.normal(size=(6, 3))
    dim, F, scale = 70, 10, 0.05
    pe = absolute_position_embedding(torch.from_numpy(pts), dim, scale, F).numpy()
    assert pe.shape == (6, dim)
    u = (pts - pts.min(axis=0)) / scale
    expected = np.zeros((6, dim))
    for n in range(6):
        for a in range(3):
            for m in range(F):
                w = 10000.0 ** (-m / F)
                expected[n, 2 * a * F + 2 * m] = math.sin(u[n, a] * w)
                expected[n, 2 * a * F + 2 * m + 1] = math.cos(u[n, a] * w)
    np.testing.assert_allclose(pe, expected, rtol=1e-12, atol=1e-12)
    assert np.all(pe[:, 6 * F :] == 0)


def test_absolute_pe_float32_and_errors():
    pts = torch.rand(4, 3)
    pe = absolute_position_embedding(pts, 256, 0.05, 42)
    assert pe.dtype == torch.float32 and pe.shape == (4, 256)
    with pytest.raises(ValueError, match="num_frequencies"):
        absolute_position_embedding(pts, 30, 0.05, 6)
    with pytest.raises(ValueError, match="points"):
        rope_cos_sin(torch.rand(4, 2), 64, 0.05)
    with pytest.raises(ValueError, match="scale"):
        rope_cos_sin(pts, 64, 0.0)
    with pytest.raises(ValueError, match="apply_rope"):
        apply_rope(torch.rand(4, 2, 8), *rope_cos_sin(pts, 64, 0.05))


def test_absolute_code_of_no_points_is_empty():
    """An empty overlap region (it happens) gets a (0, dim) code, not a reshape error."""
    from oaaformer.modules.fine.rope import absolute_position_embedding

    code = absolute_position_embedding(torch.zeros(0, 3), 36, 0.05, 5, torch.zeros(3))
    assert code.shape == (0, 36)
