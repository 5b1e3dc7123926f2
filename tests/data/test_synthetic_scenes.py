"""Synthetic scenes: the numpy ray caster against hand-computed hits and a scalar brute-force
caster, voxelisation and overlap against brute force, and the ``SyntheticPairs(kind="scenes")``
pairs (overlap range, ground truth on the analytic surfaces, residuals under the GT transform)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from oaaformer.data import synthetic_raycast as rc
from oaaformer.data.synthetic import SCENE_OVERLAP_RANGE, SyntheticPairs
from oaaformer.data.synthetic_geometry import (
    apply_transform,
    axis_angle_to_matrix,
    invert_transform,
    overlap_ratio,
    voxel_barycentres,
)
from oaaformer.data.synthetic_scenes import OVERLAP_RADIUS, generate_scene_pair, random_room

from ._helpers import assert_proper_rigid as _proper_rigid

# ------------------------------------------------------------------------------ ray casting


def _room(**kw) -> rc.Room:
    return rc.Room(size=np.array([4.0, 5.0, 3.0]), ceiling=kw.pop("ceiling", True), **kw)


# Camera at (x, 2.5, z) with yaw 0: at pitch 0 the camera ray (a, b, 1) is the world direction
# (1, -a, -b); rays stay inside the field of view (|a| < 0.55, |b| < 0.41), as real rays do.
S2 = np.sqrt(2.0)
BOX = np.array([[3.0, 2.5, 1.5, 0.2, 0.2, 0.2, 0.0]])
# semi-axes (0.25, 0.5, 0.3); quaternion wxyz: identity, then 90 degrees about z
ELL = np.array([[3.0, 2.5, 1.5, 0.25, 0.5, 0.3, 1.0, 0.0, 0.0, 0.0]])
ELL_A = 16 + (0.2 / 0.3) ** 2
ELL_YAW90 = np.array([[3.0, 2.5, 1.5, 0.25, 0.5, 0.3, np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]])


@pytest.mark.parametrize(
    "room,cam,pitch,ray,depth",
    [
        (_room(), (2.0, 1.5), 0, (0, 0, 1), 2.0),  # wall x = 4
        (_room(), (2.0, 1.5), -45, (0, 0, 1), 1.5 * S2),  # floor
        (_room(), (2.0, 1.5), 45, (0, 0, 1), 1.5 * S2),  # ceiling
        (_room(ceiling=False), (2.0, 1.5), 45, (0, 0, 1), np.inf),  # no ceiling: no hit
        (_room(ceiling=False), (2.0, 1.5), 0, (0, -0.1, 1), 2.0),  # ... but the wall
        (_room(boxes=BOX), (2.0, 1.5), 0, (0, 0, 1), 0.8),
        (_room(boxes=BOX + [0, 0, 0, 0, 0, 0, np.pi / 4]), (2.0, 1.5), 0, (0, 0, 1), 1 - 0.2 * S2),  # corner
        (_room(boxes=BOX), (2.0, 1.5), 0, (0.3, 0, 1), 2.0),  # passes beside it
        (_room(cylinders=np.array([[3.0, 2.5, 0.0, 2.0, 0.3]])), (2.0, 1.5), 0, (0, 0, 1), 0.7),  # side
        (_room(cylinders=np.array([[3.0, 2.5, 0.0, 2.0, 0.3]])), (2.5, 2.5), -45, (0, 0, 1), 0.5 * S2),  # cap
        (_room(cylinders=np.array([[3.0, 2.5, 0.0, 1.0, 0.3]])), (2.0, 1.5), 0, (0, 0, 1), 2.0),  # below
        (_room(spheres=np.array([[3.0, 2.5, 1.5, 0.25]])), (2.0, 1.5), 0, (0, 0, 1), 0.75),
        (_room(spheres=np.array([[3.0, 2.5, 1.5, 0.25]])), (2.0, 1.5), 0, (0, 0.35, 1), 2.0),  # misses
        (_room(ellipsoids=ELL), (2.0, 1.5), 0, (0, 0, 1), 0.75),  # x semi-axis 0.25
        (_room(ellipsoids=ELL_YAW90), (2.0, 1.5), 0, (0, 0, 1), 0.5),  # turned: y semi-axis 0.5 faces it
        # world direction (1, 0, -0.2): 16 (t - 1)^2 + (0.2 t / 0.3)^2 = 1, i.e. A t^2 - 32 t + 15 = 0
        (_room(ellipsoids=ELL), (2.0, 1.5), 0, (0, 0.2, 1), (32 - np.sqrt(32**2 - 60 * ELL_A)) / (2 * ELL_A)),
        (_room(ellipsoids=ELL), (2.0, 1.5), 0, (0, 0.35, 1), 2.0),  # passes above it
    ],
)
def test_cast_hand_computed(room, cam, pitch, ray, depth):
    pose = rc.look_pose(np.array([cam[0], 2.5, cam[1]]), yaw=0.0, pitch=np.deg2rad(pitch))
    got = rc.cast(room, pose, rc.Camera(), np.array([ray], dtype=np.float64))[0]
    if np.isfinite(depth):
        assert got == pytest.approx(depth, abs=1e-9)
    else:
        assert np.isinf(got)


def _scalar_cast(room: rc.Room, o: np.ndarray, d: np.ndarray) -> float:
    """Brute force, one ray, every primitive, no culling (float64, plain Python)."""
    best = np.inf
    for k in range(3):  # room faces from the inside
        for bound in (0.0, room.size[k]):
            if d[k] != 0 and not (k == 2 and bound > 0 and not room.ceiling):
                t = (bound - o[k]) / d[k]
                p = o + t * d
                if t > 0 and np.all(p >= -1e-9) and np.all(p <= room.size + 1e-9):
                    best = min(best, t)
    for cx, cy, cz, hx, hy, hz, yaw in room.boxes:
        c, s = np.cos(yaw), np.sin(yaw)
        rel = o - [cx, cy, cz]
        ol = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]])
        dl = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
        lo_t, hi_t = -np.inf, np.inf
        for k, h in enumerate((hx, hy, hz)):
            if abs(dl[k]) < 1e-12:
                if abs(ol[k]) > h:
                    lo_t, hi_t = np.inf, -np.inf
                continue
            t1, t2 = sorted(((-h - ol[k]) / dl[k], (h - ol[k]) / dl[k]))
            lo_t, hi_t = max(lo_t, t1), min(hi_t, t2)
        if lo_t <= hi_t and lo_t > 0:
            best = min(best, lo_t)
    for cx, cy, z0, z1, r in room.cylinders:
        ox, oy = o[0] - cx, o[1] - cy
        a, b, cc = d[0] ** 2 + d[1] ** 2, 2 * (ox * d[0] + oy * d[1]), ox * ox + oy * oy - r * r
        if a > 0 and b * b - 4 * a * cc >= 0:
            for t in ((-b - np.sqrt(b * b - 4 * a * cc)) / (2 * a), (-b + np.sqrt(b * b - 4 * a * cc)) / (2 * a)):
                if t > 0 and z0 <= o[2] + t * d[2] <= z1:
                    best = min(best, t)
        for zc in (z0, z1):
            if d[2] != 0:
                t = (zc - o[2]) / d[2]
                if t > 0 and (ox + t * d[0]) ** 2 + (oy + t * d[1]) ** 2 <= r * r:
                    best = min(best, t)
    for cx, cy, cz, r in room.spheres:
        oc = o - [cx, cy, cz]
        a, b, cc = d @ d, 2 * oc @ d, oc @ oc - r * r
        if b * b - 4 * a * cc >= 0:
            t = (-b - np.sqrt(b * b - 4 * a * cc)) / (2 * a)
            if t > 0:
                best = min(best, t)
    for c, m in _ellipsoid_quadrics(room):  # (p - c)^T M (p - c) = 1
        oc = o - c
        a, b, cc = d @ m @ d, 2 * oc @ m @ d, oc @ m @ oc - 1
        if b * b - 4 * a * cc >= 0:
            t = (-b - np.sqrt(b * b - 4 * a * cc)) / (2 * a)
            if t > 0:
                best = min(best, t)
    return best


def _ellipsoid_quadrics(room: rc.Room):
    """``(centre, M)`` per ellipsoid, ``M = R diag(1 / a^2) R^T`` with ``R`` from scipy's quaternion
    (an independent conversion: scipy orders quaternions xyzw)."""
    from scipy.spatial.transform import Rotation

    for e in room.ellipsoids:
        r = Rotation.from_quat([e[7], e[8], e[9], e[6]]).as_matrix()
        yield e[:3], r @ np.diag(1.0 / e[3:6] ** 2) @ r.T


def test_cast_matches_scalar_brute_force_on_random_rooms():
    cam = rc.Camera()
    dirs = cam.ray_directions()
    rng = np.random.default_rng(0)
    checked = 0
    for r in range(6):
        room = random_room(np.random.default_rng([7, r]))
        for _ in range(50):  # a free camera position
            p = rng.uniform([0.4, 0.4, 1.0], room.size - [0.4, 0.4, 1.0])
            if not rc.inside_obstacle(room, p, 0.3):
                break
        pose = rc.look_pose(p, rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(-40, -5)))
        sel = rng.choice(len(dirs), 150, replace=False)
        fast = rc.cast(room, pose, cam, dirs)[sel]
        world = dirs[sel] @ pose[:3, :3].T
        slow = np.array([_scalar_cast(room, p, w) for w in world])
        # culled primitives may only be those whose hit would be deeper than the max depth
        both = np.isfinite(slow) & (slow <= cam.max_depth)
        np.testing.assert_allclose(fast[both], slow[both], atol=1e-9)
        assert np.all((fast[~both] > cam.max_depth) | ~np.isfinite(fast[~both]))
        checked += both.sum()
    assert checked > 500


def test_scan_noise_is_depth_proportional():
    room = _room()
    pose = rc.look_pose(np.array([2.0, 2.5, 1.5]), 0.0, 0.0)
    cam = rc.Camera(width=40, height=30)
    clean = rc.scan(room, pose, cam)
    noisy = rc.scan(room, pose, cam, np.random.default_rng(1), noise_rel=0.01)
    assert clean.shape == noisy.shape
    ratio = noisy[:, 2] / clean[:, 2] - 1.0  # noise along the ray: a depth scale factor
    np.testing.assert_allclose(noisy[:, :2], clean[:, :2] * (1 + ratio[:, None]), atol=1e-12)
    assert 0.008 < ratio.std() < 0.012 and abs(ratio.mean()) < 0.002


# ------------------------------------------------------------------------------ voxels / overlap


def test_voxel_barycentres_against_dict():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.3, 0.5, (3000, 3))
    v = 0.05
    groups: dict = {}
    for p in pts:
        groups.setdefault(tuple(np.floor(p / v).astype(int)), []).append(p)
    expected = sorted(tuple(np.mean(g, axis=0)) for g in groups.values())
    got = sorted(map(tuple, voxel_barycentres(pts, v)))
    np.testing.assert_allclose(np.array(got), np.array(expected), atol=1e-12)


def test_overlap_ratio_against_brute_force():
    rng = np.random.default_rng(3)
    ref = rng.uniform(0, 1, (400, 3))
    src = rng.uniform(0.3, 1.3, (300, 3))
    t = np.eye(4)
    t[:3, :3] = axis_angle_to_matrix(np.array([0.2, 1.0, 0.1]), 0.3)
    t[:3, 3] = [0.1, -0.2, 0.05]
    s = apply_transform(src, t)
    d = np.linalg.norm(s[:, None] - ref[None], axis=2)
    expected = np.mean(d.min(1) < 0.1)  # src is the smaller cloud
    assert overlap_ratio(src, ref, t, 0.1) == pytest.approx(expected, abs=1e-12)


# ------------------------------------------------------------------------------ scene pairs


def _surface_distance(room: rc.Room, p: np.ndarray) -> np.ndarray:
    """Unsigned distance of world points ``(n, 3)`` to the nearest surface of the room."""
    faces = [p[:, 0], room.size[0] - p[:, 0], p[:, 1], room.size[1] - p[:, 1], p[:, 2]]
    if room.ceiling:
        faces.append(room.size[2] - p[:, 2])
    best = np.abs(np.min(faces, axis=0))
    for cx, cy, cz, hx, hy, hz, yaw in room.boxes:
        c, s = np.cos(yaw), np.sin(yaw)
        rel = p - [cx, cy, cz]
        q = np.abs(np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)) - [
            hx,
            hy,
            hz,
        ]
        sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
        best = np.minimum(best, np.abs(sdf))
    for cx, cy, z0, z1, r in room.cylinders:
        dr = np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r
        dz = np.abs(p[:, 2] - 0.5 * (z0 + z1)) - 0.5 * (z1 - z0)
        q = np.stack([dr, dz], 1)
        sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
        best = np.minimum(best, np.abs(sdf))
    for cx, cy, cz, r in room.spheres:
        best = np.minimum(best, np.abs(np.linalg.norm(p - [cx, cy, cz], axis=1) - r))
    for c, m in _ellipsoid_quadrics(room):  # first-order distance |g| / |grad g| of g = q^T M q - 1
        q = p - c
        g = np.einsum("ni,ij,nj->n", q, m, q) - 1
        best = np.minimum(best, np.abs(g) / np.linalg.norm(2 * q @ m, axis=1))
    return best


@pytest.mark.parametrize("overlap", ["normal", "lo"])
def test_noise_free_fragments_lie_on_the_room_surfaces(overlap):
    pair = generate_scene_pair(np.random.default_rng([5, len(overlap)]), SCENE_OVERLAP_RANGE[overlap], noise_rel=0.0)
    _proper_rigid(pair.transform)
    # the GT is the relative pose of the two fragment frames
    np.testing.assert_allclose(pair.transform, invert_transform(pair.ref_pose) @ pair.src_pose, atol=1e-9)
    for pts, pose in ((pair.ref_points, pair.ref_pose), (pair.src_points, pair.src_pose)):
        d = _surface_distance(pair.room, apply_transform(pts, pose))
        # voxel barycentres sit on planes exactly, slightly inside at edges and curved parts
        assert np.median(d) < 1e-3 and np.percentile(d, 90) < 6e-3
    assert SCENE_OVERLAP_RANGE[overlap][0] <= pair.overlap <= SCENE_OVERLAP_RANGE[overlap][1]


def _point_to_plane(src: np.ndarray, ref: np.ndarray, tree: cKDTree) -> np.ndarray:
    """For the src points within the overlap radius of ref: distance to the plane fitted to their
    8 nearest ref points."""
    d, _ = tree.query(src)
    s = src[d < OVERLAP_RADIUS]
    _, nn = tree.query(s, k=8)
    nb = ref[nn]
    c = nb.mean(1)
    x = nb - c[:, None]
    normals = np.linalg.eigh(np.einsum("nki,nkj->nij", x, x))[1][:, :, 0]
    return np.abs(((s - c) * normals).sum(1))


@pytest.mark.parametrize("overlap", ["normal", "lo"])
def test_scene_items_overlap_shapes_and_transform(overlap):
    lo, hi = SCENE_OVERLAP_RANGE[overlap]
    ds = SyntheticPairs("scenes", overlap, num_pairs=4, seed=9, split="test")
    for i in range(4):
        it = ds[i]
        src, ref = it["src_points"], it["ref_points"]
        assert src.dtype == np.float32 and ref.dtype == np.float32 and src.ndim == 2 and src.shape[1] == 3
        assert 5000 <= len(src) <= 45000 and 5000 <= len(ref) <= 45000
        _proper_rigid(it["transform"])
        assert (it["kind"], it["setting"], it["index"]) == ("scenes", overlap, i) and "raw_points" not in it
        t = it["transform"]
        s64 = src.astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        r64 = ref.astype(np.float64)
        # brute-force re-measurement of the overlap (smaller fragment, 3.75 cm)
        small, big = (s64, r64) if len(s64) <= len(r64) else (r64, s64)
        measured = np.mean(cKDTree(big).query(small)[0] < OVERLAP_RADIUS)
        assert lo <= it["overlap"] <= hi
        assert measured == pytest.approx(it["overlap"], abs=2e-3)
        # residuals under the GT: the overlapping points lie on the other fragment's surface
        tree = cKDTree(r64)
        gt = _point_to_plane(s64, r64, tree)
        assert np.median(gt) < 6e-3
        wrong = axis_angle_to_matrix(np.array([1.0, 2.0, 3.0]), np.deg2rad(3.0))
        centre = r64.mean(0)
        bad = _point_to_plane((s64 - centre) @ wrong.T + centre, r64, tree)
        assert np.median(bad) > 2 * np.median(gt)


def test_all_overlap_setting():
    it = SyntheticPairs("scenes", "all", num_pairs=2, seed=1)[1]
    assert 0.1 <= it["overlap"] <= 0.7
    with pytest.raises(ValueError, match="overlap expected one of"):
        SyntheticPairs("objects", "some")


def test_rooms_hold_valid_furnishing_inside_the_room():
    """Every primitive of a generated room has positive extents and its centre inside the room;
    clutter may poke into a wall (rays never see behind one) by at most its own size; and the
    generator uses every kind of primitive."""
    kinds = np.zeros(4)
    for r in range(12):
        room = random_room(np.random.default_rng([11, r]))
        b, c, s, e = room.boxes, room.cylinders, room.spheres, room.ellipsoids
        kinds += [len(b), len(c), len(s), len(e)]
        assert np.all(b[:, 3:6] > 0) and np.all(c[:, 4] > 0) and np.all(c[:, 3] > c[:, 2])
        assert np.all(s[:, 3] > 0) and np.all(e[:, 3:6] > 0)
        cos, sin = np.abs(np.cos(b[:, 6])), np.abs(np.sin(b[:, 6]))
        reach = np.stack([cos * b[:, 3] + sin * b[:, 4], sin * b[:, 3] + cos * b[:, 4]], 1)  # xy half extent
        cyl_c = np.column_stack([c[:, :2], 0.5 * (c[:, 2] + c[:, 3])])
        for centres, half in (
            (b[:, :3], np.column_stack([reach, b[:, 5]])),
            (cyl_c, np.column_stack([c[:, [4, 4]], 0.5 * (c[:, 3] - c[:, 2])])),
            (s[:, :3], s[:, [3, 3, 3]]),
            (e[:, :3], e[:, 3:6].max(1, keepdims=True).repeat(3, 1)),
        ):
            assert np.all(centres > 0) and np.all(centres < room.size)
            big = half.max(1, keepdims=True)  # a small item pokes out by less than its size
            poke = np.maximum(half - centres, centres + half - room.size)
            assert np.all((poke < 0.02) | ((poke < big) & (big < 0.35))), poke.max()
    assert np.all(kinds > 0), kinds
