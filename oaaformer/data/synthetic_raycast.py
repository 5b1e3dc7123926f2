"""Vectorised numpy ray casting of a procedural room and a pinhole depth camera.

World frame: metres, z up, floor at z = 0. Camera frame: OpenCV (x right, y down, z forward).
Rays are generated with a unit z component in the camera frame, so the ray parameter of a hit *is*
its depth.

Scene primitives: the room (inside of an axis-aligned box; walls and floor, ceiling optional),
yaw-rotated boxes, vertical cylinders (with caps), spheres and arbitrarily oriented ellipsoids
(cushions, bags, plants, lamp shades: the curved, non-axis-aligned clutter of real rooms). All
arrays are float64.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .synthetic_geometry import quat_to_matrix

_EPS = 1e-9


@dataclass
class Room:
    """``size (3,)``: the room spans ``[0, size]``; ``ceiling``: whether its top face exists.
    ``boxes (B, 7)``: centre xyz, half extents xyz, yaw; ``cylinders (C, 5)``: centre xy, z0, z1,
    radius; ``spheres (S, 4)``: centre xyz, radius; ``ellipsoids (E, 10)``: centre xyz, semi-axes
    xyz, unit quaternion wxyz of the body -> world rotation."""

    size: np.ndarray
    ceiling: bool
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    cylinders: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    spheres: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    ellipsoids: np.ndarray = field(default_factory=lambda: np.zeros((0, 10)))


@dataclass
class Camera:
    """Pinhole depth camera: ``width x height`` rays, focal lengths from ``hfov_deg``, valid depth
    range ``[min_depth, max_depth]`` metres."""

    width: int = 160
    height: int = 120
    hfov_deg: float = 58.0
    min_depth: float = 0.5
    max_depth: float = 4.0

    @property
    def focal(self) -> float:
        return 0.5 * self.width / np.tan(0.5 * np.deg2rad(self.hfov_deg))

    def ray_directions(self) -> np.ndarray:
        """Camera-frame directions ``(H*W, 3)`` with z = 1 (pixel centres, row-major)."""
        f = self.focal
        u = (np.arange(self.width) + 0.5 - 0.5 * self.width) / f
        v = (np.arange(self.height) + 0.5 - 0.5 * self.height) / f
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)


def look_pose(position: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """World <- camera ``(4, 4)`` for a camera at ``position`` looking along
    ``(cos p cos y, cos p sin y, sin p)`` (pitch < 0 looks down), rolled by ``roll`` about it."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, position
    return pose


def _room_exit(origin: np.ndarray, dirs: np.ndarray, room: Room) -> np.ndarray:
    """Distance at which rays from inside the room leave it; inf through a missing ceiling."""
    with np.errstate(divide="ignore", invalid="ignore"):
        hi = np.where(dirs > 0, (room.size - origin) / dirs, np.inf)
        lo = np.where(dirs < 0, -origin / dirs, np.inf)
    exit_t = np.minimum(hi, lo)
    axis = np.argmin(exit_t, axis=1)
    t = exit_t[np.arange(len(dirs)), axis]
    if not room.ceiling:
        t = np.where((axis == 2) & (dirs[:, 2] > 0), np.inf, t)
    return t


def _boxes_hit(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Nearest entry distance over yaw-rotated boxes (slab method in each box frame); inf on miss.
    Per-axis ``(B, R)`` arrays: reductions over a length-3 axis are slow in numpy."""
    if len(boxes) == 0:
        return np.full(len(dirs), np.inf)
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])  # (B, 1)
    rx, ry, rz = (origin[k] - boxes[:, k : k + 1] for k in range(3))
    dx, dy, dz = dirs[None, :, 0], dirs[None, :, 1], dirs[None, :, 2]
    # world -> box frame: rotate by -yaw about z
    locs = ((c * rx + s * ry, c * dx + s * dy), (c * ry - s * rx, c * dy - s * dx), (rz, dz + 0 * c))
    t_near = np.full((len(boxes), len(dirs)), -np.inf)
    t_far = np.full((len(boxes), len(dirs)), np.inf)
    for k, (o_k, d_k) in enumerate(locs):
        d_k = np.where(np.abs(d_k) < _EPS, _EPS, d_k)
        inv = 1.0 / d_k
        half = boxes[:, 3 + k : 4 + k]
        t1, t2 = (-half - o_k) * inv, (half - o_k) * inv
        np.maximum(t_near, np.minimum(t1, t2), out=t_near)
        np.minimum(t_far, np.maximum(t1, t2), out=t_far)
    hit = (t_near <= t_far) & (t_near > _EPS)
    return np.where(hit, t_near, np.inf).min(axis=0)


def _cylinders_hit(origin: np.ndarray, dirs: np.ndarray, cyl: np.ndarray) -> np.ndarray:
    """Nearest hit over vertical capped cylinders; inf on miss."""
    if len(cyl) == 0:
        return np.full(len(dirs), np.inf)
    ox = origin[0] - cyl[:, 0:1]  # (C, 1)
    oy = origin[1] - cyl[:, 1:2]
    z0, z1, r = cyl[:, 2:3], cyl[:, 3:4], cyl[:, 4:5]
    dx, dy, dz = dirs[None, :, 0], dirs[None, :, 1], dirs[None, :, 2]
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    cc = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
    z_side = origin[2] + t_side * dz
    side_ok = (disc >= 0) & (a > _EPS) & (t_side > _EPS) & (z_side >= z0) & (z_side <= z1)
    best = np.where(side_ok, t_side, np.inf)
    safe_dz = np.where(np.abs(dz) < _EPS, _EPS, dz)
    for zc in (z0, z1):
        t_cap = (zc - origin[2]) / safe_dz
        px, py = ox + t_cap * dx, oy + t_cap * dy
        cap_ok = (t_cap > _EPS) & (px * px + py * py <= r * r)
        best = np.minimum(best, np.where(cap_ok, t_cap, np.inf))
    return best.min(axis=0)


def _spheres_hit(origin: np.ndarray, dirs: np.ndarray, sph: np.ndarray) -> np.ndarray:
    if len(sph) == 0:
        return np.full(len(dirs), np.inf)
    oc = origin[None, :] - sph[:, :3]  # (S, 3)
    a = np.einsum("rk,rk->r", dirs, dirs)[None, :]
    b = 2 * oc @ dirs.T  # (S, R)
    cc = (oc * oc).sum(1)[:, None] - sph[:, 3:4] ** 2
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    return np.where((disc >= 0) & (t > _EPS), t, np.inf).min(axis=0)


def ellipsoid_rotations(ell: np.ndarray) -> np.ndarray:
    """Body -> world rotations ``(E, 3, 3)`` of ``ellipsoids (E, 10)`` (quaternion in columns 6-9,
    normalised here)."""
    return np.array([quat_to_matrix(q / np.linalg.norm(q)) for q in ell[:, 6:10]]).reshape(-1, 3, 3)


def _ellipsoids_hit(origin: np.ndarray, dirs: np.ndarray, ell: np.ndarray) -> np.ndarray:
    """Nearest entry distance over ellipsoids: in each body frame scaled to the unit sphere the ray
    is ``o' + t d'`` with ``o'_k = r_k . (o - c) / a_k``, ``d'_k = r_k . d / a_k`` (``r_k`` the k-th
    body axis), and ``|o' + t d'| = 1`` is a quadratic in ``t``; inf on miss."""
    if len(ell) == 0:
        return np.full(len(dirs), np.inf)
    rot = ellipsoid_rotations(ell)  # (E, 3, 3), columns = body axes
    qa = qb = 0.0
    qc = -1.0
    for k in range(3):
        axis = rot[:, :, k] / ell[:, 3 + k : 4 + k]  # (E, 3)
        o_k = (axis @ origin - (axis * ell[:, :3]).sum(1))[:, None]  # (E, 1)
        d_k = axis @ dirs.T  # (E, R)
        qa = qa + d_k * d_k
        qb = qb + 2 * o_k * d_k
        qc = qc + o_k * o_k
    disc = qb * qb - 4 * qa * qc
    with np.errstate(invalid="ignore"):
        t = (-qb - np.sqrt(disc)) / (2 * qa)
    return np.where((disc >= 0) & (t > _EPS), t, np.inf).min(axis=0)


def _frustum_keep(centres: np.ndarray, radii: np.ndarray, pose: np.ndarray, camera: Camera) -> np.ndarray:
    """Bounding spheres ``(P, 3), (P,)`` that may be seen: in front of the camera, within the
    maximum depth (a hit deeper than that is invalid whatever lies behind it) and not fully
    outside a side plane of the view frustum."""
    p = (centres - pose[:3, 3]) @ pose[:3, :3]  # camera frame
    tx = 0.5 * camera.width / camera.focal
    ty = 0.5 * camera.height / camera.focal
    keep = (p[:, 2] > -radii) & (p[:, 2] - radii < camera.max_depth)
    for n in ((1.0, 0.0, tx), (-1.0, 0.0, tx), (0.0, 1.0, ty), (0.0, -1.0, ty)):
        n = np.asarray(n) / np.linalg.norm(n)
        keep &= p @ n > -radii
    return keep


def cast(room: Room, pose: np.ndarray, camera: Camera, dirs_cam: np.ndarray | None = None) -> np.ndarray:
    """Depth (ray parameter along the z=1 camera rays) of the first hit for each of the camera's
    rays, ``(R,)``; inf where nothing is hit. ``pose``: world <- camera ``(4, 4)``."""
    if dirs_cam is None:
        dirs_cam = camera.ray_directions()
    origin = pose[:3, 3]
    dirs = dirs_cam @ pose[:3, :3].T
    t = _room_exit(origin, dirs, room)
    b = room.boxes
    if len(b):
        b = b[_frustum_keep(b[:, :3], np.linalg.norm(b[:, 3:6], axis=1), pose, camera)]
    t = np.minimum(t, _boxes_hit(origin, dirs, b))
    cyl = room.cylinders
    if len(cyl):
        centres = np.column_stack([cyl[:, :2], 0.5 * (cyl[:, 2] + cyl[:, 3])])
        cyl = cyl[_frustum_keep(centres, np.hypot(cyl[:, 4], 0.5 * (cyl[:, 3] - cyl[:, 2])), pose, camera)]
    t = np.minimum(t, _cylinders_hit(origin, dirs, cyl))
    sph = room.spheres
    if len(sph):
        sph = sph[_frustum_keep(sph[:, :3], sph[:, 3], pose, camera)]
    t = np.minimum(t, _spheres_hit(origin, dirs, sph))
    ell = room.ellipsoids
    if len(ell):
        ell = ell[_frustum_keep(ell[:, :3], ell[:, 3:6].max(1), pose, camera)]
    return np.minimum(t, _ellipsoids_hit(origin, dirs, ell))


def scan(
    room: Room, pose: np.ndarray, camera: Camera, rng: np.random.Generator | None = None, noise_rel: float = 0.0
) -> np.ndarray:
    """One depth frame as camera-frame points ``(n, 3) float64`` (valid depths only).

    Sensor noise: the depth of each point is scaled by ``1 + noise_rel * N(0, 1)`` (a Gaussian with
    standard deviation proportional to depth, applied along the ray)."""
    dirs = camera.ray_directions()
    depth = cast(room, pose, camera, dirs)
    ok = (depth >= camera.min_depth) & (depth <= camera.max_depth)
    depth = depth[ok]
    if noise_rel > 0.0:
        depth = depth * (1.0 + noise_rel * rng.standard_normal(len(depth)))
    return dirs[ok] * depth[:, None]


def obstacle_mask(room: Room, points: np.ndarray, margin: float) -> np.ndarray:
    """For world points ``(n, 3)``: whether each is within ``margin`` of (or inside) a box,
    cylinder, sphere or ellipsoid (its bounding sphere), or closer than ``margin`` to a wall, the
    floor or the ceiling. ``(n,) bool``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    bad = np.any(p < margin, axis=1) | np.any(p > room.size - margin, axis=1)
    if len(room.boxes):
        b = room.boxes
        c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
        rel = p[:, None, :] - b[None, :, :3]  # (n, B, 3)
        lx = c * rel[..., 0] + s * rel[..., 1]
        ly = -s * rel[..., 0] + c * rel[..., 1]
        inside = (
            (np.abs(lx) < b[:, 3] + margin) & (np.abs(ly) < b[:, 4] + margin) & (np.abs(rel[..., 2]) < b[:, 5] + margin)
        )
        bad |= inside.any(axis=1)
    if len(room.cylinders):
        cyl = room.cylinders
        rad = np.hypot(p[:, None, 0] - cyl[:, 0], p[:, None, 1] - cyl[:, 1])
        z = p[:, None, 2]
        bad |= ((rad < cyl[:, 4] + margin) & (z > cyl[:, 2] - margin) & (z < cyl[:, 3] + margin)).any(axis=1)
    if len(room.spheres):
        d = np.linalg.norm(p[:, None, :] - room.spheres[None, :, :3], axis=2)
        bad |= (d < room.spheres[:, 3] + margin).any(axis=1)
    if len(room.ellipsoids):
        d = np.linalg.norm(p[:, None, :] - room.ellipsoids[None, :, :3], axis=2)
        bad |= (d < room.ellipsoids[:, 3:6].max(1) + margin).any(axis=1)
    return bad


def inside_obstacle(room: Room, point: np.ndarray, margin: float) -> bool:
    """``obstacle_mask`` for one point ``(3,)``."""
    return bool(obstacle_mask(room, point, margin)[0])
