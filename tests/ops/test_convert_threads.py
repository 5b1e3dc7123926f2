"""The shared input helpers (oaaformer.ops._convert) and the thread-count controls."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oaaformer import ops
from oaaformer.ops import _convert as cv


def test_as_points_converts_layout_and_dtype():
    a = np.arange(12, dtype=np.float64).reshape(3, 4)[:, :3]
    out = cv.as_points(a, "f")
    assert out.dtype == np.float32 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, a)
    t = torch.arange(9, dtype=torch.float32).reshape(3, 3)
    assert np.shares_memory(cv.as_points(t, "f"), t.numpy())  # no copy for a ready tensor


def test_as_float_array_shapes_and_finite():
    assert cv.as_float_array(np.zeros(5), "f", "w", shape=(5,)).shape == (5,)
    with pytest.raises(ValueError, match=r"^f: w must be \(5,\) float32, got shape \(4,\)"):
        cv.as_float_array(np.zeros(4), "f", "w", shape=(5,))
    with pytest.raises(ValueError, match="^f: w must have finite values"):
        cv.as_float_array(np.array([1.0, np.nan]), "f", "w", shape=(None,), check_finite=True)


def test_kind_and_to_kind():
    assert cv.array_kind(np.zeros(1), "f", "x") == "numpy"
    assert cv.array_kind(torch.zeros(1), "f", "x") == "torch"
    with pytest.raises(TypeError, match="^f: x must be a numpy array or CPU torch tensor, got list"):
        cv.array_kind([1], "f", "x")
    out = cv.to_kind(ops.KnnResult(np.zeros(2), np.ones(2)), "torch")
    assert isinstance(out, ops.KnnResult) and isinstance(out.indices, torch.Tensor)
    assert isinstance(cv.to_kind(np.zeros(2), "numpy"), np.ndarray)


def test_scalars():
    assert cv.as_real(np.float32(0.5), "f", "r") == 0.5
    assert cv.as_real(torch.tensor(0.25), "f", "r") == 0.25
    assert cv.as_int(np.int64(3), "f", "k", minimum=1) == 3
    with pytest.raises(TypeError):
        cv.as_int(True, "f", "k")
    with pytest.raises(ValueError, match="^f: k must be >= 1, got 0"):
        cv.as_int(0, "f", "k", minimum=1)


def test_set_and_env_thread_count(monkeypatch):
    monkeypatch.delenv("OAAFORMER_NUM_THREADS", raising=False)
    from oaaformer import _ext

    assert ops.get_num_threads() == _ext.hardware_threads()
    monkeypatch.setenv("OAAFORMER_NUM_THREADS", "1")
    assert ops.get_num_threads() == 1
    two = min(2, _ext.hardware_threads())
    try:
        ops.set_num_threads(two)  # explicit setting wins over the environment
        assert ops.get_num_threads() == two
    finally:
        ops.set_num_threads(None)
    assert ops.get_num_threads() == 1
    monkeypatch.setenv("OAAFORMER_NUM_THREADS", "zero")
    with pytest.raises(ValueError, match="OAAFORMER_NUM_THREADS must be an int >= 1"):
        ops.get_num_threads()
    with pytest.raises(ValueError, match="^set_num_threads: n must be >= 1"):
        ops.set_num_threads(0)
    with pytest.raises(TypeError, match="^set_num_threads: n must be an int"):
        ops.set_num_threads(1.5)


def _kernels_run():
    """Every kernel that takes a thread count, on inputs large enough to open parallel regions."""
    from oaaformer.registration import fsr

    rng = np.random.default_rng(0)
    pts = rng.random((5000, 3), dtype=np.float32)
    lens = np.array([5000])
    assert ops.knn(pts, pts, 2).indices.shape == (5000, 2)
    assert ops.radius_neighbors(pts, pts, lens, lens, 0.05, 8).shape[0] == 5000
    assert ops.grid_subsample(pts, lens, 0.1).lengths.sum() > 0
    src = rng.random((300, 3))
    return fsr(src, src + 0.2)


def test_thread_counts_above_the_hardware_are_capped_with_a_warning(monkeypatch):
    """100000 threads once crashed OpenMP (segfault); now capped at the hardware count."""
    from oaaformer import _ext

    hw = _ext.hardware_threads()
    monkeypatch.setenv("OAAFORMER_NUM_THREADS", "100000")
    # the environment warning comes once per value and process: forget an earlier test's
    monkeypatch.setattr(ops._threads, "_warned_env", None)
    with pytest.warns(ops.ThreadCountWarning, match=f"OAAFORMER_NUM_THREADS=100000 is more than the {hw} "):
        assert ops.get_num_threads() == hw
    _kernels_run()
    monkeypatch.delenv("OAAFORMER_NUM_THREADS")
    try:
        with pytest.warns(ops.ThreadCountWarning, match=f"^set_num_threads: n=100000 .* using {hw}$"):
            ops.set_num_threads(100000)
        assert ops.get_num_threads() == hw
        _kernels_run()
    finally:
        ops.set_num_threads(None)
    from oaaformer.registration import fsr

    src = np.random.default_rng(1).random((50, 3))
    with pytest.warns(ops.ThreadCountWarning, match="^fsr: num_threads=100000"):
        res = fsr(src, src + 0.2, num_threads=100000)
    assert res.status == 0
    np.testing.assert_allclose(res.transform[:3, 3], [0.2, 0.2, 0.2], atol=1e-6)


def test_the_core_caps_a_thread_count_given_directly():
    """Callers of the C++ module that bypass the Python checks are capped there too."""
    from oaaformer import _ext

    pts = np.random.default_rng(0).random((20000, 3), dtype=np.float32)
    lens = np.array([20000])
    idx, _ = _ext.knn(pts, pts, lens, lens, 2, 100000)
    ref, _ = _ext.knn(pts, pts, lens, lens, 2, 1)
    np.testing.assert_array_equal(idx, ref)
