"""grid_subsample vs the brute-force numpy oracle (oaaformer.ops._reference)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from oaaformer import ops
from oaaformer.ops._reference import grid_subsample_ref

from ._cases import adversarial_batches, lattice_batch, random_batch


def _sorted(points, lengths):
    """Each cloud's rows in lexicographic order: the op lists voxels in the official hash map's
    order (checked against that map in csrc/tests and against the official extension in
    tests/models/test_geotransformer_parity.py), the oracle in ascending voxel index."""
    parts, start = [], 0
    for n in np.asarray(lengths).tolist():
        part = np.asarray(points)[start : start + n]
        parts.append(part[np.lexsort(part.T[::-1])])
        start += n
    return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)


def _check(points, lengths, voxel):
    got_p, got_l = ops.grid_subsample(points, lengths, voxel)
    ref_p, ref_l = grid_subsample_ref(points, lengths, voxel)
    assert got_p.dtype == np.float32 and got_l.dtype == np.int64
    assert got_p.shape == ref_p.shape
    np.testing.assert_array_equal(got_l, ref_l)
    # same voxels, same float32 sums: bit-identical
    np.testing.assert_array_equal(_sorted(got_p, got_l), _sorted(ref_p, ref_l))
    return got_p, got_l


@pytest.mark.parametrize("voxel", [0.05, 0.2, 1.0])
@pytest.mark.parametrize("sizes", [[500], [300, 1, 200], [0, 700, 0]])
def test_random_matches_reference(rng, sizes, voxel):
    p, l = random_batch(rng, sizes)
    _check(p, l, voxel)


@pytest.mark.parametrize("case", range(8))
def test_adversarial_matches_reference(rng, case):
    name, p, l = adversarial_batches(rng)[case]
    out_p, out_l = _check(p, l, 0.1)
    assert len(out_l) == len(l)


def test_lattice_points_on_voxel_faces(rng):
    # Points exactly on voxel faces belong to the upper voxel: floor(0.5 / 0.25) = 2.
    p, l = lattice_batch(rng, [200, 100], step=0.25)
    _check(p, l, 0.25)
    _check(p, l, 0.5)


def test_point_on_a_face_goes_where_float32_puts_it():
    # the official arithmetic: with v = 0.05, 0.35f is (0.35f - 0) / 0.05f = 7.0 in float32,
    # voxel 7 (the official extension keeps the three points apart); floor(p / v) in float64
    # (6.99999988) would have put it in voxel 6 with 0.3f
    p = np.array([[0.0, 0, 0], [0.3, 0, 0], [0.35, 0, 0]], np.float32)
    out, lens = ops.grid_subsample(p, [3], 0.05)
    assert lens.tolist() == [3]
    np.testing.assert_array_equal(_sorted(out, lens), p)


def test_origin_above_the_minimum_wraps_as_the_official_key():
    # v = 0.1, x_min = 0.9f: origin floor(0.9f * 10f) * 0.1f = 0.90000004f > 0.9f, so the first
    # point's x index is -1 and the official linear key iX + nX iY + nX nY iZ puts it in voxel
    # (nX - 1, iY - 1, iZ), the second point's: one barycentre of the two (as the official extension)
    p = np.array([[0.9, 0.95, 0.95], [1.25, 0.85, 0.95], [1.0, 0.0, 0.0]], np.float32)
    out, lens = ops.grid_subsample(p, [3], 0.1)
    assert lens.tolist() == [2]
    f = np.float32
    np.testing.assert_array_equal(
        _sorted(out, lens),
        np.array([[1, 0, 0], [(f(0.9) + f(1.25)) * f(0.5), (f(0.95) + f(0.85)) * f(0.5), 0.95]], np.float32),
    )


def test_hand_computed():
    p = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.5, 0, 0], [-0.1, 0, 0], [0.49, 0.2, 0]], np.float32)
    out, lens = ops.grid_subsample(p, [5], 0.5)
    # voxels [-0.5, 0) [0, 0.5) [0.5, 1) in x: [-0.1], [0, 0.1, 0.49/0.2], [0.5]
    expected = np.array([[-0.1, 0, 0], [(0.0 + 0.1 + 0.49) / 3, 0.2 / 3, 0], [0.5, 0, 0]], np.float32)
    np.testing.assert_allclose(_sorted(out, lens), expected, rtol=0, atol=1e-7)
    assert lens.tolist() == [3]


def test_one_voxel_gives_mean(rng):
    p = (0.31 + 0.05 * rng.random((100, 3))).astype(np.float32)
    out, lens = ops.grid_subsample(p, [100], 1.0)
    assert lens.tolist() == [1]
    np.testing.assert_allclose(out[0], p.astype(np.float64).mean(0), rtol=1e-6)


def test_duplicates_counted_with_multiplicity():
    p = np.array([[0.1, 0.1, 0.1]] * 3 + [[0.4, 0.4, 0.4]], np.float32)
    out, _ = ops.grid_subsample(p, [4], 1.0)
    np.testing.assert_allclose(out[0], [0.175, 0.175, 0.175], rtol=1e-6)


def test_output_order_is_deterministic_and_one_point_per_voxel(rng):
    p, l = random_batch(rng, [2000], scale=4.0, offset=-2.0)
    out, _ = ops.grid_subsample(p, l, 0.3)
    np.testing.assert_array_equal(ops.grid_subsample(p.copy(), l, 0.3).points, out)
    keys = np.floor(out.astype(np.float64) / 0.3).astype(np.int64)  # barycentres lie inside their voxel
    assert len(np.unique(keys, axis=0)) == len(keys)


def test_torch_in_torch_out_and_conversions(rng):
    p, l = random_batch(rng, [400, 300])
    ref_p, ref_l = grid_subsample_ref(p, l, 0.1)
    t = torch.from_numpy(p.astype(np.float64)).T.contiguous().T  # float64, non-contiguous
    assert not t.is_contiguous()
    out_p, out_l = ops.grid_subsample(t, torch.from_numpy(l), 0.1)
    assert isinstance(out_p, torch.Tensor) and out_p.dtype == torch.float32
    assert isinstance(out_l, torch.Tensor) and out_l.dtype == torch.int64
    np.testing.assert_array_equal(_sorted(out_p.numpy(), out_l.numpy()), _sorted(ref_p, ref_l))
    np.testing.assert_array_equal(out_l.numpy(), ref_l)
    # numpy float64 with a stride, lengths as a list and int32 array
    out2 = ops.grid_subsample(np.asfortranarray(p.astype(np.float64)), list(l), 0.1)
    assert isinstance(out2.points, np.ndarray)
    np.testing.assert_array_equal(_sorted(out2.points, out2.lengths), _sorted(ref_p, ref_l))
    out3 = ops.grid_subsample(p, l.astype(np.int32), 0.1)
    np.testing.assert_array_equal(out3.lengths, ref_l)
    # requires_grad tensors are accepted (preprocessing is not differentiable)
    ops.grid_subsample(torch.from_numpy(p).requires_grad_(), l, 0.1)


def test_thread_count_does_not_change_results(rng):
    p, l = random_batch(rng, [120_000], scale=3.0)  # single cloud: parallel key passes
    pb, lb = random_batch(rng, [5000, 0, 7000, 3000])  # several clouds: parallel over clouds
    try:
        ops.set_num_threads(1)
        a, b = ops.grid_subsample(p, l, 0.05), ops.grid_subsample(pb, lb, 0.05)
        ops.set_num_threads(2)
        c, d = ops.grid_subsample(p, l, 0.05), ops.grid_subsample(pb, lb, 0.05)
    finally:
        ops.set_num_threads(None)
    for x, y in [(a, c), (b, d)]:
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.lengths, y.lengths)
    np.testing.assert_array_equal(_sorted(b.points, b.lengths), _sorted(*grid_subsample_ref(pb, lb, 0.05)))


@st.composite
def _batches(draw):
    sizes = draw(st.lists(st.integers(0, 40), min_size=0, max_size=4))
    n = sum(sizes)
    coord = st.one_of(st.floats(-50, 50, width=32), st.integers(-8, 8).map(lambda i: i * 0.25))  # exact voxel faces
    pts = draw(hnp.arrays(np.float32, (n, 3), elements=coord))
    voxel = draw(st.sampled_from([0.25, 0.1, 1.0, 3.7, 1e-3]))
    return pts, np.array(sizes, dtype=np.int64), voxel


@settings(max_examples=60, deadline=None)
@given(_batches())
def test_property_matches_reference(batch):
    pts, lengths, voxel = batch
    out_p, out_l = _check(pts, lengths, voxel)
    assert out_l.sum() == len(out_p) and (out_l <= lengths).all()
    assert ((out_l > 0) == (lengths > 0)).all()


# --- bad input -------------------------------------------------------------------------------
_P = np.zeros((4, 3), np.float32)


@pytest.mark.parametrize(
    "args, exc, needle",
    [
        ((np.zeros((4, 2)), [4], 0.1), ValueError, "points must be (N, 3)"),
        ((np.zeros((4, 3, 1)), [4], 0.1), ValueError, "points must be (N, 3)"),
        ((np.zeros(12), [12], 0.1), ValueError, "points must be (N, 3)"),
        ((_P, [3], 0.1), ValueError, "lengths must sum to 4"),
        ((_P, [5, -1], 0.1), ValueError, "lengths entries must be >= 0"),
        ((_P, [[4]], 0.1), ValueError, "lengths must be (B,)"),
        ((_P, [4.0], 0.1), TypeError, "lengths must be integer"),
        ((_P, [4], 0.0), ValueError, "voxel_size must be a finite number > 0"),
        ((_P, [4], -0.1), ValueError, "voxel_size must be a finite number > 0"),
        ((_P, [4], float("nan")), ValueError, "voxel_size must be a finite number > 0"),
        ((_P, [4], float("inf")), ValueError, "voxel_size must be a finite number > 0"),
        ((_P, [4], "0.1"), TypeError, "voxel_size must be a real number"),
        ((_P, [4], True), TypeError, "voxel_size must be a real number"),
        ((_P.tolist(), [4], 0.1), TypeError, "points must be a numpy array or CPU torch tensor"),
        ((_P.astype(np.int64), [4], 0.1), TypeError, "points must be float32 or float64"),
        ((np.array([[0, 0, np.nan]] * 4, np.float32), [4], 0.1), ValueError, "finite"),
        ((np.array([[0, np.inf, 0]] * 4), [4], 0.1), ValueError, "finite"),
        ((np.full((4, 3), 1e30, np.float32), [4], 1e-30), ValueError, "voxel_size too small"),
        ((_P, [4], 1e-50), ValueError, "voxel_size must be within the float32 range"),
        ((_P, [4], 1e39), ValueError, "voxel_size must be within the float32 range"),
    ],
)
def test_bad_input(args, exc, needle):
    with pytest.raises(exc, match="^grid_subsample: .*" + needle.replace("(", r"\(").replace(")", r"\)")):
        ops.grid_subsample(*args)


def test_private_module_rejects_bad_input_without_crashing():
    from oaaformer import _ext

    with pytest.raises(ValueError, match="lengths entries must be >= 0"):
        _ext.grid_subsample(_P, np.array([-2, 6]), 0.1, 1)
    with pytest.raises(ValueError, match=r"points must be \(N, 3\)"):
        _ext.grid_subsample(np.zeros((4, 2), np.float32), np.array([4]), 0.1, 1)
