"""Dubins motions through OMPL: shortest Dubins paths (``ompl.base.DubinsStateSpace``) and,
where the direct path is blocked, obstacle-avoiding Dubins paths from RRT*
(``ompl.geometric.RRTstar``).

A Dubins car moves forward at constant speed with turning radius rho = v / omega_max, the
speed and turn-rate limits of the reference (Assumptions 3.5/3.6). Poses are
``(x, y, yaw)``. OMPL is randomised: :class:`DubinsPlanner` seeds OMPL's generator when it
opens, and the planners it creates draw their seeds from it in a fixed order, so one seed
gives one result. OMPL's nanobind objects are released when it closes (objects alive at
interpreter exit make nanobind print reference-leak warnings); the validity checker is a
plain function of a raster, so no reference cycle runs through C++.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from pipeline.planning.world import Raster

Pose = Sequence[float]
TWO_PI = 2 * np.pi
EPS, ZERO = 1e-6, -1e-7  # OMPL's DUBINS_EPS and DUBINS_ZERO
GOAL_BIAS = (
    0.2  # RRT*: fraction of samples drawn at the goal (OMPL's default 0.05 is slow to hit an exact goal)
)


def mod2pi(x: np.ndarray) -> np.ndarray:
    """Angles wrapped to [0, 2 pi), as OMPL's Dubins code wraps them (tiny negatives and
    values within EPS/2 of 2 pi become 0)."""
    xm = x - TWO_PI * np.floor(x / TWO_PI)
    xm = np.where(TWO_PI - xm < 0.5 * EPS, 0.0, xm)
    return np.where((x < 0) & (x > ZERO), 0.0, xm)


def dubins_lengths(starts: np.ndarray, ends: np.ndarray, rho: float) -> np.ndarray:
    """Shortest Dubins path lengths (n,) from poses ``starts`` to ``ends`` ((n, 3) arrays of
    x, y, yaw) with turning radius ``rho``: the minimum over the six words LSL, RSR, RSL, LSR,
    RLR, LRL (Shkel and Lumelsky's closed forms, as ``ompl.base.DubinsStateSpace.distance``
    evaluates them, with its tolerances), vectorised. Equal to OMPL's distance to rounding
    (a test compares them); one Python call per pair through the bindings cost most of a
    smoke plan's time."""
    a, b = np.asarray(starts, float), np.asarray(ends, float)
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    d = np.sqrt(dx * dx + dy * dy) / rho
    th = np.arctan2(dy, dx)
    al, be = mod2pi(a[:, 2] - th), mod2pi(b[:, 2] - th)
    ca, sa, cb, sb = np.cos(al), np.sin(al), np.cos(be), np.sin(be)
    c_ab = ca * cb + sa * sb
    inf = np.inf
    out = []
    tmp = 2.0 + d * d - 2.0 * (c_ab - d * (sa - sb))            # LSL
    th_ = np.arctan2(cb - ca, d + sa - sb)
    p = np.sqrt(np.maximum(tmp, 0))
    out.append(np.where(tmp >= ZERO, mod2pi(-al + th_) + p + mod2pi(be - th_), inf))
    tmp = 2.0 + d * d - 2.0 * (c_ab - d * (sb - sa))            # RSR
    th_ = np.arctan2(ca - cb, d - sa + sb)
    p = np.sqrt(np.maximum(tmp, 0))
    out.append(np.where(tmp >= ZERO, mod2pi(al - th_) + p + mod2pi(-be + th_), inf))
    tmp = d * d - 2.0 + 2.0 * (c_ab - d * (sa + sb))            # RSL
    p = np.sqrt(np.maximum(tmp, 0))
    th_ = np.arctan2(ca + cb, d - sa - sb) - np.arctan2(2.0, p)
    out.append(np.where(tmp >= ZERO, mod2pi(al - th_) + p + mod2pi(be - th_), inf))
    tmp = -2.0 + d * d + 2.0 * (c_ab + d * (sa + sb))           # LSR
    p = np.sqrt(np.maximum(tmp, 0))
    th_ = np.arctan2(-ca - cb, d + sa + sb) - np.arctan2(-2.0, p)
    out.append(np.where(tmp >= ZERO, mod2pi(-al + th_) + p + mod2pi(-be + th_), inf))
    tmp = 0.125 * (6.0 - d * d + 2.0 * (c_ab + d * (sa - sb)))  # RLR
    p = TWO_PI - np.arccos(np.clip(tmp, -1, 1))
    th_ = np.arctan2(ca - cb, d - sa + sb)
    t = mod2pi(al - th_ + 0.5 * p)
    out.append(np.where(np.abs(tmp) < 1.0, t + p + mod2pi(al - be - t + p), inf))
    tmp = 0.125 * (6.0 - d * d + 2.0 * (c_ab - d * (sa - sb)))  # LRL
    p = TWO_PI - np.arccos(np.clip(tmp, -1, 1))
    th_ = np.arctan2(-ca + cb, d + sa - sb)
    t = mod2pi(-al + th_ + 0.5 * p)
    out.append(np.where(np.abs(tmp) < 1.0, t + p + mod2pi(be - al - t + p), inf))
    length = np.min(out, axis=0)
    same = (d < EPS) & (np.abs(al - be) < EPS)
    return rho * np.where(same, d, length)


def _checker(free: Raster) -> Callable[[object], bool]:
    mask, (x0, y0), h = free.mask, (float(free.origin[0]), float(free.origin[1])), free.h
    ny, nx = mask.shape

    def valid(state) -> bool:
        i, j = int((state.getY() - y0) // h), int((state.getX() - x0) // h)
        return 0 <= i < ny and 0 <= j < nx and bool(mask[i, j])

    return valid


class DubinsPlanner:
    """Dubins geometry and RRT* detours over the free space ``free`` (a raster of where
    the reference may go). Use as a context manager: it seeds OMPL on entry and frees
    every OMPL object on exit."""

    def __init__(self, rho: float, free: Raster, seed: int | None, resolution: float, iterations: int):
        self.rho, self.free, self.seed = rho, free, seed
        self.resolution, self.iterations = resolution, iterations
        self._ou = self._ob = self._og = None

    def __enter__(self) -> DubinsPlanner:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        self._ou, self._ob, self._og = ou, ob, og
        self._level = ou.getLogLevel()
        if self.seed is not None:  # None: a second space drawing from the same seeded sequence
            ou.setLogLevel(ou.LOG_NONE)  # setSeed complains (harmlessly) once sampling has started
            ou.RNG.setSeed(max(int(self.seed), 1))  # OMPL replaces 0 by 1 with a warning
        ou.setLogLevel(ou.LOG_WARN)
        space = ob.DubinsStateSpace(self.rho)
        bounds = ob.RealVectorBounds(2)
        (x0, y0), (ny, nx) = self.free.origin, self.free.mask.shape
        bounds.setLow(0, float(x0))
        bounds.setLow(1, float(y0))
        bounds.setHigh(0, float(x0 + nx * self.free.h))
        bounds.setHigh(1, float(y0 + ny * self.free.h))
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(_checker(self.free))
        si.setStateValidityCheckingResolution(self.resolution / space.getMaximumExtent())
        si.setup()
        self.space, self.si, self._bounds = space, si, bounds
        self._a, self._b, self._out = space.allocState(), space.allocState(), space.allocState()
        return self

    def __exit__(self, *exc) -> None:
        self._ou.setLogLevel(self._level)
        self.space = self.si = self._bounds = self._a = self._b = self._out = None
        self._ou = self._ob = self._og = None

    def _set(self, state, pose: Pose):
        state.setX(float(pose[0]))
        state.setY(float(pose[1]))
        state.setYaw(float(pose[2]))
        return state

    def length(self, a: Pose, b: Pose) -> float:
        """Length of the shortest Dubins path from pose ``a`` to pose ``b`` (obstacles ignored)."""
        return self.space.distance(self._set(self._a, a), self._set(self._b, b))

    def lengths(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Dubins lengths for pairs of poses (rows of (n, 3) arrays; :func:`dubins_lengths`)."""
        a, b = (np.asarray(p, float).reshape(-1, 3) for p in (starts, ends))
        return dubins_lengths(a, b, self.rho)

    def pair_lengths(self, starts: np.ndarray, ends: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Dubins lengths from ``starts[i]`` to ``ends[j]`` (index arrays of equal length)."""
        return self.lengths(np.asarray(starts, float)[i], np.asarray(ends, float)[j])

    def sample(self, a: Pose, b: Pose, ds: float) -> tuple[np.ndarray, float]:
        """Poses along the shortest Dubins path from ``a`` to ``b`` at equal arc-length
        spacing <= ``ds`` ((n + 1, 3), ends included), and its length."""
        sa, sb, o = self._set(self._a, a), self._set(self._b, b), self._out
        length = self.space.distance(sa, sb)
        n = max(int(np.ceil(length / ds)), 1)
        out = np.empty((n + 1, 3))
        for k in range(n + 1):
            self.space.interpolate(sa, sb, k / n, o)
            out[k] = o.getX(), o.getY(), o.getYaw()
        return out, length

    def valid(self, poses: np.ndarray) -> bool:
        """Whether every pose lies in the free space."""
        return bool(self.free(poses[:, 0], poses[:, 1]).all())

    def detour(self, a: Pose, b: Pose, ds: float) -> tuple[np.ndarray, float] | None:
        """An obstacle-avoiding Dubins path from ``a`` to ``b`` found by RRT* within
        ``iterations`` iterations, sampled at spacing <= ``ds``, and its length; None if it
        found none."""
        ob, og = self._ob, self._og
        start, goal = self.space.allocState(), self.space.allocState()
        self._set(start, a)
        self._set(goal, b)
        if not (self.si.isValid(start) and self.si.isValid(goal)):
            return None
        pdef = ob.ProblemDefinition(self.si)
        pdef.setStartAndGoalStates(start, goal, 1e-6)
        planner = og.RRTstar(self.si)
        planner.setProblemDefinition(pdef)
        planner.setGoalBias(GOAL_BIAS)
        # RRT* warns that Dubins distances are asymmetric: its tree is then not optimal, but each
        # edge is still a forward Dubins motion, which is all we use (re-sampled and re-checked below).
        # A search that fails is reported by the result (None), not by OMPL's log
        self._ou.setLogLevel(self._ou.LOG_NONE)
        planner.setup()
        count, solved_at = [0], [None]

        def done() -> bool:
            """An iteration budget (so the result does not depend on the machine): at most
            ``iterations``, and a quarter of that after the first exact solution."""
            count[0] += 1
            if solved_at[0] is None and pdef.hasExactSolution():
                solved_at[0] = count[0]
            return count[0] > self.iterations or (
                solved_at[0] is not None and count[0] > solved_at[0] + self.iterations // 4
            )

        planner.solve(ob.PlannerTerminationCondition(done))
        self._ou.setLogLevel(self._ou.LOG_WARN)
        if not pdef.hasExactSolution():
            return None
        path = pdef.getSolutionPath()
        states = [path.getState(i) for i in range(path.getStateCount())]
        poses = [(s.getX(), s.getY(), s.getYaw()) for s in states]
        parts = [self.sample(p, q, ds) for p, q in zip(poses[:-1], poses[1:])]
        out = np.concatenate([parts[0][0]] + [p[1:] for p, _ in parts[1:]])
        return (out, sum(L for _, L in parts)) if self.valid(out) else None
