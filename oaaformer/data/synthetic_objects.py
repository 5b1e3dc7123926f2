"""Synthetic objects: random asymmetric compositions of 2-5 primitives sampled uniformly by area on
the surface of their union, normalised into the unit sphere like ModelNet40's 2048-point clouds,
then turned into a registration pair by the ModelNet partial-overlap protocol.

Primitives (local frame, centred at the origin): box, sphere, cylinder (with caps), cone (with
base), torus, triangular prism. Each is placed with a Haar-random rotation; every primitive after
the first is centred on a random surface point of an earlier one, so the object is connected.
Points of one primitive that lie inside another are dropped, so only the outer surface of the
union is sampled.

Registration ambiguity: a cloud with a proper rotational self-symmetry has no unique ground truth.
Any rotational symmetry axis is a principal axis of the covariance, so ``is_asymmetric`` tries
n-fold turns about the principal axes (plus an axis sweep where eigenvalues are nearly equal) and
rejects the cloud if one maps it onto itself up to its point spacing; nearly isotropic clouds are
rejected too. This also catches compositions whose small parts vanished inside a big one.
Rejected compositions are redrawn from the same stream. At most one sphere is used
(two spheres are always axially symmetric).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .synthetic_geometry import axis_angle_to_matrix, make_transform, random_rotation, rot_x, rot_y, rot_z

PRIMITIVE_TYPES = ("box", "sphere", "cylinder", "cone", "torus", "prism")
NUM_RAW_POINTS = 2048  # ModelNet40 hdf5 clouds
NUM_PROTOCOL_POINTS = 717  # ModelNet protocol's resampling size (hard-coded in the reference)
# Asymmetry test (see is_asymmetric). Symmetric clouds score a ratio of ~1.0-1.2.
MIN_EIGEN_GAP = 0.15  # reject nearly isotropic clouds (principal axes undefined;
# sampling noise alone gives gaps up to ~0.07)
DEGENERATE_GAP = 0.15  # eigenvalue pairs closer than this get an in-plane axis sweep
MIN_SYMMETRY_RATIO = 1.5  # turned-cloud distance / own point spacing


@dataclass
class Primitive:
    """One placed primitive: ``kind`` in PRIMITIVE_TYPES, ``params`` (local sizes),
    ``rotation (3, 3)`` and ``centre (3,)`` (local -> object frame: ``x @ R.T + c``)."""

    kind: str
    params: tuple
    rotation: np.ndarray
    centre: np.ndarray


# ----------------------------------------------------------------------------------------------
# areas, surface sampling and inside tests in the local frame


def _prism_triangle(params) -> np.ndarray:
    return np.asarray(params[0], dtype=np.float64).reshape(3, 2)


def primitive_area(p: Primitive) -> float:
    """Surface area of a primitive (local sizes)."""
    k, a = p.kind, p.params
    if k == "box":
        x, y, z = (2 * v for v in a)
        return 2 * (x * y + y * z + x * z)
    if k == "sphere":
        return 4 * np.pi * a[0] ** 2
    if k == "cylinder":
        r, h = a
        return 2 * np.pi * r * h + 2 * np.pi * r * r
    if k == "cone":
        r, h = a
        return np.pi * r * np.hypot(r, h) + np.pi * r * r
    if k == "torus":
        big, small = a
        return 4 * np.pi**2 * big * small
    if k == "prism":
        tri, h = _prism_triangle(a), a[1]
        e = np.roll(tri, -1, axis=0) - tri
        tri_area = 0.5 * abs(e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0])
        return 2 * tri_area + h * np.linalg.norm(e, axis=1).sum()
    raise ValueError(f"primitive_area: kind must be one of {PRIMITIVE_TYPES}, got {k!r}")


def _disc(n: int, r: float, rng: np.random.Generator) -> np.ndarray:
    rad = r * np.sqrt(rng.random(n))
    phi = rng.uniform(0, 2 * np.pi, n)
    return np.stack([rad * np.cos(phi), rad * np.sin(phi)], axis=1)


def _triangle(n: int, tri: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    u, v = rng.random(n), rng.random(n)
    su = np.sqrt(u)
    w0, w1, w2 = 1 - su, su * (1 - v), su * v
    return w0[:, None] * tri[0] + w1[:, None] * tri[1] + w2[:, None] * tri[2]


def _split(n: int, areas, rng: np.random.Generator) -> np.ndarray:
    areas = np.asarray(areas, dtype=np.float64)
    return rng.multinomial(n, areas / areas.sum())


def sample_local(p: Primitive, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform by area on the primitive's surface, local frame, ``(n, 3) float64``."""
    k, a = p.kind, p.params
    if k == "box":
        hx, hy, hz = a
        # faces: +-x (area 4 hy hz), +-y, +-z
        counts = _split(n, [hy * hz, hy * hz, hx * hz, hx * hz, hx * hy, hx * hy], rng)
        half = np.array([hx, hy, hz])
        out = []
        for f, c in enumerate(counts):
            axis, sign = f // 2, 1.0 if f % 2 == 0 else -1.0
            q = rng.uniform(-1, 1, (c, 3)) * half
            q[:, axis] = sign * half[axis]
            out.append(q)
        return np.concatenate(out)
    if k == "sphere":
        q = rng.normal(size=(n, 3))
        return a[0] * q / np.linalg.norm(q, axis=1, keepdims=True)
    if k == "cylinder":
        r, h = a
        c_side, c_top, c_bot = _split(n, [2 * np.pi * r * h, np.pi * r * r, np.pi * r * r], rng)
        phi = rng.uniform(0, 2 * np.pi, c_side)
        side = np.stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(-h / 2, h / 2, c_side)], 1)
        top = np.column_stack([_disc(c_top, r, rng), np.full(c_top, h / 2)])
        bot = np.column_stack([_disc(c_bot, r, rng), np.full(c_bot, -h / 2)])
        return np.concatenate([side, top, bot])
    if k == "cone":
        r, h = a  # base disc at z = -h/2, apex at z = +h/2
        c_side, c_base = _split(n, [np.pi * r * np.hypot(r, h), np.pi * r * r], rng)
        s = np.sqrt(rng.random(c_side))  # distance from the apex as a fraction (density ~ s)
        phi = rng.uniform(0, 2 * np.pi, c_side)
        side = np.stack([s * r * np.cos(phi), s * r * np.sin(phi), h / 2 - s * h], 1)
        base = np.column_stack([_disc(c_base, r, rng), np.full(c_base, -h / 2)])
        return np.concatenate([side, base])
    if k == "torus":
        big, small = a
        out, have = [], 0
        while have < n:  # rejection on the tube angle: area density ~ (R + r cos theta)
            m = 2 * (n - have) + 16
            theta = rng.uniform(0, 2 * np.pi, m)
            keep = rng.random(m) * (big + small) < big + small * np.cos(theta)
            theta = theta[keep]
            phi = rng.uniform(0, 2 * np.pi, len(theta))
            rr = big + small * np.cos(theta)
            out.append(np.stack([rr * np.cos(phi), rr * np.sin(phi), small * np.sin(theta)], 1))
            have += len(theta)
        return np.concatenate(out)[:n]
    if k == "prism":
        tri, h = _prism_triangle(a), a[1]
        e = np.roll(tri, -1, axis=0) - tri
        lens = np.linalg.norm(e, axis=1)
        tri_area = 0.5 * abs(e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0])
        counts = _split(n, [tri_area, tri_area, *(h * lens)], rng)
        top = np.column_stack([_triangle(counts[0], tri, rng), np.full(counts[0], h / 2)])
        bot = np.column_stack([_triangle(counts[1], tri, rng), np.full(counts[1], -h / 2)])
        sides = []
        for j in range(3):
            u = rng.random(counts[2 + j])
            xy = tri[j] + u[:, None] * e[j]
            sides.append(np.column_stack([xy, rng.uniform(-h / 2, h / 2, counts[2 + j])]))
        return np.concatenate([top, bot, *sides])
    raise ValueError(f"sample_local: kind must be one of {PRIMITIVE_TYPES}, got {k!r}")


def inside_local(p: Primitive, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Strictly-inside test (by ``eps``) for local-frame points ``q (n, 3)``; ``(n,) bool``."""
    k, a = p.kind, p.params
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    if k == "box":
        return np.all(np.abs(q) < np.asarray(a) - eps, axis=1)
    if k == "sphere":
        return np.linalg.norm(q, axis=1) < a[0] - eps
    if k == "cylinder":
        r, h = a
        return (x * x + y * y < (r - eps) ** 2) & (np.abs(z) < h / 2 - eps)
    if k == "cone":
        r, h = a
        radius_at = r * (h / 2 - z) / h
        return (np.abs(z) < h / 2 - eps) & (np.hypot(x, y) < radius_at - eps)
    if k == "torus":
        big, small = a
        return (np.hypot(x, y) - big) ** 2 + z * z < (small - eps) ** 2
    if k == "prism":
        tri, h = _prism_triangle(a), a[1]
        e = np.roll(tri, -1, axis=0) - tri
        orient = np.sign(e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0])
        ok = np.abs(z) < h / 2 - eps
        for j in range(3):
            cross = e[j, 0] * (y - tri[j, 1]) - e[j, 1] * (x - tri[j, 0])
            ok &= orient * cross > eps * np.linalg.norm(e[j])
        return ok
    raise ValueError(f"inside_local: kind must be one of {PRIMITIVE_TYPES}, got {k!r}")


def to_local(p: Primitive, x: np.ndarray) -> np.ndarray:
    return (x - p.centre) @ p.rotation


def to_object(p: Primitive, q: np.ndarray) -> np.ndarray:
    return q @ p.rotation.T + p.centre


# ----------------------------------------------------------------------------------------------
# random compositions


def random_primitive(kind: str, rng: np.random.Generator, centre: np.ndarray) -> Primitive:
    """A primitive of ``kind`` with random sizes (object units before normalisation) and pose."""
    if kind == "box":
        params = tuple(rng.uniform(0.08, 0.6, 3))
    elif kind == "sphere":
        params = (rng.uniform(0.15, 0.5),)
    elif kind == "cylinder":
        params = (rng.uniform(0.06, 0.4), rng.uniform(0.3, 1.5))
    elif kind == "cone":
        params = (rng.uniform(0.12, 0.5), rng.uniform(0.3, 1.2))
    elif kind == "torus":
        big = rng.uniform(0.25, 0.6)
        params = (big, rng.uniform(0.12, 0.45) * big)
    elif kind == "prism":
        ang = np.sort(rng.uniform(0, 2 * np.pi, 3))
        rad = rng.uniform(0.2, 0.6, 3)
        tri = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
        tri -= tri.mean(0)
        params = (tuple(tri.ravel()), rng.uniform(0.08, 1.0))
    else:
        raise ValueError(f"random_primitive: kind must be one of {PRIMITIVE_TYPES}, got {kind!r}")
    return Primitive(kind, params, random_rotation(rng), np.asarray(centre, dtype=np.float64))


def random_composition(rng: np.random.Generator) -> list:
    """2-5 connected primitives, at most one sphere. Returns a list of ``Primitive``."""
    n = int(rng.integers(2, 6))
    prims: list = []
    for i in range(n):
        choices = [k for k in PRIMITIVE_TYPES if not (k == "sphere" and any(p.kind == "sphere" for p in prims))]
        kind = choices[int(rng.integers(len(choices)))]
        if i == 0:
            centre = np.zeros(3)
        else:  # centre on a random surface point of an earlier primitive: keeps the object connected
            host = prims[int(rng.integers(len(prims)))]
            centre = to_object(host, sample_local(host, 1, rng))[0]
        prims.append(random_primitive(kind, rng, centre))
    return prims


def sample_union_surface(prims: list, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform by area on the outer surface of the union, ``(n, 3) float64``."""
    areas = np.array([primitive_area(p) for p in prims])
    m = 3 * n
    while True:
        counts = _split(m, areas, rng)
        pts = []
        for i, (p, c) in enumerate(zip(prims, counts)):
            x = to_object(p, sample_local(p, int(c), rng))
            keep = np.ones(len(x), dtype=bool)
            for j, other in enumerate(prims):
                if j != i:
                    keep &= ~inside_local(other, to_local(other, x))
            pts.append(x[keep])
        pts = np.concatenate(pts)
        if len(pts) >= n:  # uniform subset of a uniform sample stays uniform by area
            return pts[rng.choice(len(pts), n, replace=False)]
        m *= 2


def normalise_unit_sphere(points: np.ndarray) -> np.ndarray:
    """ModelNet normalisation: subtract the centroid, divide by the largest norm."""
    c = points - points.mean(axis=0)
    return c / np.linalg.norm(c, axis=1).max()


def _symmetry_candidates(evals: np.ndarray, evecs: np.ndarray) -> list:
    """Rotations ``(3, 3)`` a rotationally symmetric cloud would be invariant under (approximately).

    Any symmetry axis is a principal axis. n-fold turns (n = 2..6; a continuous symmetry has them
    all) about each principal axis; where two eigenvalues are close their eigenvectors are
    ill-defined, so 180 degree turns about axes every 5 degrees in that plane are added."""
    cands = []
    for k in range(3):
        for n in (2, 3, 4, 5, 6):
            cands.append(axis_angle_to_matrix(evecs[:, k], 2 * np.pi / n))
    for i, j in ((0, 1), (1, 2), (0, 2)):
        if abs(evals[j] - evals[i]) / evals[2] < DEGENERATE_GAP:
            for a in np.deg2rad(np.arange(0, 180, 5)):
                axis = np.cos(a) * evecs[:, i] + np.sin(a) * evecs[:, j]
                cands.append(2 * np.outer(axis, axis) - np.eye(3))
    return cands


def asymmetry_scores(points: np.ndarray, num_queries: int = 256) -> tuple:
    """``(eigen_gap, symmetry_ratio)`` of a cloud ``(K, 3)``.

    ``eigen_gap``: the largest relative gap between covariance eigenvalues (near 0: nearly isotropic,
    principal axes undefined). ``symmetry_ratio``: over the candidate symmetries, the smallest mean
    distance from the turned cloud (``num_queries`` of its points) to the cloud, divided by the
    cloud's own mean nearest-neighbour spacing; about 1 for a symmetric cloud (the turned points
    fall on the same surface), several for an asymmetric one (capped at 4)."""
    c = points - points.mean(axis=0)
    evals, evecs = np.linalg.eigh(c.T @ c / len(c))
    gap = float(max(evals[1] - evals[0], evals[2] - evals[1]) / evals[2])
    tree = cKDTree(c)
    spacing = tree.query(c[:num_queries], k=2)[0][:, 1].mean()
    cands = _symmetry_candidates(evals, evecs)
    q = np.concatenate([c[:num_queries] @ r.T for r in cands])
    # Distances capped at 4 spacings (far queries are slow and only the small ratios matter).
    cap = 4.0 * spacing
    d = np.minimum(tree.query(q, k=1, distance_upper_bound=cap)[0], cap)
    return gap, float(d.reshape(len(cands), -1).mean(axis=1).min() / spacing)


def is_asymmetric(points: np.ndarray) -> bool:
    """True when no rotation maps the cloud approximately onto itself (see the module docstring)."""
    gap, ratio = asymmetry_scores(points)
    return gap > MIN_EIGEN_GAP and ratio > MIN_SYMMETRY_RATIO


def generate_object(rng: np.random.Generator, max_tries: int = 100) -> tuple:
    """A raw object cloud ``(2048, 3) float64`` in the unit sphere and its primitive list."""
    for _ in range(max_tries):
        prims = random_composition(rng)
        pts = normalise_unit_sphere(sample_union_surface(prims, NUM_RAW_POINTS, rng))
        if is_asymmetric(pts):
            return pts, prims
    raise RuntimeError(f"generate_object: no asymmetric composition in {max_tries} tries")


# ----------------------------------------------------------------------------------------------
# ModelNet partial-overlap protocol, with this module's generator instead of the
# legacy global numpy RNG; the draw order follows the reference.


def crop_mask(points: np.ndarray, p_keep: float, rng: np.random.Generator) -> np.ndarray:
    """Random half-space crop: keep ``(x - c)·n > percentile((x - c)·n, 100 (1 - p_keep))``.

    Unlike the ModelNet loader (``augmentation.modelnet_crop``: threshold 0 when
    p_keep == 0.5, keeping 41-58 %), the percentile is used for p_keep 0.5 too, so every
    ``synthetic-lo`` crop keeps exactly half of the points. Kept as is: the fixed benchmark and
    every number reported on it were made with it."""
    phi = rng.uniform(0, 2 * np.pi)
    cos_t = rng.uniform(-1, 1)
    sin_t = np.sqrt(1 - cos_t * cos_t)
    n = np.array([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])
    d = (points - points.mean(axis=0)) @ n
    if p_keep >= 1.0:
        return np.ones(len(points), dtype=bool)
    return d > np.percentile(d, 100 * (1 - p_keep))


def modelnet_protocol(
    raw: np.ndarray,
    p_keep: float,
    rng: np.random.Generator,
    rot_mag_deg: float = 45.0,
    trans_mag: float = 0.5,
    num_points: int = NUM_PROTOCOL_POINTS,
    noise_std: float = 0.01,
    noise_clip: float = 0.05,
) -> dict:
    """Turn one raw cloud ``(K, 3)`` into a pair. Returns a dict with ``src_points``,
    ``ref_points`` ``(num_points, 3) float64``, ``transform (4, 4) float64`` (src -> ref),
    ``overlap`` (crop overlap: ``|A ∩ B| / min(|A|, |B|)`` over the raw points kept by the two
    crops) and ``src_index``/``ref_index`` (raw index of every output point)."""
    src_keep = crop_mask(raw, p_keep, rng)
    ref_keep = crop_mask(raw, p_keep, rng)
    overlap = float((src_keep & ref_keep).sum() / min(src_keep.sum(), ref_keep.sum()))
    ax, ay, az = (rng.uniform() * np.deg2rad(rot_mag_deg) for _ in range(3))
    t = rng.uniform(-trans_mag, trans_mag, 3)
    rot = rot_x(ax) @ rot_y(ay) @ rot_z(az)
    src_idx, ref_idx = np.flatnonzero(src_keep), np.flatnonzero(ref_keep)
    src_idx = src_idx[rng.choice(len(src_idx), num_points, replace=False)]
    ref_idx = ref_idx[rng.choice(len(ref_idx), num_points, replace=False)]
    src = raw[src_idx] @ rot.T + t
    ref = raw[ref_idx].copy()
    src += np.clip(rng.normal(0, noise_std, src.shape), -noise_clip, noise_clip)
    ref += np.clip(rng.normal(0, noise_std, ref.shape), -noise_clip, noise_clip)
    ref_perm = rng.permutation(len(ref))
    src_perm = rng.permutation(len(src))
    return {
        "src_points": src[src_perm],
        "ref_points": ref[ref_perm],
        "transform": make_transform(rot.T, -rot.T @ t),
        "overlap": overlap,
        "src_index": src_idx[src_perm],
        "ref_index": ref_idx[ref_perm],
    }
