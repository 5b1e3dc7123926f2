"""Neighbourhood ops on packed point-cloud batches, backed by the C++ core (``oaaformer._ext``).

Packed batches: clouds concatenated on axis 0, ``lengths (B,) int64`` gives each cloud's size.
Inputs are numpy arrays or CPU torch tensors (float32/float64 points, any layout); outputs have
the kind of the first point argument. The GIL is released while the kernels run.

- ``grid_subsample(points, lengths, voxel_size) -> (points, lengths)``
- ``radius_neighbors(queries, supports, query_lengths, support_lengths, radius, max_neighbors)``
- ``knn(queries, supports, k, query_lengths=None, support_lengths=None) -> (indices, sq_distances)``
- ``set_num_threads(n)`` / ``get_num_threads()`` (default: env ``OAAFORMER_NUM_THREADS``, else
  all cores; a count above the hardware's is capped at it with a ``ThreadCountWarning``);
  results are identical for every thread count.
"""

from ._threads import ThreadCountWarning, get_num_threads, set_num_threads
from .grid_subsample import GridSubsampleResult, grid_subsample
from .neighbors import KnnResult, knn, radius_neighbors

__all__ = [
    "grid_subsample",
    "radius_neighbors",
    "knn",
    "set_num_threads",
    "get_num_threads",
    "ThreadCountWarning",
    "GridSubsampleResult",
    "KnnResult",
]
