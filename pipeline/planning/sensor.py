"""Sensor footprints for exploration coverage: a disc about the vehicle, or the floor the
chapter-3 camera sees (Section 3.4: a monocular camera at a fixed height, optical axis level
and yawed from the heading; its field of view, height and yaw are the landmark dataset's).

A camera whose axis is level at height h with vertical half field of view phi_v sees the floor
from the depth h / tan(phi_v) along its axis onwards, within its horizontal half field of view
phi_h, out to a range we choose (the renderer's far plane is a clipping distance, not what the
vehicle can map). In the camera frame (depth x, lateral y) the footprint is therefore
{x >= h / tan(phi_v), |y| <= x tan(phi_h), x^2 + y^2 <= range^2}, a convex truncated wedge.

Frames: *body* coordinates have x along the heading and y to its left; a pose is
(x, y, theta) in the world.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

ARC_POINTS = 16  # polygon vertices on the far arc (coverage measurement)
BOUND_POINTS = 4096  # vertices of the circumscribed polygon the sweep bound is computed on
MAX_TURN = 0.01  # rad, largest heading change between the poses a camera's swept ground is built on
MAX_STEP = 0.25  # m, largest run between them


def rotate(xy: np.ndarray, angle) -> np.ndarray:
    """Points (..., 2) rotated counter-clockwise by ``angle`` (a scalar, or one per point)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def to_world(poses: np.ndarray, body: np.ndarray) -> np.ndarray:
    """Body-frame points (k, 2) placed at each pose (n, 3): world points (n, k, 2)."""
    return poses[:, None, :2] + rotate(body[None], poses[:, 2:3])


def resample(poses: np.ndarray, max_turn: float, max_step: float) -> np.ndarray:
    """The poses of a path (n, 3) at which a footprint's hulls are built: the first and last,
    one wherever the accumulated turn crosses a multiple of ``max_turn`` or the accumulated
    length one of ``max_step`` (straight stretches need no more), and poses linearly
    interpolated where a single step turns by more than ``max_turn``."""
    if len(poses) < 2:
        return poses
    turn = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(poses[:, 2])))])
    run = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])
    new = [np.diff(np.floor(v), prepend=-1.0) != 0 for v in (turn / max_turn, run / max_step)]
    keep = np.flatnonzero(new[0] | new[1])
    poses = poses[np.unique(np.append(keep, len(poses) - 1))]
    k = np.maximum(np.ceil(np.abs(np.diff(poses[:, 2])) / max_turn).astype(int), 1)
    seg = np.repeat(np.arange(len(k)), k)
    frac = (np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k)) / np.repeat(k, k)
    out = poses[seg] + frac[:, None] * (poses[seg + 1] - poses[seg])
    return np.vstack([out, poses[-1:]])


@dataclass(frozen=True)
class Sensor:
    """A footprint attached to the vehicle: a disc of radius ``radius`` (``camera`` False), or
    the camera's truncated wedge of range ``radius``, horizontal half field of view
    ``half_fov``, nearest visible floor depth ``near`` and axis at ``yaw`` from the heading."""

    radius: float
    camera: bool = False
    half_fov: float = np.pi
    near: float = 0.0
    yaw: float = 0.0

    @classmethod
    def disc(cls, radius: float) -> Sensor:
        return cls(radius=float(radius))

    @classmethod
    def from_camera(
        cls, range_m: float, fov_deg: float, width: int, height: int, mount_height: float,
        mount_yaw_deg: float,
    ) -> Sensor:
        """The floor footprint of a level pinhole camera (``fov_deg`` vertical, PyBullet's
        convention; the horizontal field follows from the aspect ``width / height``)."""
        tv = np.tan(np.radians(fov_deg) / 2)
        return cls(
            radius=float(range_m),
            camera=True,
            half_fov=float(np.arctan(tv * width / height)),
            near=float(mount_height / tv),
            yaw=float(np.radians(mount_yaw_deg)),
        )

    # ------------------------------------------------------------------ shape
    def contains(self, xb: np.ndarray, yb: np.ndarray) -> np.ndarray:
        """Whether body-frame points lie in the footprint."""
        if not self.camera:
            return xb * xb + yb * yb <= self.radius**2
        x, y = rotate(np.stack([xb, yb], axis=-1), -self.yaw).T  # camera frame: depth, lateral
        return (x >= self.near) & (np.abs(y) <= x * np.tan(self.half_fov)) & (x * x + y * y <= self.radius**2)

    def vertices(self, arc_points: int = ARC_POINTS, outer: bool = False) -> np.ndarray:
        """Body-frame vertices (counter-clockwise) of the footprint polygon; ``outer``: the
        far arc is circumscribed, so the polygon contains the footprint."""
        if not self.camera:
            ang = np.arange(arc_points) * 2 * np.pi / arc_points
            r = self.radius / np.cos(np.pi / arc_points) if outer else self.radius
            return np.column_stack([r * np.cos(ang), r * np.sin(ang)])
        t = np.tan(self.half_fov)
        a = min(self.half_fov, np.arccos(min(self.near / self.radius, 1.0)))  # arc's half angle
        ang = np.linspace(-a, a, arc_points)
        r = self.radius / np.cos(a / (arc_points - 1)) if outer else self.radius
        y_end = self.near * t if a == self.half_fov else r * np.sin(a)  # the near line's ends
        arc = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
        return rotate(np.vstack([[self.near, -y_end], arc, [self.near, y_end]]), self.yaw)

    @property
    def area(self) -> float:
        return float(Polygon(self.vertices(BOUND_POINTS, outer=True)).area)

    @property
    def side(self) -> int:
        """Which side of the heading the footprint leans to: +1 left, -1 right, 0 neither
        (the disc). A loiter turning away from that side (clockwise for +1) keeps it
        looking out of the region."""
        y = float(Polygon(self.vertices(BOUND_POINTS)).centroid.y)
        return int(np.sign(round(y, 9)))

    @property
    def swath(self) -> float:
        """Width of the strip the footprint sweeps along a straight line (across the heading)."""
        y = self.vertices(BOUND_POINTS)[:, 1]
        return float(y.max() - y.min())

    @functools.cached_property
    def probe(self) -> tuple[np.ndarray, float]:
        """A body-frame circle (centre, radius) that encloses the footprint (neighbour queries;
        computed once per sensor: every coverage query asks for it)."""
        v = self.vertices(BOUND_POINTS, outer=True)
        centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
        return centre, float(np.linalg.norm(v - centre, axis=1).max())

    # ------------------------------------------------------------------ what poses see
    def seen(self, tree, cells: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cells (indices into ``cells``, a KD-tree ``tree`` over them) inside the footprint of
        each pose, as flat (cell, pose) index arrays."""
        centre, r = self.probe
        hits = tree.query_ball_point(to_world(poses, centre[None])[:, 0], r, return_sorted=False)
        owner = np.repeat(np.arange(len(poses)), [len(h) for h in hits])
        idx = np.concatenate([np.asarray(h, dtype=int) for h in hits]) if len(hits) else np.zeros(0, int)
        body = rotate(cells[idx] - poses[owner, :2], -poses[owner, 2])
        keep = self.contains(body[:, 0], body[:, 1])
        return idx[keep], owner[keep]

    def swept(self, poses: np.ndarray):
        """The ground the footprint sweeps along a pose path (n, 3): the path's buffer for the
        disc; for the camera, the union of the convex hulls of consecutive footprints, at poses
        ``MAX_TURN`` of heading or ``MAX_STEP`` of path apart (:func:`resample`; the hulls are exact
        for straight motion and over-count a turn by O(MAX_TURN): about 0.1 % on a 3 rad arc)."""
        if not self.camera:
            if len(poses) < 2:
                return Point(poses[0, :2]).buffer(self.radius)
            return LineString(poses[:, :2]).buffer(self.radius, quad_segs=8)
        poses = resample(poses, MAX_TURN, MAX_STEP)
        world = to_world(poses, self.vertices())  # (n, k, 2)
        pairs = np.concatenate([world[:-1], world[1:]], axis=1) if len(poses) > 1 else world
        return shapely.union_all(shapely.convex_hull(shapely.multipoints(pairs)))

    # ------------------------------------------------------------------ sweep bound
    def sweep_rate(self, speed: float, omega: float) -> float:
        """The rate (m^2/s) at which the footprint can sweep new ground while the vehicle moves
        at ``speed`` and turn rate ``omega``: the outward flux of the boundary's velocity,
        integral of max(u . n, 0) ds, with u = (speed - omega y, omega x) in the body frame.
        Computed exactly on the circumscribed polygon, which contains the footprint."""
        v = self.vertices(BOUND_POINTS, outer=True)
        a, b = v, np.roll(v, -1, axis=0)
        keep = np.linalg.norm(b - a, axis=1) > 0  # the near line may meet the arc at a vertex
        a, b = a[keep], b[keep]
        edge = b - a
        length = np.linalg.norm(edge, axis=1)
        n = np.column_stack([edge[:, 1], -edge[:, 0]]) / length[:, None]  # outward (counter-clockwise)

        def flux(p: np.ndarray) -> np.ndarray:
            return (speed - omega * p[:, 1]) * n[:, 0] + omega * p[:, 0] * n[:, 1]

        fa, fb = flux(a), flux(b)
        both = length * (fa + fb) / 2
        mixed = length * np.maximum(fa, fb) ** 2 / (2 * np.abs(fa - fb) + 1e-300)
        return float(np.where((fa >= 0) & (fb >= 0), both, np.where((fa <= 0) & (fb <= 0), 0.0, mixed)).sum())

    def ceiling(self, duration: float, speed: float, omega_max: float, denied_area: float) -> float:
        """The largest fraction of ``denied_area`` the footprint can cover over ``duration`` at
        ``speed`` with turn rates up to ``omega_max``, whatever the path and the dwell-time
        conditions: its own area plus ``duration`` times the largest sweep rate (the flux is
        convex in the turn rate, so the largest rate is at |omega| = omega_max or 0). For the
        disc it is 2 r L + pi r^2."""
        rate = max(self.sweep_rate(speed, w) for w in (-omega_max, 0.0, omega_max))
        return min((self.area + duration * rate) / denied_area, 1.0)
