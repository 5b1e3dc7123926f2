"""3DMatch fragment pairs derived from the fragments' poses (no pair-list pkl needed).

Every fragment ``cloud_bin_<k>.pth`` of a 3DMatch scene has a ``cloud_bin_<k>.info.txt`` whose
first line is ``<scene> <seq> <first frame> <last frame>`` and whose next four lines are the
fragment -> world pose ``P_k``. For fragments ``i < j`` of one scene the ground truth is
``T = inv(P_i) @ P_j`` (source j -> reference i), exactly what ``gt.log`` lists.

Overlap (:func:`pair_overlap`) follows ``gt_overlap.log``: the fraction of the *reference*
fragment's points (fragment ``i``) that have a point of fragment ``j`` within a radius, both in
world coordinates. ``gt_overlap.log`` was computed on the full-resolution fragments voxelised at
1 cm with a 3 cm radius (that recipe reproduces its 4-digit values exactly on the full-resolution
pairs); on the 2.5 cm ``.pth`` fragments the same count with :data:`OVERLAP_RADIUS` = 3.5 cm
reproduces it best (mean absolute error 0.005, 95th percentile 0.021, max 0.06 over the 7150
listed pairs of five test scenes).

:func:`scene_pairs` computes all pairs of a scene once and caches them as JSON (keyed by the
sizes and mtimes of the scene's fragment files) under a cache folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "OVERLAP_RADIUS",
    "read_fragment_pose",
    "scene_fragments",
    "pair_overlap",
    "scene_pairs",
    "default_cache_dir",
    "read_scene_list",
    "find_scene_dir",
]

PathLike = str | Path

OVERLAP_RADIUS = 0.035  # metres, on the 2.5 cm fragments (see the module docstring)
_CACHE_VERSION = 1
_FRAGMENT = re.compile(r"^cloud_bin_(\d+)\.pth$")


def read_fragment_pose(path: PathLike) -> np.ndarray:
    """``cloud_bin_<k>.info.txt`` -> the fragment -> world pose ``(4,4) float64``."""
    func = "read_fragment_pose"
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{func}: expected the fragment pose file {path}, but it does not exist")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) < 5:
        raise ValueError(
            f"{func}: {path}: expected a header line '<scene> <seq> <first> <last>' and 4 rows "
            f"of the 4x4 pose, got {len(lines)} non-blank lines"
        )
    rows = []
    for k, ln in enumerate(lines[1:5]):
        try:
            row = [float(v) for v in ln.split()]
        except ValueError:
            row = []
        if len(row) != 4 or not np.all(np.isfinite(row)):
            raise ValueError(f"{func}: {path}:{k + 2}: expected 4 finite numbers (row {k} of the pose), got {ln!r}")
        rows.append(row)
    return np.asarray(rows, np.float64)


def scene_fragments(scene_dir: PathLike) -> dict[int, Path]:
    """``{fragment id: cloud_bin_<id>.pth}`` of a scene folder (fragments with a ``.info.txt``)."""
    scene_dir = Path(scene_dir)
    out = {}
    for p in scene_dir.iterdir():
        m = _FRAGMENT.match(p.name)
        if m and p.with_name(f"cloud_bin_{m.group(1)}.info.txt").is_file():
            out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def _world_points(path: Path) -> np.ndarray:
    from .formats import load_fragment

    pose = read_fragment_pose(path.with_name(path.name[: -len(".pth")] + ".info.txt"))
    pts = np.asarray(load_fragment(path), np.float64)
    return pts @ pose[:3, :3].T + pose[:3, 3]


def pair_overlap(
    ref_world: np.ndarray,
    src_world: np.ndarray,
    radius: float = OVERLAP_RADIUS,
    src_tree=None,
    ref_bounds=None,
    src_bounds=None,
) -> float:
    """Fraction of ``ref_world`` points with a ``src_world`` point within ``radius`` (both ``(N,3)``
    in one frame); ``src_tree`` (a ``cKDTree`` of ``src_world``) and the clouds' ``(min, max)``
    corners may be given precomputed."""
    from scipy.spatial import cKDTree

    ref_world = np.asarray(ref_world, np.float64)
    if len(ref_world) == 0 or len(src_world) == 0:
        return 0.0
    lo, hi = src_bounds if src_bounds is not None else (src_world.min(0), src_world.max(0))
    lo, hi = lo - radius, hi + radius
    rlo, rhi = ref_bounds if ref_bounds is not None else (ref_world.min(0), ref_world.max(0))
    if np.any(rlo > hi) or np.any(rhi < lo):  # the boxes are apart: no neighbour at all
        return 0.0
    near = np.all((ref_world >= lo) & (ref_world <= hi), axis=1)  # others cannot have a neighbour
    if not near.any():
        return 0.0
    tree = src_tree if src_tree is not None else cKDTree(src_world)
    d, _ = tree.query(ref_world[near], distance_upper_bound=radius)
    return float(np.count_nonzero(d <= radius)) / len(ref_world)


def default_cache_dir() -> Path:
    """``$OAAFORMER_CACHE/3dmatch_pairs``, else ``$XDG_CACHE_HOME`` (or ``~/.cache``) ``/oaaformer/3dmatch_pairs``."""
    base = os.environ.get("OAAFORMER_CACHE")
    if base:
        return Path(base) / "3dmatch_pairs"
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "oaaformer" / "3dmatch_pairs"


def _scene_key(scene_dir: Path, fragments: dict[int, Path], radius: float) -> str:
    h = hashlib.sha256()
    h.update(f"v{_CACHE_VERSION} r{radius!r} {scene_dir.resolve()}".encode())
    for k, p in fragments.items():
        for f in (p, p.with_name(f"cloud_bin_{k}.info.txt")):
            st = f.stat()
            h.update(f"|{f.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:20]


def scene_pairs(
    scene_dir: PathLike,
    radius: float = OVERLAP_RADIUS,
    cache_dir: PathLike | None = None,
    use_cache: bool = True,
    overlaps: bool = True,
) -> list[dict]:
    """Every pair ``i < j`` of the scene's fragments as ``{ref_frame: i, src_frame: j, overlap,
    transform (4,4) float64 = inv(P_i) @ P_j}``, sorted by ``(i, j)``.

    Overlaps are cached as JSON in ``cache_dir`` (default :func:`default_cache_dir`), keyed by the
    scene folder and the sizes + mtimes of its fragment files; transforms are re-derived from the
    poses on every call (cheap). A cache folder that cannot be written is skipped silently.
    ``overlaps=False`` skips the overlaps (``overlap`` is NaN): the pair list and GT only.
    """
    from scipy.spatial import cKDTree

    scene_dir = Path(scene_dir)
    fragments = scene_fragments(scene_dir)
    poses = {k: read_fragment_pose(p.with_name(f"cloud_bin_{k}.info.txt")) for k, p in fragments.items()}
    ids = list(fragments)
    want_overlaps = overlaps
    cache_file = None
    overlaps = None
    if not want_overlaps:
        overlaps = {(i, j): float("nan") for a, i in enumerate(ids) for j in ids[a + 1 :]}
    elif use_cache:
        cache_root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        cache_file = cache_root / f"{scene_dir.name}-{_scene_key(scene_dir, fragments, radius)}.json"
        if cache_file.is_file():
            try:
                data = json.loads(cache_file.read_text())
                overlaps = {(int(i), int(j)): float(v) for i, j, v in data["pairs"]}
            except (ValueError, KeyError, TypeError):
                overlaps = None  # unreadable cache: recompute and overwrite
    if overlaps is None:
        world = {k: _world_points(p) for k, p in fragments.items()}
        trees = {k: cKDTree(w) for k, w in world.items()}
        bounds = {k: (w.min(0), w.max(0)) for k, w in world.items()}
        overlaps = {}
        for a, i in enumerate(ids):
            for j in ids[a + 1 :]:
                overlaps[(i, j)] = pair_overlap(
                    world[i], world[j], radius, src_tree=trees[j], ref_bounds=bounds[i], src_bounds=bounds[j]
                )
        if cache_file is not None:
            _write_cache(cache_file, scene_dir, radius, overlaps)
    out = []
    for a, i in enumerate(ids):
        inv_i = np.linalg.inv(poses[i])
        for j in ids[a + 1 :]:
            out.append(
                dict(
                    ref_frame=i,
                    src_frame=j,
                    overlap=overlaps[(i, j)],
                    transform=inv_i @ poses[j],
                    ref_path=fragments[i],
                    src_path=fragments[j],
                )
            )
    return out


def _write_cache(cache_file: Path, scene_dir: Path, radius: float, overlaps: dict) -> None:
    from ..io.atomic import atomic_write

    payload = {
        "scene": scene_dir.name,
        "scene_dir": str(scene_dir.resolve()),
        "radius": radius,
        "definition": "fraction of ref (i) points with a src (j) point within radius, world frame",
        "pairs": [[i, j, round(v, 6)] for (i, j), v in sorted(overlaps.items())],
    }
    try:
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(cache_file, "w") as fh:
            json.dump(payload, fh)
    except OSError:
        pass  # read-only or missing cache location: the pairs are simply recomputed next time


def read_scene_list(path: PathLike, what: str = "data.split_file") -> list[str]:
    """Scene names, one per line (blank lines and ``#`` comments ignored), e.g. GeoTransformer's
    ``split/train_3dmatch.txt``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{what}: expected a text file of scene names (one per line) at {path}, but it does not exist"
        )
    names = [ln.split("#", 1)[0].strip() for ln in path.read_text().splitlines()]
    names = [n for n in names if n]
    if not names:
        raise ValueError(f"{what}: {path} lists no scene names; expected one scene name per line")
    return names


def find_scene_dir(data_dir: PathLike, scene: str, splits: Sequence[str] = ("train", "test")) -> Path:
    """``<data_dir>/<split>/<scene>`` for the first split folder that holds the scene."""
    data_dir = Path(data_dir)
    tried = [data_dir / s / scene for s in splits]
    for c in tried:
        if c.is_dir():
            return c
    raise FileNotFoundError(
        f"3dmatch: scene {scene!r} not found: expected its fragments "
        f"(cloud_bin_N.pth + cloud_bin_N.info.txt) in {' or '.join(str(c) for c in tried)}; "
        f"check the scene name in data.train_scenes / data.val_scenes and data.root"
    )
