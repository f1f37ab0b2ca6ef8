"""The exploration world: area, obstacles, feedback regions, and coverage of the
feedback-denied part by a sensor footprint (shapely geometry, numpy rasters for lookups).

The feedback-denied region is ``area - obstacles - union of F_j`` (Assumption 3.4: no
feedback outside the regions). A pose path covers the ground its sensor's footprint sweeps
(:mod:`pipeline.planning.sensor`); its coverage is that ground's area within the denied region.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point, Polygon

from pipeline.planning.sensor import Sensor

DISC_SEGMENTS = 64  # polygon resolution of a disc (per quarter: 16)


@dataclass(frozen=True)
class World:
    """Exploration area, obstacles and feedback discs F_j (centres (N, 2), radius)."""

    area: Polygon
    obstacles: tuple[Polygon, ...]
    centers: np.ndarray
    radius: float

    @classmethod
    def of(
        cls,
        area: Sequence[Sequence[float]],
        obstacles: Sequence[Sequence[Sequence[float]]],
        centers: Sequence[Sequence[float]],
        radius: float,
    ) -> World:
        return cls(
            area=Polygon(area),
            obstacles=tuple(Polygon(o) for o in obstacles),
            centers=np.asarray(centers, dtype=float),
            radius=float(radius),
        )

    def regions(self, radius: float | None = None):
        """Union of the feedback discs (of ``radius``, default the regions' own)."""
        r = self.radius if radius is None else radius
        return shapely.union_all([Point(c).buffer(r, quad_segs=DISC_SEGMENTS // 4) for c in self.centers])

    @property
    def blocked(self):
        """Union of the obstacles (an empty geometry when there are none)."""
        return shapely.union_all(list(self.obstacles)) if self.obstacles else Polygon()

    @property
    def denied(self):
        """The feedback-denied free space whose coverage is measured."""
        return self.area.difference(self.regions()).difference(self.blocked)

    def free(self, clearance: float):
        """Where the reference may go: the area shrunk by ``clearance``, minus the obstacles
        grown by it (the tracking error stays below ``clearance``)."""
        return self.area.buffer(-clearance).difference(self.blocked.buffer(clearance))


def problems(w: World, keys: dict[str, str]) -> Iterator[tuple[str, str]]:
    """Geometric conditions a planning problem needs, as ``(key, rule)`` for config
    validation; ``keys`` names the config keys of ``area`` and ``obstacles``. (Disjoint
    regions, Assumption 3.4, are the loop's own check.)"""
    if not w.area.is_valid or w.area.area <= 0:
        yield keys["area"], "must be a simple polygon with positive area"
        return
    discs = [Point(c).buffer(w.radius, quad_segs=DISC_SEGMENTS // 4) for c in w.centers]
    if not any(w.area.intersects(d) for d in discs):
        yield (
            keys["area"],
            "contains no feedback region and touches none (Assumption 3.3 needs a start inside one)",
        )
    for i, ob in enumerate(w.obstacles):
        if not ob.is_valid or ob.area <= 0:
            yield f"{keys['obstacles']}.{i}", "must be a simple polygon with positive area"
        elif any(ob.covers(Point(c)) for c in w.centers):
            yield f"{keys['obstacles']}.{i}", "covers a landmark (the centre of a feedback region)"


@dataclass(frozen=True)
class Raster:
    """A boolean grid over a box (cell centres ``origin + (i + 1/2) h``); lookups outside
    the box are False."""

    origin: np.ndarray
    h: float
    mask: np.ndarray

    @classmethod
    def of(cls, geometry, bounds: Sequence[float], h: float) -> Raster:
        x0, y0, x1, y1 = bounds
        nx, ny = int(np.ceil((x1 - x0) / h)), int(np.ceil((y1 - y0) / h))
        xs, ys = x0 + (np.arange(nx) + 0.5) * h, y0 + (np.arange(ny) + 0.5) * h
        gx, gy = np.meshgrid(xs, ys)
        return cls(origin=np.array([x0, y0]), h=h, mask=shapely.contains_xy(geometry, gx, gy))

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i = np.floor((np.asarray(y) - self.origin[1]) / self.h).astype(int)
        j = np.floor((np.asarray(x) - self.origin[0]) / self.h).astype(int)
        ok = (i >= 0) & (i < self.mask.shape[0]) & (j >= 0) & (j < self.mask.shape[1])
        return np.where(
            ok, self.mask[np.clip(i, 0, self.mask.shape[0] - 1), np.clip(j, 0, self.mask.shape[1] - 1)], False
        )

    def centres(self) -> np.ndarray:
        """(M, 2) centres of the True cells."""
        i, j = np.nonzero(self.mask)
        return self.origin + (np.stack([j, i], axis=1) + 0.5) * self.h


def covered(poses: np.ndarray, sensor: Sensor, denied):
    """The part of ``denied`` the ``sensor`` sees along the pose path ``poses`` (n, 3)."""
    return sensor.swept(poses).intersection(denied)


def coverage_curve(
    t: np.ndarray, poses: np.ndarray, sensor: Sensor, denied, points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Covered fraction of ``denied`` at ``points`` times evenly spread over ``t`` (the swept
    ground grows piece by piece; consecutive pieces share their end pose)."""
    times = np.linspace(t[0], t[-1], points)
    idx = np.maximum(np.searchsorted(t, times, side="right"), 1)
    seen, done, frac = Polygon(), 0, []
    for k in idx:
        if k > done:
            seen, done = seen.union(sensor.swept(poses[max(done - 1, 0) : k])), k
        frac.append(seen.intersection(denied).area / denied.area)
    return times, np.array(frac)
