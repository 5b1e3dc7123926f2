"""Procedural furnished rooms for the synthetic scenes (``synthetic_scenes``), as ray-castable
primitives (``synthetic_raycast.Room``).

A room is 3-8 m x 3-8 m x 2.4-3.2 m (ceiling with p = 0.6) holding, like the rooms of 3DMatch:
- floor furniture: cabinets / beds / sofas (boxes), tables, chairs, bins and pillars (cylinders),
  balls, plants (a pot and leaves), bookshelves against a wall (boards and rows of books);
- clutter: small boxes, cylinders and arbitrarily oriented ellipsoids on every top surface and
  in heaps on the floor (bags, cushions, shoes);
- wall details: picture frames, radiators with fins, skirting boards, door frames, switches and
  wall-mounted shelves; lamps hanging from the ceiling.

The clutter and wall details matter for learning: without them most 10 cm neighbourhoods of a
fragment are planar (62-68 % against ~20 % on the real 3DMatch fragments)
and superpoint features have nothing to tell apart. Every draw comes from the generator passed in.
"""

from __future__ import annotations

import numpy as np

from .synthetic_geometry import quat_to_matrix
from .synthetic_raycast import Room


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _furniture_yaw(rng: np.random.Generator) -> float:
    """Mostly aligned with the walls (as real furniture is), sometimes arbitrary."""
    if rng.random() < 0.6:
        return float(rng.integers(4)) * np.pi / 2 + rng.normal(0, np.deg2rad(2))
    return float(rng.uniform(0, 2 * np.pi))


class _RoomBuilder:
    """Collects the primitives of one room; ``place`` keeps floor footprints apart."""

    def __init__(self, rng: np.random.Generator, size: np.ndarray):
        self.rng, self.size = rng, size
        self.boxes, self.cyls, self.sphs, self.ells = [], [], [], []
        self.footprints: list = []  # (x, y, radius) of placed floor items

    # -- primitives
    def box(self, c, half, yaw: float) -> None:
        self.boxes.append([c[0], c[1], c[2], half[0], half[1], half[2], yaw])

    @staticmethod
    def local_xy(origin, yaw: float, u) -> tuple:
        """World ``(x, y)`` of the point ``u = (along x, along y)`` of the frame ``origin`` + ``yaw``."""
        c, s = np.cos(yaw), np.sin(yaw)
        return origin[0] + c * u[0] - s * u[1], origin[1] + s * u[0] + c * u[1]

    def local_box(self, origin, yaw: float, u, half) -> None:
        """A box whose centre is ``u = (along x, along y, z)`` in the frame ``origin`` + ``yaw``."""
        self.box((*self.local_xy(origin, yaw, u), u[2]), half, yaw)

    def cylinder(self, x, y, z0, z1, r) -> None:
        self.cyls.append([x, y, z0, z1, r])

    def resting_ellipsoid(self, x, y, z0, axes, quat) -> None:
        """An ellipsoid standing on the plane ``z = z0`` (sunk by 10 % so that it touches it)."""
        rot = quat_to_matrix(quat / np.linalg.norm(quat))
        half_height = float(np.sqrt(((rot[2] * axes) ** 2).sum()))
        self.ells.append([x, y, z0 + 0.9 * half_height, *axes, *quat])

    def random_quat(self) -> np.ndarray:
        q = self.rng.normal(size=4)
        return q / np.linalg.norm(q)

    # -- placement
    def wall_length(self, wall: int) -> float:
        """Walls 0: x = 0, 1: y = 0, 2: x = max, 3: y = max."""
        return float(self.size[1] if wall in (0, 2) else self.size[0])

    def on_wall(self, wall: int, along: float, out: float) -> tuple:
        """World ``(x, y, yaw)`` of a point ``out`` from ``wall``, ``along`` it; the yaw turns a
        box's local x axis onto the wall normal (its depth) and local y along the wall."""
        sx, sy = self.size[0], self.size[1]
        return {
            0: (out, along, 0.0),
            1: (along, out, np.pi / 2),
            2: (sx - out, along, np.pi),
            3: (along, sy - out, -np.pi / 2),
        }[wall]

    def place(self, radius: float, against_wall: bool):
        """A free floor position for an item of footprint ``radius`` (None after 20 tries)."""
        rng, size = self.rng, self.size
        for _ in range(20):
            if against_wall:
                wall = int(rng.integers(4))
                length = self.wall_length(wall)
                if length <= 2 * radius + 0.1:
                    continue
                x, y, _ = self.on_wall(wall, rng.uniform(radius, length - radius), radius + 0.02)
                xy = (x, y)
            else:
                if min(size[:2]) <= 2 * radius + 0.2:
                    return None
                xy = (
                    rng.uniform(radius + 0.1, size[0] - radius - 0.1),
                    rng.uniform(radius + 0.1, size[1] - radius - 0.1),
                )
            if all(np.hypot(xy[0] - x, xy[1] - y) > radius + r for x, y, r in self.footprints):
                self.footprints.append((xy[0], xy[1], radius))
                return np.array(xy)
        return None

    # -- clutter
    def small_item(self, x, y, z0, scale: float = 1.0) -> None:
        """A box, an upright cylinder or a tumbled ellipsoid standing on ``z = z0``."""
        rng = self.rng
        kind = rng.random()
        if kind < 0.4:
            h = rng.uniform(0.02, 0.15, 3) * scale
            self.box((x, y, z0 + h[2]), h, rng.uniform(0, 2 * np.pi))
        elif kind < 0.65:
            self.cylinder(x, y, z0, z0 + rng.uniform(0.04, 0.35) * scale, rng.uniform(0.02, 0.1) * scale)
        else:
            self.resting_ellipsoid(x, y, z0, rng.uniform(0.03, 0.15, 3) * scale, self.random_quat())

    def clutter_on(self, top_c, top_half, yaw: float, lo: int = 1, hi: int = 7) -> None:
        """``lo..hi-1`` small items on a horizontal top surface (centre ``top_c``, half extents)."""
        for _ in range(int(self.rng.integers(lo, hi))):
            u = self.rng.uniform(-0.75, 0.75, 2) * top_half[:2]
            self.small_item(*self.local_xy(top_c, yaw, u), top_c[2] + top_half[2])

    def floor_heap(self) -> None:
        """2-6 items (up to 1.5 times the tabletop size) piled within 0.25 m of a free floor spot."""
        xy = self.place(0.6, against_wall=self.rng.random() < 0.6)
        if xy is None:
            return
        for _ in range(int(self.rng.integers(2, 7))):
            d = self.rng.uniform(-0.25, 0.25, 2)
            self.small_item(xy[0] + d[0], xy[1] + d[1], 0.0, scale=self.rng.uniform(1.0, 1.5))

    # -- furniture
    def cabinet(self) -> None:  # cabinets, beds, sofas, boxes
        rng = self.rng
        half = np.array([rng.uniform(0.15, 0.9), rng.uniform(0.15, 0.6), rng.uniform(0.15, 1.0)])
        xy = self.place(float(np.hypot(*half[:2])), against_wall=rng.random() < 0.5)
        if xy is None:
            return
        yaw = _furniture_yaw(rng)
        if rng.random() < 0.5:
            yaw = float(np.round(yaw / (np.pi / 2)) * np.pi / 2)
        self.box((xy[0], xy[1], half[2]), half, yaw)
        if rng.random() < 0.6:
            self.fronts(xy, yaw, half)
        if rng.random() < 0.35:  # a sofa / bed: cushions lying on it
            for _ in range(int(rng.integers(1, 4))):
                u = rng.uniform(-0.6, 0.6, 2) * half[:2]
                self.resting_ellipsoid(
                    xy[0] + u[0],
                    xy[1] + u[1],
                    2 * half[2],
                    np.array([rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.3), rng.uniform(0.05, 0.1)]),
                    _yaw_quat(rng.uniform(0, 2 * np.pi)) + rng.normal(0, 0.15, 4),
                )
        else:
            self.clutter_on(np.array([xy[0], xy[1], half[2]]), half, yaw)

    def fronts(self, xy, yaw: float, half) -> None:
        """Doors / drawers on a cabinet's local +x face: a grid of panels standing 1 cm proud of it,
        1.5 cm apart, each with a small handle."""
        rng = self.rng
        rows, cols = int(rng.integers(1, 5)), int(rng.integers(1, 3))
        cell_w, cell_h = 2 * half[1] / cols, 2 * half[2] / rows
        if cell_w < 0.1 or cell_h < 0.1:
            return
        for r in range(rows):
            for c in range(cols):
                v, z = -half[1] + (c + 0.5) * cell_w, (r + 0.5) * cell_h
                self.local_box(xy, yaw, (half[0] + 0.005, v, z), (0.005, cell_w / 2 - 0.0075, cell_h / 2 - 0.0075))
                hv = v + (0.0 if rows > 1 else 0.35 * cell_w * rng.choice([-1, 1]))
                hz = z + (0.3 * cell_h if rows == 1 else 0.0)
                self.local_box(xy, yaw, (half[0] + 0.02, hv, hz), (0.01, rng.uniform(0.01, 0.06), 0.01))

    def table(self) -> None:
        rng = self.rng
        half = np.array([rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.6), rng.uniform(0.015, 0.03)])
        height = rng.uniform(0.45, 0.8)
        xy = self.place(float(np.hypot(*half[:2])), against_wall=False)
        if xy is None:
            return
        yaw = _furniture_yaw(rng)
        top = np.array([xy[0], xy[1], height - half[2]])
        self.box(top, half, yaw)
        leg, leg_h = rng.uniform(0.02, 0.04), (height - 2 * half[2]) / 2
        for sx in (-1, 1):
            for sy in (-1, 1):
                self.local_box(xy, yaw, (sx * (half[0] - leg), sy * (half[1] - leg), leg_h), (leg, leg, leg_h))
        self.clutter_on(top, half, yaw, 2, 9)

    def chair(self) -> None:
        rng = self.rng
        w, seat_h = rng.uniform(0.2, 0.3), rng.uniform(0.4, 0.5)
        xy = self.place(w * 1.5, against_wall=False)
        if xy is None:
            return
        yaw = _furniture_yaw(rng)
        self.box((xy[0], xy[1], seat_h - 0.03), (w, w, 0.03), yaw)
        back_h = rng.uniform(0.25, 0.45)
        self.local_box(xy, yaw, (-(w - 0.02), 0.0, seat_h + back_h / 2), (0.02, w, back_h / 2))
        if rng.random() < 0.5:  # four legs, else a pedestal
            for sx in (-1, 1):
                for sy in (-1, 1):
                    self.local_box(
                        xy,
                        yaw,
                        (sx * (w - 0.02), sy * (w - 0.02), (seat_h - 0.06) / 2),
                        (0.02, 0.02, (seat_h - 0.06) / 2),
                    )
        else:
            self.cylinder(xy[0], xy[1], 0.0, seat_h - 0.06, rng.uniform(0.03, 0.06))

    def column(self) -> None:  # bins, pillars, lamps
        rng = self.rng
        r = rng.uniform(0.08, 0.4)
        xy = self.place(r, against_wall=rng.random() < 0.3)
        if xy is None:
            return
        top = self.size[2] if rng.random() < 0.15 else rng.uniform(0.3, 1.6)
        self.cylinder(xy[0], xy[1], 0.0, top, r)
        if top < 1.0 and rng.random() < 0.5:
            self.clutter_on(np.array([xy[0], xy[1], top]), np.array([r, r, 0.0]) / 1.5, 0.0, 1, 3)

    def ball(self) -> None:
        r = self.rng.uniform(0.1, 0.35)
        xy = self.place(r, against_wall=False)
        if xy is not None:
            self.sphs.append([xy[0], xy[1], r, r])

    def plant(self) -> None:
        """A pot and 4-12 leaves (thin ellipsoids) spread around a stem."""
        rng = self.rng
        r, pot_h = rng.uniform(0.1, 0.25), rng.uniform(0.15, 0.5)
        xy = self.place(r + 0.2, against_wall=rng.random() < 0.5)
        if xy is None:
            return
        self.cylinder(xy[0], xy[1], 0.0, pot_h, r)
        stem = rng.uniform(0.2, 0.9)
        self.cylinder(xy[0], xy[1], pot_h, pot_h + stem, 0.015)
        for _ in range(int(rng.integers(4, 13))):
            d = rng.normal(0, 0.12, 2)
            z = pot_h + rng.uniform(0.3, 1.0) * stem
            self.ells.append(
                [
                    xy[0] + d[0],
                    xy[1] + d[1],
                    z,
                    rng.uniform(0.06, 0.18),
                    rng.uniform(0.03, 0.07),
                    rng.uniform(0.005, 0.015),
                    *self.random_quat(),
                ]
            )

    def bookshelf(self) -> None:
        """Against a wall: two sides, 2-6 boards and rows of books of random thickness and height."""
        rng = self.rng
        wall = int(rng.integers(4))
        width, depth = rng.uniform(0.3, 0.6), rng.uniform(0.12, 0.18)  # half extents
        height = rng.uniform(0.8, min(2.2, self.size[2] - 0.2))
        length = self.wall_length(wall)
        if length <= 2 * width + 0.2:
            return
        along = rng.uniform(width + 0.05, length - width - 0.05)
        x, y, yaw = self.on_wall(wall, along, depth + 0.01)
        if not all(np.hypot(x - fx, y - fy) > np.hypot(width, depth) + fr for fx, fy, fr in self.footprints):
            return
        self.footprints.append((x, y, float(np.hypot(width, depth))))
        board = 0.01
        for side in (-1, 1):
            self.local_box((x, y), yaw, (0.0, side * (width - board), height / 2), (depth, board, height / 2))
        n_boards = int(rng.integers(2, 7))
        levels = np.linspace(board, height - board, n_boards)
        gap = levels[1] - levels[0]
        for z in levels:
            self.local_box((x, y), yaw, (0.0, 0.0, z), (depth, width - 2 * board, board))
        for z in levels[:-1]:
            v = -(width - 2 * board)
            end = v + rng.uniform(0.3, 0.95) * 2 * (width - 2 * board)
            while True:
                t = rng.uniform(0.008, 0.03)  # half thickness
                if v + 2 * t > end:
                    break
                h = min(rng.uniform(0.08, 0.16), 0.5 * gap - board)
                d = rng.uniform(0.6, 1.0) * depth
                self.local_box((x, y), yaw, (depth - d, v + t, z + board + h), (d, t, h))
                v += 2 * t + (0.0 if rng.random() < 0.8 else rng.uniform(0.01, 0.05))

    def wall_shelf(self) -> None:
        rng = self.rng
        wall = int(rng.integers(4))
        depth, width, thick = rng.uniform(0.12, 0.4), rng.uniform(0.3, 1.2), rng.uniform(0.02, 0.3)
        length = self.wall_length(wall)
        if length <= 2 * width + 0.1:
            return
        x, y, yaw = self.on_wall(wall, rng.uniform(width + 0.05, length - width - 0.05), depth)
        z = rng.uniform(0.9, self.size[2] - 0.3)
        self.box((x, y, z), (depth, width, thick / 2), yaw)
        self.clutter_on(np.array([x, y, z]), np.array([depth, width, thick / 2]), yaw, 0, 5)

    def wall_details(self) -> None:
        """Frames, radiators, switches and door frames on each wall; skirting boards (p = 0.5)."""
        rng, H = self.rng, self.size[2]
        skirting = rng.random() < 0.5
        for wall in range(4):
            length = self.wall_length(wall)
            if skirting:
                t, h = rng.uniform(0.005, 0.015), rng.uniform(0.03, 0.06)
                x, y, yaw = self.on_wall(wall, length / 2, t)
                self.box((x, y, h), (t, length / 2 - 0.02, h), yaw)
            for _ in range(int(rng.integers(0, 4))):
                kind = rng.random()
                if kind < 0.45:  # picture frame
                    t, w, h = rng.uniform(0.005, 0.03), rng.uniform(0.1, 0.5), rng.uniform(0.1, 0.4)
                    if length <= 2 * w + 0.2:
                        continue
                    x, y, yaw = self.on_wall(wall, rng.uniform(w + 0.1, length - w - 0.1), t)
                    self.box((x, y, rng.uniform(1.0, H - h - 0.2)), (t, w, h), yaw)
                elif kind < 0.65:  # radiator: a panel and vertical fins
                    w, h = rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.3)
                    if length <= 2 * w + 0.2:
                        continue
                    along = rng.uniform(w + 0.1, length - w - 0.1)
                    z = 0.12 + h
                    x, y, yaw = self.on_wall(wall, along, 0.04)
                    self.box((x, y, z), (0.01, w, h), yaw)
                    for v in np.arange(-w + 0.03, w - 0.02, rng.uniform(0.04, 0.07)):
                        fx, fy, _ = self.on_wall(wall, along + v, 0.065)
                        self.box((fx, fy, z), (0.02, 0.006, h - 0.01), yaw)
                elif kind < 0.85:  # switch or socket
                    x, y, yaw = self.on_wall(wall, rng.uniform(0.2, length - 0.2), 0.006)
                    self.box((x, y, rng.choice([0.3, 1.1]) + rng.normal(0, 0.02)), (0.006, 0.04, 0.04), yaw)
                else:  # door frame: two posts and a lintel
                    half_door, post = rng.uniform(0.4, 0.5), rng.uniform(0.03, 0.05)
                    if length <= 2 * half_door + 0.4:
                        continue
                    along, top, t = (
                        rng.uniform(half_door + 0.2, length - half_door - 0.2),
                        rng.uniform(2.0, min(2.2, H - 0.1)),
                        0.02,
                    )
                    for side in (-1, 1):
                        x, y, yaw = self.on_wall(wall, along + side * (half_door + post), t)
                        self.box((x, y, top / 2), (t, post, top / 2), yaw)
                    x, y, yaw = self.on_wall(wall, along, t)
                    self.box((x, y, top + post), (t, half_door + 2 * post, post), yaw)

    def ceiling_lamps(self) -> None:
        rng, H = self.rng, self.size[2]
        for _ in range(int(rng.integers(0, 3))):
            x, y = rng.uniform(0.5, self.size[0] - 0.5), rng.uniform(0.5, self.size[1] - 0.5)
            drop = rng.uniform(0.3, 0.8)
            self.cylinder(x, y, H - drop, H, 0.008)
            shade = rng.uniform(0.1, 0.25)
            self.ells.append([x, y, H - drop, shade, shade, rng.uniform(0.05, 0.15), 1.0, 0.0, 0.0, 0.0])

    def room(self, ceiling: bool) -> Room:
        return Room(
            size=self.size,
            ceiling=ceiling,
            boxes=np.asarray(self.boxes, dtype=np.float64).reshape(-1, 7),
            cylinders=np.asarray(self.cyls, dtype=np.float64).reshape(-1, 5),
            spheres=np.asarray(self.sphs, dtype=np.float64).reshape(-1, 4),
            ellipsoids=np.asarray(self.ells, dtype=np.float64).reshape(-1, 10),
        )


FURNITURE = ("cabinet", "table", "chair", "column", "bookshelf", "wall_shelf", "plant", "ball")
FURNITURE_P = (0.24, 0.17, 0.13, 0.1, 0.12, 0.1, 0.09, 0.05)


def random_room(rng: np.random.Generator) -> Room:
    """A furnished room (see the module docstring)."""
    size = np.array([rng.uniform(3.0, 8.0), rng.uniform(3.0, 8.0), rng.uniform(2.4, 3.2)])
    ceiling = bool(rng.random() < 0.6)
    b = _RoomBuilder(rng, size)
    area = size[0] * size[1]
    for _ in range(int(np.clip(round(area * rng.uniform(0.35, 0.6)), 6, 28))):
        getattr(b, rng.choice(FURNITURE, p=FURNITURE_P))()
    for _ in range(int(round(area * rng.uniform(0.1, 0.3)))):
        b.floor_heap()
    b.wall_details()
    if ceiling:
        b.ceiling_lamps()
    return b.room(ceiling)
