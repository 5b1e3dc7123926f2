"""The ops in a forked child (a DataLoader worker) after the parent ran a parallel region.

GNU libgomp deadlocks in that situation; the core detects it and runs the child serially."""

import multiprocessing as mp

import numpy as np
import pytest

from oaaformer import _ext
from oaaformer.ops import get_num_threads, grid_subsample, knn, set_num_threads

pytestmark = pytest.mark.skipif(not _ext.have_openmp(), reason="built without OpenMP: nothing to deadlock")


def _clouds(seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0.0, 1.0, size=(40000, 3)).astype(np.float32)
    return pts, np.array([20000, 20000], dtype=np.int64)


def _work():
    pts, lens = _clouds()
    sub, sub_lens = grid_subsample(pts, lens, 0.02)
    idx, _ = knn(sub, sub, 8, sub_lens, sub_lens)
    return sub, sub_lens, idx


def _child(queue):
    set_num_threads(2)  # the child asks for threads; the core must still run serially
    sub, sub_lens, idx = _work()
    queue.put((_ext.serial_after_fork(), sub, sub_lens, idx))


def test_forked_child_after_parallel_region_does_not_hang():
    before = get_num_threads()
    set_num_threads(2)
    try:
        expected = _work()  # parallel regions in the parent (batched clouds, 2 threads)
        assert not _ext.serial_after_fork()
        ctx = mp.get_context("fork")
        queue = ctx.Queue()
        proc = ctx.Process(target=_child, args=(queue,))
        proc.start()
        try:
            serial, sub, sub_lens, idx = queue.get(timeout=120)
        finally:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
        assert serial, "the forked child should have switched to serial kernels"
        np.testing.assert_array_equal(sub, expected[0])
        np.testing.assert_array_equal(sub_lens, expected[1])
        np.testing.assert_array_equal(idx, expected[2])
    finally:
        set_num_threads(before)
