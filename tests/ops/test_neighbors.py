"""radius_neighbors and knn vs the brute-force numpy oracles (oaaformer.ops._reference)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from oaaformer import ops
from oaaformer.ops._reference import knn_ref, radius_neighbors_ref

from ._cases import adversarial_batches, lattice_batch, random_batch


def _check_radius(q, s, ql, sl, r, m):
    got = ops.radius_neighbors(q, s, ql, sl, r, m)
    ref = radius_neighbors_ref(q, s, ql, sl, r, m)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, ref)
    return got


def _check_knn(q, s, k, ql=None, sl=None):
    idx, d2 = ops.knn(q, s, k, ql, sl)
    ref_idx, ref_d2 = knn_ref(q, s, k, ql, sl)
    assert idx.dtype == np.int64 and d2.dtype == np.float32 and idx.shape == (len(q), k)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_array_equal(d2, ref_d2)  # same float32 expression: bit-identical
    return idx, d2


# --- radius ----------------------------------------------------------------------------------
@pytest.mark.parametrize("max_neighbors", [0, 1, 8, 40, 200])
@pytest.mark.parametrize("radius", [0.05, 0.15, 2.0])
def test_radius_random_matches_reference(rng, radius, max_neighbors):
    s, sl = random_batch(rng, [300, 0, 200])
    q, ql = random_batch(rng, [100, 20, 0])
    _check_radius(q, s, ql, sl, radius, max_neighbors)
    _check_radius(s, s, sl, sl, radius, max_neighbors)


@pytest.mark.parametrize("case", range(8))
@pytest.mark.parametrize("max_neighbors", [0, 5])
def test_radius_adversarial_matches_reference(rng, case, max_neighbors):
    name, p, l = adversarial_batches(rng)[case]
    got = _check_radius(p, p, l, l, 0.3, max_neighbors)
    assert got.shape[1] >= 1


def test_radius_strict_boundary_and_ties():
    # Lattice step 0.25 (exact in float32): 6 neighbours at exactly r = 0.25 are excluded;
    # at r = 0.26 they are included and, all at the same distance, ordered by index.
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    s = (g * 0.25).astype(np.float32)
    q = np.array([[0.25, 0.25, 0.25]], np.float32)  # the centre, index 13
    n = len(s)
    assert ops.radius_neighbors(q, s, [1], [n], 0.25, 0).tolist() == [[13]]
    row = ops.radius_neighbors(q, s, [1], [n], 0.26, 0)[0].tolist()
    assert row == [13, 4, 10, 12, 14, 16, 22]


def test_radius_same_cloud_only_and_global_indices():
    s = np.array([[0, 0, 0], [5, 5, 5], [0, 0, 0.1]], np.float32)
    q = np.array([[0, 0, 0.05]], np.float32)
    # cloud 0 = support 0, cloud 1 = supports 1,2; the query is in cloud 1 -> only index 2.
    out = ops.radius_neighbors(np.concatenate([q[:0], q]), s, [0, 1], [1, 2], 1.0, 0)
    assert out.tolist() == [[2]]


def test_radius_width_rules(rng):
    s, sl = random_batch(rng, [200])
    # nothing found: one all-pad column
    far = np.full((3, 3), 100.0, np.float32)
    assert ops.radius_neighbors(far, s, [3], sl, 0.1, 0).tolist() == [[200]] * 3
    assert ops.radius_neighbors(far, s, [3], sl, 0.1, 16).shape == (3, 1)
    # max_neighbors above the largest count: K = largest count
    full = ops.radius_neighbors(s, s, sl, sl, 0.2, 0)
    found = int((full < 200).sum(1).max())
    assert full.shape[1] == found
    assert ops.radius_neighbors(s, s, sl, sl, 0.2, found + 50).shape[1] == found
    # truncation keeps the nearest
    assert np.array_equal(ops.radius_neighbors(s, s, sl, sl, 0.2, 3), full[:, :3])
    # empty support cloud: all-pad rows; empty queries: (0, 1)
    assert ops.radius_neighbors(s[:4], s[:0], [4], [0], 1.0, 5).tolist() == [[0]] * 4
    assert ops.radius_neighbors(s[:0], s, [0], sl, 1.0, 5).shape == (0, 1)


def test_radius_self_query_contains_itself(rng):
    s, sl = random_batch(rng, [300, 200])
    out = ops.radius_neighbors(s, s, sl, sl, 0.1, 10)
    np.testing.assert_array_equal(out[:, 0], np.arange(500))


# --- knn -------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [1, 3, 16, 250])
def test_knn_random_matches_reference(rng, k):
    s, sl = random_batch(rng, [300, 0, 200])
    q, ql = random_batch(rng, [100, 20, 30])
    _check_knn(q, s, k, ql, sl)
    _check_knn(q, s, k)  # one cloud


@pytest.mark.parametrize("case", range(8))
def test_knn_adversarial_matches_reference(rng, case):
    name, p, l = adversarial_batches(rng)[case]
    for k in (1, 4, 60):
        _check_knn(p, p, k, l, l)


def test_knn_ties_and_padding():
    s = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, 0, 0], [2, 0, 0]], np.float32)
    q = np.zeros((1, 3), np.float32)
    idx, d2 = ops.knn(q, s, 4)
    assert idx.tolist() == [[3, 0, 1, 2]] and d2.tolist() == [[0, 1, 1, 1]]
    idx, d2 = ops.knn(q, s, 7, [1], [5])
    assert idx[0, 5:].tolist() == [5, 5] and np.isinf(d2[0, 5:]).all()
    idx, d2 = ops.knn(np.zeros((2, 3), np.float32), s, 2, [1, 1], [5, 0])
    assert idx[1].tolist() == [5, 5] and np.isinf(d2[1]).all()
    assert ops.knn(q[:0], s, 3).indices.shape == (0, 3)


def test_lattice_ties(rng):
    p, l = lattice_batch(rng, [300, 200], extent=3)
    _check_knn(p, p, 20, l, l)
    _check_radius(p, p, l, l, 0.5, 30)
    _check_radius(p, p, l, l, 0.5, 0)


# --- kinds, threads, GIL ---------------------------------------------------------------------
def test_torch_in_torch_out_and_conversions(rng):
    s, sl = random_batch(rng, [300, 200])
    ref = radius_neighbors_ref(s, s, sl, sl, 0.15, 20)
    ts = torch.from_numpy(s.astype(np.float64)).T.contiguous().T
    out = ops.radius_neighbors(ts, ts, torch.from_numpy(sl), torch.from_numpy(sl), 0.15, 20)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.int64
    np.testing.assert_array_equal(out.numpy(), ref)
    idx, d2 = ops.knn(ts, ts, 5, sl, sl)
    assert isinstance(idx, torch.Tensor) and d2.dtype == torch.float32
    ref_idx, ref_d2 = knn_ref(s, s, 5, sl, sl)
    np.testing.assert_array_equal(idx.numpy(), ref_idx)
    np.testing.assert_array_equal(d2.numpy(), ref_d2)
    out_np = ops.radius_neighbors(s[::1].astype(np.float64)[:, [0, 1, 2]], s, list(sl), sl, 0.15, 20)
    assert isinstance(out_np, np.ndarray)
    np.testing.assert_array_equal(out_np, ref)


def test_thread_count_does_not_change_results(rng):
    s, sl = random_batch(rng, [20_000, 5000])
    q, ql = random_batch(rng, [3000, 4000])
    res = {}
    try:
        for n in (1, 2):
            ops.set_num_threads(n)
            assert ops.get_num_threads() == n
            res[n] = (
                ops.radius_neighbors(q, s, ql, sl, 0.03, 0),
                ops.radius_neighbors(s, s, sl, sl, 0.03, 12),
                *ops.knn(q, s, 9, ql, sl),
            )
    finally:
        ops.set_num_threads(None)
    for a, b in zip(res[1], res[2]):
        np.testing.assert_array_equal(a, b)


def test_calls_from_several_python_threads(rng):
    # The kernels release the GIL; concurrent calls must stay correct.
    s, sl = random_batch(rng, [4000])
    ref = ops.knn(s, s, 8).indices
    out = [None] * 4

    def work(i):
        out[i] = ops.knn(s, s, 8).indices

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for o in out:
        np.testing.assert_array_equal(o, ref)


# --- properties ------------------------------------------------------------------------------
@st.composite
def _pair(draw):
    B = draw(st.integers(1, 3))
    qs = draw(st.lists(st.integers(0, 25), min_size=B, max_size=B))
    ss = draw(st.lists(st.integers(0, 25), min_size=B, max_size=B))
    coord = st.one_of(st.floats(-3, 3, width=32), st.integers(-4, 4).map(lambda i: i * 0.5))
    q = draw(hnp.arrays(np.float32, (sum(qs), 3), elements=coord))
    s = draw(hnp.arrays(np.float32, (sum(ss), 3), elements=coord))
    return q, s, np.array(qs, np.int64), np.array(ss, np.int64)


@settings(max_examples=50, deadline=None)
@given(_pair(), st.sampled_from([0.5, 1.0, 1.7]), st.integers(0, 12))
def test_property_radius_matches_reference(pair, radius, max_neighbors):
    q, s, ql, sl = pair
    out = _check_radius(q, s, ql, sl, radius, max_neighbors)
    assert out.shape[1] >= 1 and ((out >= 0) & (out <= len(s))).all()


@settings(max_examples=50, deadline=None)
@given(_pair(), st.integers(1, 30))
def test_property_knn_matches_reference(pair, k):
    q, s, ql, sl = pair
    idx, d2 = _check_knn(q, s, k, ql, sl)
    finite = np.where(np.isfinite(d2), d2, np.float32(3e38))
    assert (np.diff(finite, axis=1) >= 0).all()  # ascending, padding last


# --- bad input -------------------------------------------------------------------------------
_S = np.zeros((4, 3), np.float32)
_NAN = np.array([[0, 0, np.nan]] * 4, np.float32)


@pytest.mark.parametrize(
    "args, exc, needle",
    [
        ((np.zeros((4, 2)), _S, [4], [4], 0.1, 5), ValueError, r"queries must be \(N, 3\)"),
        ((_S, np.zeros((2, 4, 3)), [4], [4], 0.1, 5), ValueError, r"supports must be \(N, 3\)"),
        ((_S, _S, [3], [4], 0.1, 5), ValueError, "query_lengths must sum to 4"),
        ((_S, _S, [4], [2, 1], 0.1, 5), ValueError, "support_lengths must sum to 4"),
        ((_S, _S, [5, -1], [4, 0], 0.1, 5), ValueError, "query_lengths entries must be >= 0"),
        ((_S, _S, [4], [2, 2], 0.1, 5), ValueError, "same length B"),
        ((_S, _S, [4], [4], 0.0, 5), ValueError, "radius must be a finite number > 0"),
        ((_S, _S, [4], [4], -1.0, 5), ValueError, "radius must be a finite number > 0"),
        ((_S, _S, [4], [4], float("inf"), 5), ValueError, "radius must be a finite number > 0"),
        ((_S, _S, [4], [4], float("nan"), 5), ValueError, "radius must be a finite number > 0"),
        ((_S, _S, [4], [4], 0.1, 2.5), TypeError, "max_neighbors must be an int"),
        ((_NAN, _S, [4], [4], 0.1, 5), ValueError, "queries must have finite coordinates"),
        (
            (_S, np.array([[np.inf, 0, 0]] * 4, np.float32), [4], [4], 0.1, 5),
            ValueError,
            "supports must have finite coordinates",
        ),
        ((_S, np.full((4, 3), 1e20, np.float32), [4], [4], 0.1, 5), ValueError, r"\|x\| <= 1e\+18"),
        ((_S, _S.astype(np.float16), [4], [4], 0.1, 5), TypeError, "supports must be float32 or float64"),
        ((None, _S, [4], [4], 0.1, 5), TypeError, "queries must be a numpy array"),
    ],
)
def test_radius_bad_input(args, exc, needle):
    with pytest.raises(exc, match="^radius_neighbors: .*" + needle):
        ops.radius_neighbors(*args)


@pytest.mark.parametrize(
    "args, exc, needle",
    [
        ((_S, _S, 0), ValueError, "k must be >= 1"),
        ((_S, _S, -3), ValueError, "k must be >= 1"),
        ((_S, _S, 2.0), TypeError, "k must be an int"),
        ((_S, _S, 2, [4]), ValueError, "must be given together"),
        ((_S, _S, 2, None, [4]), ValueError, "must be given together"),
        ((_S, _S, 2, [4], [1, 3]), ValueError, "same length B"),
        ((_S, _S, 2, [4], [5]), ValueError, "support_lengths must sum to 4"),
        ((_S, _S, 2, [-1, 5], [0, 4]), ValueError, "query_lengths entries must be >= 0"),
        ((_S[:, :2], _S, 2), ValueError, r"queries must be \(N, 3\)"),
        ((_S, _NAN, 2), ValueError, "supports must have finite coordinates"),
        ((torch.zeros(4, 3, dtype=torch.int32), _S, 2), TypeError, "queries must be float32"),
    ],
)
def test_knn_bad_input(args, exc, needle):
    with pytest.raises(exc, match="^knn: .*" + needle):
        ops.knn(*args)


def test_private_module_rejects_bad_input_without_crashing():
    from oaaformer import _ext

    L = np.array([4])
    with pytest.raises(ValueError, match="radius_neighbors: query_lengths and support_lengths"):
        _ext.radius_neighbors(_S, _S, L, np.array([2, 2]), 0.1, 5, 1)
    with pytest.raises(ValueError, match="radius_neighbors: radius must be"):
        _ext.radius_neighbors(_S, _S, L, L, -0.1, 5, 1)
    with pytest.raises(ValueError, match="knn: k must be >= 1"):
        _ext.knn(_S, _S, L, L, 0, 1)
    with pytest.raises(ValueError, match="knn: support_lengths entries must be >= 0"):
        _ext.knn(_S, _S, np.array([0, 4]), np.array([-1, 5]), 2, 1)


# --- both search structures ------------------------------------------------------------------
@pytest.mark.parametrize("method", [1, 2])  # 1: kd-tree, 2: cell grid (forced)
@pytest.mark.parametrize("max_neighbors", [0, 6, 300])
def test_radius_tree_and_grid_paths_match_reference(rng, method, max_neighbors):
    from oaaformer import _ext

    cases = [
        random_batch(rng, [400, 0, 250], scale=2.0, offset=-1.0),
        lattice_batch(rng, [300, 200], extent=4),
        random_batch(rng, [200], scale=1.0, offset=1e4),
    ]
    for p, l in cases:
        q, ql = p, l
        for r in (0.25, 0.6):
            got = _ext.radius_neighbors(q, p, ql, l, r, max_neighbors, 2, method)
            np.testing.assert_array_equal(got, radius_neighbors_ref(q, p, ql, l, r, max_neighbors))
        # queries outside the supports' grid (far away and partly overlapping)
        far = (p[:50] + np.float32(0.7)).astype(np.float32)
        fl = np.array([50] + [0] * (len(l) - 1))
        got = _ext.radius_neighbors(far, p, fl, l, 0.3, max_neighbors, 1, method)
        np.testing.assert_array_equal(got, radius_neighbors_ref(far, p, fl, l, 0.3, max_neighbors))


@pytest.mark.parametrize("method", [0, 1, 2])  # auto, kd-tree, grid (+ exact fallbacks)
def test_knn_tree_and_grid_paths_match_reference(rng, method):
    from oaaformer import _ext

    s, sl = random_batch(rng, [1500, 0, 700], scale=2.0)
    # queries: near the supports, a few outliers (grid -> brute force), and a far cluster of
    # > 32 queries in cloud 2 (grid -> kd-tree)
    near = (s[:400] + rng.normal(0, 0.01, (400, 3))).astype(np.float32)
    outliers = np.array([[5, 5, 5], [-3, 0, 0], [0, 9, 0]], np.float32)
    far = (rng.random((60, 3)) + 20).astype(np.float32)
    q = np.concatenate([near, outliers, far[:0], s[1500:1600], far])
    ql = np.array([403, 0, 160])
    for k in (1, 16, 40):
        idx, d2 = _ext.knn(q, s, ql, sl, k, 2, method)
        ref_idx, ref_d2 = knn_ref(q, s, k, ql, sl)
        np.testing.assert_array_equal(idx, ref_idx)
        np.testing.assert_array_equal(d2, ref_d2)


def test_knn_lattice_ties_all_paths(rng):
    from oaaformer import _ext

    p, l = lattice_batch(rng, [900], step=0.1, extent=8)
    ref = knn_ref(p, p, 12, l, l)
    for method in (0, 1, 2):
        idx, d2 = _ext.knn(p, p, l, l, 12, 2, method)
        np.testing.assert_array_equal(idx, ref[0])
        np.testing.assert_array_equal(d2, ref[1])
