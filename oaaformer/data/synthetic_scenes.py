"""Synthetic scenes: procedural rooms scanned by a virtual depth camera, fused into two
3DMatch-like fragments (3DMatch's scale: metres, 2.5 cm voxels) with a controlled overlap.

One pair, given a generator ``rng``:
1. ``random_room`` (``synthetic_rooms``): a 3-8 m room (floor, walls, ceiling with p = 0.6) with
   furniture, bookshelves, plants, clutter on every surface and in heaps, and wall details.
2. Fragment A: an anchor camera pose in free space (height 1-1.8 m, looking 5-40 degrees down,
   mostly towards a furnishing item) and ``views`` depth frames along a short walk around it (a
   few cm and up to 10 degrees apart, so a fragment sweeps up to 40 degrees), each
   ray cast (``synthetic_raycast``), given depth-proportional Gaussian noise, fused into the
   anchor camera's frame and voxelised at 2.5 cm (grid barycentres).
3. Fragment B: the same from an anchor moved by ``s`` times a random (yaw, translation, pitch)
   offset whose path stays in free space. ``s`` is searched (secant / regula falsi towards a
   random target in the range) until the measured overlap - the fraction of the smaller
   fragment's points with a neighbour in the other within 3.75 cm under the ground truth - lies in
   the requested range; the middle view alone serves as a cheap proxy to skip hopeless poses
   before the other views are scanned. Failing that, a new anchor A, then a new room, is drawn.
4. Each fragment stays in its own camera frame, so the ground truth is the real camera motion;
   a random rigid motion (rotation up to ``rot_mag_deg`` about a random axis, translation up to
   ``trans_mag`` per axis) is applied on top of the source.
Every draw comes from the generators passed in (rooms from ``room_rng``, the rest from ``rng``),
so a pair depends only on their seeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .synthetic_geometry import (
    apply_transform,
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    overlap_ratio,
    voxel_barycentres,
)
from .synthetic_raycast import Camera, Room, inside_obstacle, look_pose, obstacle_mask, scan
from .synthetic_rooms import random_room

VOXEL_SIZE = 0.025  # 3DMatch fragments (Predator preprocessing)
OVERLAP_RADIUS = 0.0375  # 1.5 voxels, the 3DMatch overlap convention
NOISE_REL = 0.0025  # depth noise std = 2.5 mm per metre of depth
VIEWS_PER_FRAGMENT = 5
MIN_FRAGMENT_POINTS = 5000  # smaller fragments (a camera close to a wall) are redrawn
PROXY_LOW, PROXY_HIGH = 0.25, 0.25  # skip poses whose middle-view overlap is < 0.25 lo or > hi + 0.25
LOOK_AT_ITEM = 0.8  # anchors aimed at a furnishing item (else a random direction)
MIN_VALID_RAYS = 0.3  # of the middle view's rays (else the camera faces a wall or the void)


@dataclass
class ScenePair:
    """A generated pair. Points are ``float64``; ``transform`` maps src onto ref; the poses are
    world <- fragment-frame ``(4, 4)`` (``src_pose`` includes the extra rigid motion, i.e.
    ``world = src_points @ src_pose[:3, :3].T + src_pose[:3, 3]``)."""

    src_points: np.ndarray
    ref_points: np.ndarray
    transform: np.ndarray
    overlap: float
    room: Room
    ref_pose: np.ndarray
    src_pose: np.ndarray
    attempts: int


# ----------------------------------------------------------------------------------------------
# fragments


@dataclass
class Anchor:
    """A fragment's reference camera: position, yaw, pitch, roll; plus its walk (direction of
    motion, step per view, yaw/pitch drift per view)."""

    position: np.ndarray
    yaw: float
    pitch: float
    roll: float
    walk_dir: np.ndarray
    step: float
    d_yaw: float
    d_pitch: float

    def pose(self) -> np.ndarray:
        return look_pose(self.position, self.yaw, self.pitch, self.roll)

    def view_poses(self, views: int) -> list:
        mid = (views - 1) / 2
        return [
            look_pose(
                self.position + (k - mid) * self.step * self.walk_dir,
                self.yaw + (k - mid) * self.d_yaw,
                self.pitch + (k - mid) * self.d_pitch,
                self.roll,
            )
            for k in range(views)
        ]


def _random_walk(rng: np.random.Generator) -> tuple:
    a = rng.uniform(0, 2 * np.pi)
    return (
        np.array([np.cos(a), np.sin(a), rng.normal(0, 0.1)]),
        rng.uniform(0.03, 0.08),
        np.deg2rad(rng.uniform(-10, 10)),
        np.deg2rad(rng.uniform(-3, 3)),
    )


def _room_items(room: Room) -> np.ndarray:
    """Centres ``(K, 3)`` of the room's furnishing (boxes, cylinders, spheres, ellipsoids)."""
    cyl = room.cylinders
    return np.concatenate(
        [
            room.boxes[:, :3],
            np.column_stack([cyl[:, :2], 0.5 * (cyl[:, 2] + cyl[:, 3])]),
            room.spheres[:, :3],
            room.ellipsoids[:, :3],
        ]
    )


def random_anchor(
    room: Room, rng: np.random.Generator, max_tries: int = 50, p_look_at_item: float = LOOK_AT_ITEM
) -> Anchor | None:
    """A camera in free space (0.3 m from every obstacle), or None if none was found. With
    probability ``p_look_at_item`` it looks towards a random furnishing item at least 1 m away (as
    people scanning a room point the camera at things, not at bare walls), else in a random
    direction; pitch 5-40 degrees down either way."""
    items = _room_items(room)
    for _ in range(max_tries):
        p = np.array(
            [
                rng.uniform(0.4, room.size[0] - 0.4),
                rng.uniform(0.4, room.size[1] - 0.4),
                rng.uniform(1.0, min(1.8, room.size[2] - 0.4)),
            ]
        )
        yaw, pitch, roll = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(-40, -5)), np.deg2rad(rng.normal(0, 3))
        far = items[np.hypot(items[:, 0] - p[0], items[:, 1] - p[1]) > 1.0] if len(items) else items
        if len(far) and rng.random() < p_look_at_item:
            d = far[rng.integers(len(far))] - p
            yaw = float(np.arctan2(d[1], d[0]) + rng.normal(0, np.deg2rad(10)))
            pitch = float(np.clip(np.arctan2(d[2], np.hypot(d[0], d[1])), np.deg2rad(-40), np.deg2rad(-5)))
        walk = _random_walk(rng)
        if not inside_obstacle(room, p, 0.3):
            return Anchor(p, yaw, pitch, roll, *walk)
    return None


def moved_anchor(a: Anchor, s: float, offset: tuple, roll: float, walk: tuple) -> Anchor:
    """``a`` moved by ``s`` times the offset ``(yaw, (dx, dy, dz), pitch)``, with its own roll and
    walk (fixed per search so that the overlap varies smoothly with ``s``)."""
    d_yaw, d_pos, d_pitch = offset
    return Anchor(
        a.position + s * d_pos, a.yaw + s * d_yaw, float(np.clip(a.pitch + s * d_pitch, -1.0, 0.2)), roll, *walk
    )


def _random_offset(room: Room, a: Anchor, rng: np.random.Generator, max_tries: int = 20) -> tuple:
    """The full (s = 1) anchor offset ``(yaw, (dx, dy, dz), pitch)``: a 40-100 degree turn and a
    0.5-2 m move whose end point stays 0.4 m inside the room (so the whole path does: the room is
    convex), shortened if no such direction is found."""
    d_yaw = rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(40, 100))
    d_pitch = np.deg2rad(rng.uniform(-15, 15))
    length = rng.uniform(0.5, 2.0)
    for i in range(max_tries):
        heading = rng.uniform(0, 2 * np.pi)
        d_pos = length * (1 - i / max_tries) * np.array([np.cos(heading), np.sin(heading), rng.normal(0, 0.1)])
        end = a.position + d_pos
        if np.all(end > 0.4) and np.all(end < room.size - 0.4):
            return d_yaw, d_pos, d_pitch
    return d_yaw, np.zeros(3), d_pitch


def begin_fragment(
    room: Room,
    anchor: Anchor,
    camera: Camera,
    rng: np.random.Generator,
    views: int = VIEWS_PER_FRAGMENT,
    noise_rel: float = NOISE_REL,
    min_valid: float = MIN_VALID_RAYS,
) -> tuple | None:
    """First stage of ``fuse_fragment``: check the view cameras and scan the middle view. Returns
    ``(poses, parts)`` (``parts``: the middle view's points in the fragment frame) or None when a
    view camera is in an obstacle or the middle view has fewer than ``min_valid`` of its rays in
    the depth range (it faces a wall too closely, or the void)."""
    poses = anchor.view_poses(views)
    if obstacle_mask(room, np.array([pose[:3, 3] for pose in poses]), 0.05).any():
        return None
    mid = views // 2
    pts = scan(room, poses[mid], camera, rng, noise_rel)
    if len(pts) < min_valid * camera.width * camera.height:
        return None
    return poses, [apply_transform(pts, invert_transform(anchor.pose()) @ poses[mid])]


def finish_fragment(
    room: Room,
    anchor: Anchor,
    started: tuple,
    camera: Camera,
    rng: np.random.Generator,
    noise_rel: float = NOISE_REL,
    voxel_size: float = VOXEL_SIZE,
) -> np.ndarray:
    """Second stage: scan the other views, fuse all into the anchor frame, voxelise ``(n, 3)``."""
    poses, parts = started
    to_frag = invert_transform(anchor.pose())
    mid = len(poses) // 2
    for k in range(len(poses)):
        if k != mid:
            parts.append(apply_transform(scan(room, poses[k], camera, rng, noise_rel), to_frag @ poses[k]))
    return voxel_barycentres(np.concatenate(parts), voxel_size)


def fuse_fragment(
    room: Room,
    anchor: Anchor,
    camera: Camera,
    rng: np.random.Generator,
    views: int = VIEWS_PER_FRAGMENT,
    noise_rel: float = NOISE_REL,
    voxel_size: float = VOXEL_SIZE,
) -> np.ndarray | None:
    """Scan ``views`` frames along the anchor's walk (middle view first), fuse them into the anchor
    camera frame and voxelise. Returns ``(n, 3) float64``, or None (see ``begin_fragment``)."""
    started = begin_fragment(room, anchor, camera, rng, views, noise_rel)
    if started is None:
        return None
    return finish_fragment(room, anchor, started, camera, rng, noise_rel, voxel_size)


def free_extent(
    room: Room, a: Anchor, offset: tuple, roll: float, walk: tuple, views: int, s_max: float = 2.5, step: float = 0.05
) -> float:
    """The largest ``s`` (multiple of ``step``, at most ``s_max``) such that every anchor moved by
    up to ``s`` times ``offset`` is in free space (0.3 m clear; its view cameras 0.05 m)."""
    ss = np.arange(1, int(round(s_max / step)) + 1) * step
    anchors = a.position + ss[:, None] * offset[1]  # (S, 3)
    mid = (views - 1) / 2
    walk_offsets = (np.arange(views) - mid)[:, None] * walk[1] * walk[0]  # (V, 3)
    cams = (anchors[:, None, :] + walk_offsets[None]).reshape(-1, 3)
    bad = obstacle_mask(room, anchors, 0.3) | obstacle_mask(room, cams, 0.05).reshape(len(ss), views).any(1)
    first_bad = np.flatnonzero(bad)
    return float(ss[first_bad[0]] - step) if len(first_bad) else float(ss[-1])


def generate_scene_pair(
    rng: np.random.Generator,
    overlap_range: tuple,
    room_rng: np.random.Generator | None = None,
    camera: Camera | None = None,
    views: int = VIEWS_PER_FRAGMENT,
    rot_mag_deg: float = 45.0,
    trans_mag: float = 0.5,
    noise_rel: float = NOISE_REL,
    max_rooms: int = 20,
    anchors_per_room: int = 4,
    steps_per_anchor: int = 8,
) -> ScenePair:
    """One fragment pair with measured overlap in ``overlap_range = (lo, hi)`` (see the module
    docstring). Rooms come from ``room_rng`` (default ``rng``), so that two overlap settings can
    share their rooms; cameras, noise and motion come from ``rng``. Raises RuntimeError if no pair
    is found (never seen in practice)."""
    camera = camera or Camera()
    room_rng = rng if room_rng is None else room_rng
    lo, hi = overlap_range
    if not 0.0 <= lo < hi <= 1.0:
        raise ValueError(f"generate_scene_pair: overlap_range expected 0 <= lo < hi <= 1, got {overlap_range}")
    attempts = 0
    for _ in range(max_rooms):
        room = random_room(room_rng)
        for _ in range(anchors_per_room):
            anchor_a = random_anchor(room, rng)
            if anchor_a is None:
                break
            frag_a = fuse_fragment(room, anchor_a, camera, rng, views, noise_rel)
            if frag_a is None or len(frag_a) < MIN_FRAGMENT_POINTS:
                continue
            tree_a = cKDTree(frag_a)
            offset = _random_offset(room, anchor_a, rng)
            b_roll, b_walk = rng.normal(0, np.deg2rad(3)), _random_walk(rng)
            s_free = free_extent(room, anchor_a, offset, b_roll, b_walk, views)
            if s_free < 0.1:
                continue
            target = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))
            # Root finding on overlap(s) = target over (0, s_free]: s = 0 is B = A (overlap ~1).
            # Regula falsi once bracketed (too few points counts as overlap 0), else a secant
            # through (0, 1) and the last point above the range, growing s at most 2x; the first
            # guess assumes overlap ~ 1 - s.
            s_lo, ov_lo, s_hi, ov_hi = 0.0, 1.0, None, 0.0
            s = min(1.0 - target, s_free)
            for _ in range(steps_per_anchor):
                attempts += 1
                anchor_b = moved_anchor(anchor_a, s, offset, b_roll, b_walk)
                gt_frag = invert_transform(anchor_a.pose()) @ anchor_b.pose()  # B frame -> A frame
                started = begin_fragment(room, anchor_b, camera, rng, views, noise_rel)
                ov = None
                if started is not None:
                    # The middle view alone is a cheap proxy of the overlap: only a promising
                    # pose gets its other views scanned and its overlap measured.
                    ov = overlap_ratio(
                        voxel_barycentres(started[1][0], VOXEL_SIZE), frag_a, gt_frag, OVERLAP_RADIUS, tree_a
                    )
                    if PROXY_LOW * lo <= ov <= hi + PROXY_HIGH:
                        frag_b = finish_fragment(room, anchor_b, started, camera, rng, noise_rel)
                        ov = None
                        if len(frag_b) >= MIN_FRAGMENT_POINTS:
                            ov = overlap_ratio(frag_b, frag_a, gt_frag, OVERLAP_RADIUS, tree_a)
                            if lo <= ov <= hi:
                                return _finish(
                                    rng,
                                    room,
                                    anchor_a,
                                    anchor_b,
                                    frag_a,
                                    frag_b,
                                    gt_frag,
                                    ov,
                                    rot_mag_deg,
                                    trans_mag,
                                    attempts,
                                )
                if ov is None:
                    s_hi, ov_hi = s, 0.0  # facing a wall too closely: move back towards A
                else:
                    if ov > hi:
                        s_lo, ov_lo = s, ov
                    else:
                        s_hi, ov_hi = s, ov
                if s_hi is None:
                    if s_lo >= s_free:
                        break  # the free path ends before the overlap drops enough
                    slope = max((1.0 - ov_lo) / s_lo, 1e-3)
                    s = min(s_lo + (ov_lo - target) / slope, 2.0 * s_lo, s_free)
                else:
                    frac = (ov_lo - target) / max(ov_lo - ov_hi, 1e-6)
                    s = s_lo + float(np.clip(frac, 0.25, 0.75)) * (s_hi - s_lo)
    raise RuntimeError(f"generate_scene_pair: no pair with overlap in {overlap_range} after {attempts} attempts")


def _finish(rng, room, anchor_a, anchor_b, frag_a, frag_b, gt_frag, ov, rot_mag_deg, trans_mag, attempts):
    """Apply the extra rigid motion to the source and shuffle both clouds."""
    axis = rng.normal(size=3)
    motion = make_transform(
        axis_angle_to_matrix(axis, np.deg2rad(rng.uniform(0, rot_mag_deg))), rng.uniform(-trans_mag, trans_mag, 3)
    )
    src = apply_transform(frag_b, motion)
    transform = gt_frag @ invert_transform(motion)
    ref = frag_a[rng.permutation(len(frag_a))]
    src = src[rng.permutation(len(src))]
    return ScenePair(
        src_points=src,
        ref_points=ref,
        transform=transform,
        overlap=ov,
        room=room,
        ref_pose=anchor_a.pose(),
        src_pose=anchor_b.pose() @ invert_transform(motion),
        attempts=attempts,
    )
