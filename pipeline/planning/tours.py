"""Exploration tours: the dwell-time-aware coverage planner, a nearest-frontier planner
with the same dwell constraints, and a lawnmower sweep that ignores them.

A dwell-aware tour alternates *visits* and *excursions*. A visit runs inside the feedback
region shrunk by the tracking margin (so the vehicle, within that margin of the reference,
has feedback): from its entry pose on the shrunk boundary to an exit pose on it, by the
shortest inside path that lasts the (3-78) minimum for the predicted arrival error: straight
through, through an interior pose, or around a loiter circle. An excursion is a Dubins path exit ->
viewpoint -> entry of the same or another region, outside every shrunk region (and clear
of every other region's band), shorter than the (3-72) maximum for its predicted departure
error (:mod:`pipeline.planning.dwell`). Both conditions keep ``margin_s`` of slack.

The two dwell-aware policies differ only in which feasible excursion they take next:
``coverage`` maximises newly covered denied area per unit time over a shortlist of
candidates; ``frontier`` goes to the viewpoint nearest the nearest uncovered reachable
cell by the quickest feasible excursion (Yamauchi-style frontier exploration).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import DwellError
from pipeline.planning import dwell as dw
from pipeline.planning.dubins import DubinsPlanner
from pipeline.planning.sensor import Sensor
from pipeline.planning.world import Raster, World

POLICIES = ("coverage", "frontier")
EVALUATIONS_PER_PICK = 40  # candidates tried per feasible one wanted, at most
VIA_TRIES = 4  # interior poses tried per exit (shortest first) before falling back to the loiter
LINGER_RAD = 0.5  # rad of heading kept free after every step for the loiter the tour may end on
LINGER_CHOICES = 2  # loiter joins per sense (shortest first) the tour's ending is chosen among


class PlanningError(DwellError):
    """No tour satisfies the constraints (the shell prints the one-line reason, exit 1)."""
TWO_PI = 2 * np.pi


@dataclass(frozen=True)
class Spec:
    """What every planner shares: limits, margins, sampling and the time budget."""

    speed: float  # m/s, v_d1 (constant, Dubins car)
    omega_max: float  # rad/s, |v_d2| limit inside the regions; turning radius rho = speed / omega_max
    omega_u: float  # rad/s, |v_d2| limit outside them (lower: |v_1| grows with v_d2 x tracking error)
    margin: float  # m, tracking margin: regions shrunk, obstacles grown by it
    margin_s: float  # s, slack kept on (3-72) and (3-78)
    ds: float  # m, pose spacing along paths
    sensor: Sensor  # footprint coverage is counted with
    horizon: float  # s, time budget
    start_region: int
    initial_error: tuple[float, float, float]
    loiter_radius: float  # m, radius of the loiter circles inside the shrunk regions
    angles: int  # entry/exit stations per region boundary
    offsets: tuple[float, ...]  # rad, heading offsets of stations from the radial direction
    loiter_angles: int  # loiter poses per circle and direction
    via_points: int  # interior poses per region for pass-through visits: the centre and a ring of this many
    viewpoint_spacing: float  # m
    headings: int  # viewpoint headings
    shortlist: int  # feasible candidates compared exactly per step (coverage policy)
    heading_limits: tuple[float, float]  # rad, the unwrapped heading stays inside (projection set of (3-11))

    @property
    def rho(self) -> float:
        return self.speed / self.omega_max

    @property
    def rho_u(self) -> float:
        return self.speed / self.omega_u


@dataclass
class Plan:
    """Poses along the tour (spacing <= ds, consecutive pieces share their end pose), the
    arc length of each pose, and the visits/excursions with their predicted bounds."""

    poses: np.ndarray
    s: np.ndarray
    steps: list[dict] = field(default_factory=list)
    # the tour never leaves its first region and no candidate of its first step was feasible:
    # a tighter (3-72) budget only removes candidates there, so it gives this tour too
    confined: bool = False

    def duration(self, speed: float, h: float) -> float:
        """The plan's duration at ``speed``, down to a whole number of steps ``h``."""
        return float(np.floor(self.s[-1] / speed / h + 1e-9) * h)


def _circle_poses(center: np.ndarray, radius: float, angles: np.ndarray, heading: np.ndarray) -> np.ndarray:
    return np.stack(
        [center[0] + radius * np.cos(angles), center[1] + radius * np.sin(angles), heading], axis=1
    )


def _arc(center: np.ndarray, radius: float, start: float, sweep: float, sigma: int, ds: float) -> np.ndarray:
    """Poses along a loiter arc of ``sweep`` rad (direction sigma = +1 CCW, -1 CW)."""
    n = max(int(np.ceil(radius * sweep / ds)), 1)
    ang = start + sigma * sweep * np.arange(n + 1) / n
    return _circle_poses(center, radius, ang, ang + sigma * np.pi / 2)


class _Pieces:
    """A growing path: pose arrays and their lengths."""

    def __init__(self) -> None:
        self.parts: list[np.ndarray] = []
        self.lengths: list[float] = []

    def add(self, poses: np.ndarray, length: float) -> None:
        self.parts.append(poses)
        self.lengths.append(length)

    def plan(self, steps: list[dict]) -> Plan:
        poses, s, base = [], [], 0.0
        for i, (p, L) in enumerate(zip(self.parts, self.lengths)):
            frac = np.linspace(0.0, 1.0, len(p))
            keep = slice(0 if i == 0 else 1, None)
            poses.append(p[keep])
            s.append(base + L * frac[keep])
            base += L
        return Plan(poses=np.concatenate(poses), s=np.concatenate(s), steps=steps)


class Stations:
    """Entry, exit and loiter poses of every region, the viewpoints, and the Dubins
    lengths between them (computed once per plan through OMPL): ``inside`` moves within the
    regions (turning radius ``spec.rho``), ``outside`` along excursions (``spec.rho_u``)."""

    def __init__(self, world: World, spec: Spec, inside: DubinsPlanner, outside: DubinsPlanner,
                 model: dw.SwitchModel):
        self.world, self.spec, self.inside, self.outside = world, spec, inside, outside
        c, n = world.centers, len(world.centers)
        self.r_in = world.radius - spec.margin  # shrunk region: feedback guaranteed
        self.r_out = world.radius + spec.margin  # grown region: no feedback guaranteed
        beta = np.arange(spec.angles) * TWO_PI / spec.angles
        off = np.asarray(spec.offsets, float)
        b, o = np.repeat(beta, len(off)), np.tile(off, len(beta))
        self.exits = np.stack([_circle_poses(c[j], self.r_in, b, b + o) for j in range(n)])  # (N, X, 3)
        self.entries = np.stack([_circle_poses(c[j], self.r_in, b, b + np.pi + o) for j in range(n)])
        gam = np.arange(spec.loiter_angles) * TWO_PI / spec.loiter_angles
        self.loiter_sigma = np.repeat([1, -1], len(gam))
        self.loiter_angle = np.tile(gam, 2)
        self.via = np.stack([self._via_poses(c[j]) for j in range(n)])  # (N, W, 3)
        self.loiter = np.stack(
            [
                _circle_poses(
                    c[j],
                    spec.loiter_radius,
                    self.loiter_angle,
                    self.loiter_angle + self.loiter_sigma * np.pi / 2,
                )
                for j in range(n)
            ]
        )
        # the longest excursion any departure could be granted: (3-72) for the least departure error
        self.reach = spec.speed * dw.longest_excursion(model)
        self.viewpoints = self._viewpoints()
        flat_x, flat_e = self.exits.reshape(-1, 3), self.entries.reshape(-1, 3)
        self.d_out = self._pair_lengths(
            flat_x, self.viewpoints, self._gap(self.viewpoints)[None, :]
        )  # (N X, V)
        self.d_in = self._pair_lengths(
            self.viewpoints, flat_e, self._gap(self.viewpoints)[:, None]
        )  # (V, N E)
        per_region = self.d_in.reshape(len(self.viewpoints), n, -1)
        self.in_arg = (
            per_region.argmin(axis=2) + np.arange(n)[None] * per_region.shape[2]
        )  # (V, N) flat entry
        self.in_min = per_region.min(axis=2)  # (V, N)
        self.loiter_exit = np.stack(
            [self._all_lengths(self.loiter[j], self.exits[j]) for j in range(n)]
        )  # (N, L, X)
        # (N, W, X): interior pose -> exit
        self.via_exit = np.stack([self._all_lengths(self.via[j], self.exits[j]) for j in range(n)])
        self.nx = self.exits.shape[1]
        # s, a lower bound on any excursion: exit -> viewpoint -> entry of the nearest kind
        self.shortest_excursion = float((self.d_out.min(axis=0) + self.in_min.min(axis=1)).min()) / spec.speed
        self.sight = Sight(world, spec.sensor, spec.ds, self.viewpoints)
        self.segments: dict[tuple, tuple[np.ndarray, float] | None] = {}  # Engine.segment's cache

    def _via_poses(self, center: np.ndarray) -> np.ndarray:
        """Interior poses of a pass-through visit (entry -> pose -> exit): the centre and a ring
        at half the loiter radius, each with ``spec.headings`` headings."""
        s = self.spec
        ang = np.arange(s.via_points) * TWO_PI / s.via_points
        ring = 0.5 * s.loiter_radius * np.column_stack([np.cos(ang), np.sin(ang)])
        pts = np.vstack([center, center + ring])
        yaw = np.arange(s.headings) * TWO_PI / s.headings - np.pi
        return np.column_stack([np.repeat(pts, len(yaw), 0), np.tile(yaw, len(pts))])

    def _gap(self, poses: np.ndarray) -> np.ndarray:
        """Distance from each pose to the nearest shrunk region: a lower bound on either leg."""
        d = np.linalg.norm(poses[:, None, :2] - self.world.centers[None], axis=-1)
        return d.min(axis=1) - self.r_in

    def _viewpoints(self) -> np.ndarray:
        s = self.spec
        grid = Raster.of(self.world.free(s.margin), self.world.area.bounds, s.viewpoint_spacing).centres()
        gap = self._gap(grid)
        pts = grid[(gap >= 2 * s.margin) & (2 * gap <= self.reach)]
        yaw = np.arange(s.headings) * TWO_PI / s.headings - np.pi
        return np.concatenate([np.column_stack([pts, np.full(len(pts), a)]) for a in yaw])

    def _all_lengths(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        i, j = np.divmod(np.arange(len(starts) * len(ends)), len(ends))
        return self.inside.pair_lengths(starts, ends, i, j).reshape(len(starts), len(ends))

    def _pair_lengths(self, starts: np.ndarray, ends: np.ndarray, other_leg: np.ndarray) -> np.ndarray:
        """Dubins lengths where the straight-line distance plus the least length of the other
        leg fits the reach (inf elsewhere)."""
        euclid = np.linalg.norm(starts[:, None, :2] - ends[None, :, :2], axis=-1)
        out = np.full(euclid.shape, np.inf)
        i, j = np.nonzero(euclid + other_leg <= self.reach)
        out[i, j] = self.outside.pair_lengths(starts, ends, i, j)
        return out

    def region_of_entry(self, flat: np.ndarray) -> np.ndarray:
        return flat // self.entries.shape[1]


class Sight:
    """The denied region's coverage raster (cells of side ``ds``) and what the sensor sees of
    it: from every viewpoint, and along path pieces. A piece's cells are cached by its poses,
    so the plans made on one set of stations share them (the cells seen along several pieces
    are the union of each one's: the footprint is taken pose by pose)."""

    def __init__(self, world: World, sensor: Sensor, ds: float, viewpoints: np.ndarray):
        from scipy.spatial import cKDTree  # only when planning (config validation imports this module)

        self.sensor = sensor
        self.cells = Raster.of(world.denied, world.area.bounds, ds).centres()
        self.tree = cKDTree(self.cells)
        # the cells each viewpoint pose sees, flattened: near_cells[near_owner == v]
        self.near_cells, self.near_owner = sensor.seen(self.tree, self.cells, viewpoints)
        self._pieces: dict[bytes, np.ndarray] = {}

    def footprint(self, parts: list[tuple[np.ndarray, float]]) -> np.ndarray:
        """Sorted indices of the cells seen from the poses of the parts (poses (n, 3), length)."""
        out = []
        for poses, _ in parts:
            key = np.ascontiguousarray(poses, dtype=float).tobytes()
            if key not in self._pieces:
                self._pieces[key] = np.unique(self.sensor.seen(self.tree, self.cells, poses)[0])
            out.append(self._pieces[key])
        return np.unique(np.concatenate(out))


class _Engine:
    """Greedy construction of a dwell-aware tour (shared by both policies)."""

    def __init__(self, st: Stations, model: dw.SwitchModel, policy: str):
        self.st, self.model, self.policy = st, model, policy
        self.sight = st.sight
        self.uncovered = np.ones(len(self.sight.cells), dtype=bool)
        self.exhausted = False  # the last step found no feasible candidate among all it had

    # ------------------------------------------------------------------ geometry
    def segment(self, a: np.ndarray, b: np.ndarray, dub: DubinsPlanner) -> tuple[np.ndarray, float] | None:
        """The shortest Dubins path a -> b (poses, length) of ``dub`` if it is in the free space
        (cached on the stations: every plan on them shares it)."""
        key = (id(dub), tuple(np.round(a, 9)), tuple(np.round(b, 9)))
        cache = self.st.segments
        if key not in cache:
            seg = dub.sample(a, b, self.st.spec.ds)
            cache[key] = seg if dub.valid(seg[0]) else None
        return cache[key]

    def _dist(self, poses: np.ndarray) -> np.ndarray:
        return np.linalg.norm(poses[:, None, :2] - self.st.world.centers[None], axis=-1)

    def inside_ok(self, poses: np.ndarray, k: int) -> bool:
        return bool((self._dist(poses)[:, k] <= self.st.r_in + 1e-6).all())

    def outside_ok(self, poses: np.ndarray, k: int, m: int) -> bool:
        """Outside every shrunk region; beyond every grown region except while leaving k
        (distance to k rising) at the start and reaching m (distance falling) at the end."""
        d = self._dist(poses)
        if (d < self.st.r_in - 1e-6).any():
            return False
        far = (d >= self.st.r_out).all(axis=1)
        if not far.any():
            return False
        i1, i2 = int(np.argmax(far)), len(far) - 1 - int(np.argmax(far[::-1]))
        if not far[i1 : i2 + 1].all():
            return False
        others = np.ones(d.shape[1], dtype=bool)
        others[[k, m]] = False
        head, tail = d[: i1 + 1], d[i2:]
        return bool(
            (head[:, others] >= self.st.r_out).all()
            and (tail[:, others] >= self.st.r_out).all()
            and (np.diff(head[:, k]) >= -1e-9).all()
            and (np.diff(tail[:, m]) <= 1e-9).all()
        )

    # ------------------------------------------------------------------ visits
    def visit_options(self, pose: np.ndarray, k: int, need: float):
        """Per exit of region k: the shortest inside path from ``pose`` of length >= ``need``,
        through the loiter circle (la, lb, laps), direct (la = -1) or through an interior pose
        (-2, w, 0)."""
        st, R = self.st, self.st.spec.loiter_radius
        to_loiter = st.inside.lengths(np.repeat(pose[None], len(st.loiter[k]), 0), st.loiter[k])
        best = np.full(st.nx, np.inf)
        choice = np.zeros((st.nx, 3), dtype=int)
        for sigma in (1, -1):
            idx = np.flatnonzero(st.loiter_sigma == sigma)
            ang = st.loiter_angle[idx]
            sweep = np.mod(sigma * (ang[None, :] - ang[:, None]), TWO_PI)  # (la, lb)
            base = to_loiter[idx][:, None, None] + R * sweep[:, :, None] + st.loiter_exit[k][idx][None, :, :]
            laps = np.maximum(np.ceil((need - base) / (TWO_PI * R)), 0.0)
            total = (base + laps * TWO_PI * R).reshape(-1, st.nx)
            arg = total.argmin(axis=0)
            better = total[arg, np.arange(st.nx)] < best
            best = np.where(better, total[arg, np.arange(st.nx)], best)
            la, lb = np.unravel_index(arg, sweep.shape)
            choice[better] = np.stack([idx[la], idx[lb], laps.reshape(-1, st.nx)[arg, np.arange(st.nx)]], 1)[
                better
            ]
        direct = st.inside.lengths(np.repeat(pose[None], st.nx, 0), st.exits[k])
        use = (direct >= need) & (direct <= best)
        choice[use] = (-1, -1, 0)
        best = np.where(use, direct, best)
        # pass-through visits: entry -> interior pose -> exit, the shortest one that lasts the minimum
        to_via = st.inside.lengths(np.repeat(pose[None], len(st.via[k]), 0), st.via[k])
        via = to_via[:, None] + st.via_exit[k]  # (W, X)
        via[via < need] = np.inf
        for x in np.flatnonzero(via.min(axis=0) < best):
            for w in np.argsort(via[:, x], kind="stable")[:VIA_TRIES]:
                if via[w, x] >= best[x]:
                    break
                if self.visit_path(pose, k, x, (-2, w, 0)) is not None:
                    best[x], choice[x] = via[w, x], (-2, w, 0)
                    break
        return best, choice

    def visit_path(self, pose: np.ndarray, k: int, x: int, choice: np.ndarray) -> list | None:
        """The visit from ``pose`` to exit x as (poses, length) parts, if free and inside."""
        st, R = self.st, self.st.spec.loiter_radius
        la, lb, laps = (int(v) for v in choice)
        if la == -2:  # pass-through visit via interior pose lb
            parts = [
                self.segment(pose, st.via[k, lb], st.inside),
                self.segment(st.via[k, lb], st.exits[k, x], st.inside),
            ]
        elif la < 0:
            parts = [self.segment(pose, st.exits[k, x], st.inside)]
        else:
            sigma, a0 = int(st.loiter_sigma[la]), float(st.loiter_angle[la])
            sweep = np.mod(sigma * (st.loiter_angle[lb] - a0), TWO_PI) + laps * TWO_PI
            arc = _arc(st.world.centers[k], R, a0, sweep, sigma, st.spec.ds)
            parts = [
                self.segment(pose, st.loiter[k, la], st.inside),
                (arc, R * sweep) if st.inside.valid(arc) else None,
                self.segment(st.loiter[k, lb], st.exits[k, x], st.inside),
            ]
        if any(p is None for p in parts) or not all(self.inside_ok(p, k) for p, _ in parts):
            return None
        return parts

    # ------------------------------------------------------------------ one step
    def step(self, pose: np.ndarray, k: int, t: float, t_arr: float, rho2: float, ending: bool = False):
        """The next visit + excursion from ``pose`` in region k, or None; ``ending``: as the
        last step, with the tour's ending after it."""
        st, s, m = self.st, self.st.spec, self.model
        need_t = float(dw.min_dwell(rho2, m)) + s.margin_s - (t - t_arr)
        L_in, choice = self.visit_options(pose, k, s.speed * max(need_t, 0.0))
        dwell_a = (t - t_arr) + L_in / s.speed
        rho2_dep = dw.departure_rho_sq(rho2, dwell_a, m)
        L_max = s.speed * (dw.max_dwell(rho2_dep, m) - s.margin_s)
        L_max = np.minimum(L_max, s.speed * (s.horizon - t) - L_in)
        d_out = st.d_out[k * st.nx + np.arange(st.nx)]  # (X, V)
        views = np.flatnonzero(np.isfinite(d_out).any(axis=0))
        total = d_out[:, views, None] + st.in_min[views][None]  # (X, V', N)
        xi, vi, mi = np.nonzero(total <= L_max[:, None, None])
        if not len(xi):
            self.exhausted = True  # nothing fits the (3-72) length: every candidate (none) was tried
            return None
        cand = (xi, views[vi], st.in_arg[views[vi], mi], total[xi, vi, mi])
        # the next visit costs at least its (3-78) minimum: charge it to the excursion, up to the
        # end of the time budget (the last visit is not bound by it: time left then is spent anyway)
        after = dw.min_dwell(dw.arrival_rho_sq(rho2_dep[xi], cand[3] / s.speed, m), m) + s.margin_s
        time = np.minimum((L_in[xi] + cand[3]) / s.speed + after, s.horizon - t)
        # a step after which no other fits ends the tour: its ending (a loiter for the rest of the
        # budget) is part of it, and it is charged all the time left
        rest = s.horizon - t - (L_in[xi] + cand[3]) / s.speed
        last = ending | (rest < after + st.shortest_excursion)
        time = np.where(last, s.horizon - t, time)
        # the coverage policy compares the first ``shortlist`` candidates that turn out feasible
        # (in proxy order); the frontier policy takes the first feasible one
        wanted = 1 if self.policy == "frontier" else s.shortlist
        best, best_rate, found = None, -1.0, 0
        self.exhausted = len(xi) <= EVALUATIONS_PER_PICK * wanted  # every candidate is tried
        for c in self._rank(cand, time, st.world.centers[k])[: EVALUATIONS_PER_PICK * wanted]:
            x, v, e, length = int(cand[0][c]), int(cand[1][c]), int(cand[2][c]), float(cand[3][c])
            res = self._evaluate(pose, k, x, v, e, choice[x], float(L_in[x]), length,
                                 float(rest[c]) if last[c] else None)
            if res is None:
                continue
            found += 1
            if res["gain"] / time[c] > best_rate:
                best, best_rate = res, res["gain"] / time[c]
                best.update(
                    dwell_a=float(dwell_a[x]),
                    rho2_dep=float(rho2_dep[x]),
                    max_dwell=float(dw.max_dwell(rho2_dep[x], m)),
                    min_dwell=float(dw.min_dwell(rho2, m)),
                )
            if found >= wanted:
                break
        return best

    def _rank(self, cand, time: np.ndarray, here: np.ndarray) -> np.ndarray:
        """Candidates in the order the policy tries them (``time``: what each one costs)."""
        position, n = cand[1], len(self.st.viewpoints)
        sight = self.sight
        fresh = self.uncovered[sight.near_cells]
        if self.policy == "coverage":  # uncovered cells the viewpoint sees, per second
            seen = np.bincount(sight.near_owner, weights=fresh, minlength=n)
            return np.argsort(-(seen[position] / time), kind="stable")
        # frontier: viewpoints by the distance from the current region to the nearest uncovered
        # cell they see (the nearest frontier first), then the quickest excursion
        front = np.full(n, np.inf)
        dist = np.linalg.norm(sight.cells[sight.near_cells[fresh]] - here, axis=1)
        np.minimum.at(front, sight.near_owner[fresh], dist)
        return np.lexsort((time, front[position]))

    def _evaluate(self, pose, k, x, v, e, choice, L_in, L_out, rest):
        """The candidate's parts and what it newly sees; ``rest`` (s, or None): the step ends the
        tour, whose closing loiter in the region reached lasts ``rest`` and counts too."""
        st = self.st
        inside = self.visit_path(pose, k, x, choice)
        if inside is None:
            return None
        a = self.segment(st.exits[k, x], st.viewpoints[v], st.outside)
        b = self.segment(st.viewpoints[v], st.entries.reshape(-1, 3)[e], st.outside)
        m = int(st.region_of_entry(e))
        if a is None or b is None or not self.outside_ok(np.concatenate([a[0], b[0][1:]]), k, m):
            return None
        parts = [*inside, a, b]
        heading = self.heading + unwrapped_turn(parts)
        lo, hi = st.spec.heading_limits
        end = heading[-1]
        if heading.min() < lo or heading.max() > hi or not lo + LINGER_RAD <= end <= hi - LINGER_RAD:
            return None  # leave heading room for the loiter the tour may end on
        if self._linger(st.entries.reshape(-1, 3)[e], m, 0.0, float(end)) is None:
            return None  # the tour must be able to end in the region it arrives at
        cells = self.sight.footprint(parts)
        gain = int(self.uncovered[cells].sum())
        ending = None
        if rest is not None:
            ending = self._linger(st.entries.reshape(-1, 3)[e], m, st.spec.speed * rest, float(end), cells)
            gain += self._gain(ending, cells)
        return {
            "ending": ending,
            "parts": parts,
            "L_in": L_in,
            "L_out": L_out,
            "cells": cells,
            "gain": gain,
            "heading": heading[-1],
            "region": m,
            "entry": st.entries.reshape(-1, 3)[e],
            "viewpoint": st.viewpoints[v],
        }

    # ------------------------------------------------------------------ tour
    def run(self, start: np.ndarray, rho2: float) -> Plan:
        s = self.st.spec
        state = (start, s.start_region, 0.0, rho2)  # pose, region, arrival time, arrival rho^2
        self.heading = start_heading(s, float(start[2]))
        taken = []  # (state, heading, uncovered) before each step, and the step
        while (res := self.step(*state[:3], state[2], state[3])) is not None:
            taken.append(((state, self.heading, self.uncovered.copy()), res))
            state = self._advance(state, res)
        ending = self._linger(state[0], state[1], s.speed * (s.horizon - state[2]), self.heading,
                              np.zeros(0, int))
        if taken:  # choose the last excursion and the ending together
            (before, heading, uncovered), res = taken[-1]
            greedy = res["gain"] + self._gain(ending, res["cells"], uncovered)
            self.heading, self.uncovered = heading, uncovered.copy()
            alt = self.step(*before[:3], before[2], before[3], ending=True)
            if alt is not None and alt["gain"] > greedy:
                taken[-1] = ((before, heading, uncovered), alt)
                state, ending = self._advance(before, alt), alt["ending"]
            else:
                self._advance(before, res)
        if ending is None:  # only the start region can get here (every step checks its ending)
            raise PlanningError(f"no path keeps the vehicle inside region {state[1] + 1} to end the tour")
        plan = self._plan([r for _, r in taken], ending, start, rho2)
        plan.confined = not taken and self.exhausted
        return plan

    def _advance(self, state: tuple, res: dict) -> tuple:
        """Take step ``res`` from ``state``: mark what it sees, turn the heading; the next state."""
        self.uncovered[res["cells"]] = False
        self.heading = float(res["heading"])
        t_arr = state[2] + (res["L_in"] + res["L_out"]) / self.st.spec.speed
        rho2 = float(dw.arrival_rho_sq(res["rho2_dep"], res["L_out"] / self.st.spec.speed, self.model))
        return res["entry"], res["region"], t_arr, rho2

    def _plan(self, taken: list[dict], ending: list, start: np.ndarray, rho2: float) -> Plan:
        """The tour of the steps ``taken`` from ``start`` (arrival error ``rho2``) and the
        ``ending`` in the region the last step reaches."""
        s, m = self.st.spec, self.model
        pieces, steps = _Pieces(), []
        k, t_arr = s.start_region, 0.0
        for res in taken:
            for part in res["parts"]:
                pieces.add(*part)
            t_dep = t_arr + res["L_in"] / s.speed
            steps.append({"kind": "visit", "region": k, "t_arrival": t_arr, "t_departure": t_dep,
                          "dwell_s": res["dwell_a"], "rho_sq": rho2, "min_dwell_s": res["min_dwell"]})
            steps.append({"kind": "excursion", "from": k, "to": res["region"], "t_departure": t_dep,
                          "duration_s": res["L_out"] / s.speed, "rho_sq": res["rho2_dep"],
                          "max_dwell_s": res["max_dwell"], "viewpoint": [float(q) for q in res["viewpoint"]]})
            rho2 = float(dw.arrival_rho_sq(res["rho2_dep"], res["L_out"] / s.speed, m))
            t_arr, k = t_dep + res["L_out"] / s.speed, res["region"]
        for part in ending:
            pieces.add(*part)
        steps.append({"kind": "visit", "region": k, "t_arrival": t_arr, "t_departure": None,
                      "dwell_s": sum(L for _, L in ending) / s.speed, "rho_sq": rho2,
                      "min_dwell_s": float(dw.min_dwell(rho2, m))})
        plan = pieces.plan(steps)
        plan.poses[:, 2] = np.unwrap(plan.poses[:, 2]) + (start_heading(s, float(start[2])) - start[2])
        return plan

    def _gain(self, parts: list[tuple[np.ndarray, float]] | None, claimed: np.ndarray,
              uncovered: np.ndarray | None = None) -> int:
        """Cells the parts' footprint sees beyond the ``claimed`` ones that are ``uncovered``
        (default: the engine's)."""
        if parts is None:
            return 0
        cells = np.setdiff1d(self.sight.footprint(parts), claimed)
        return int((self.uncovered if uncovered is None else uncovered)[cells].sum())

    def _linger(
        self, pose: np.ndarray, k: int, length: float, heading: float, claimed: np.ndarray | None = None
    ) -> list[tuple[np.ndarray, float]] | None:
        """End the tour inside region k: join a loiter circle and circle for ``length`` metres,
        or for as long as the heading may still turn inside its limits (the tour then ends
        early: a vehicle at constant speed cannot reverse its sense of rotation inside a region
        narrower than two turning circles), or pass through an interior pose to an exit if that
        lasts longer. Without ``claimed``, the longest such ending (the first that lasts
        ``length``); with it, the ending whose footprint sees the most uncovered cells beyond
        the ``claimed`` ones, among the ``LINGER_CHOICES`` shortest joins of each sense."""
        st, R, (lo, hi) = self.st, self.st.spec.loiter_radius, self.st.spec.heading_limits
        lengths = st.inside.lengths(np.repeat(pose[None], len(st.loiter[k]), 0), st.loiter[k])
        options: list[tuple[list, float]] = []
        taken = {1: 0, -1: 0}
        for la in np.argsort(lengths, kind="stable"):
            sigma = int(st.loiter_sigma[la])
            if claimed is not None and taken[sigma] >= LINGER_CHOICES:
                continue
            join = self.segment(pose, st.loiter[k, la], st.inside)
            if join is None or not self.inside_ok(join[0], k):
                continue
            turned = heading + unwrapped_turn([join])
            room = (hi - turned[-1]) if sigma > 0 else (turned[-1] - lo)
            if turned.min() < lo or turned.max() > hi or room <= 0:
                continue
            sweep = min(max(length - join[1], 0.0), R * room) / R + st.spec.ds / R
            taken[sigma] += 1
            if not options or claimed is not None or join[1] + R * sweep > options[-1][1]:
                arc = _arc(st.world.centers[k], R, float(st.loiter_angle[la]), sweep, sigma, st.spec.ds)
                options.append(([join, (arc, R * sweep)], join[1] + R * sweep))
            if claimed is None and options[-1][1] >= length:
                break
        if max((L for _, L in options), default=0.0) < length:  # pass through an interior pose
            best_len = max((L for _, L in options), default=0.0)
            to_via = st.inside.lengths(np.repeat(pose[None], len(st.via[k]), 0), st.via[k])
            via = to_via[:, None] + st.via_exit[k]
            order = np.argsort(np.where(via >= length, via, 2 * length + 1e3 - via), axis=None, kind="stable")
            for w, x in zip(*np.unravel_index(order[:VIA_TRIES * st.nx], via.shape)):
                parts = self.visit_path(pose, k, int(x), (-2, int(w), 0))
                if parts is None or via[w, x] <= best_len:
                    continue
                turned = heading + unwrapped_turn(parts)
                if lo <= turned.min() and turned.max() <= hi:
                    options.append((parts, float(via[w, x])))
                    break
        if not options:
            return None
        if claimed is None:
            return max(options, key=lambda o: o[1])[0]
        gains = [self._gain(parts, claimed) for parts, _ in options]
        return options[max(range(len(options)), key=lambda i: (gains[i], options[i][1]))][0]


def unwrapped_turn(parts: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """Heading change along consecutive parts (poses, length), unwrapped, from 0 at the first pose."""
    yaw = np.concatenate([parts[0][0][:, 2]] + [p[1:, 2] for p, _ in parts[1:]])
    return np.unwrap(yaw) - yaw[0]


def start_pose(world: World, spec: Spec, sigma: int) -> np.ndarray:
    """The loiter pose at angle 0 of the start region circling in sense ``sigma`` (+1
    counter-clockwise, -1 clockwise); yaw in [-pi, pi]."""
    c = world.centers[spec.start_region]
    return np.array([c[0] + spec.loiter_radius, c[1], sigma * np.pi / 2])


def outward_sense(sensor: Sensor) -> int:
    """The loiter sense that keeps the sensor looking out of the region: clockwise for a
    footprint on the left of the heading, counter-clockwise otherwise (the disc)."""
    return -1 if sensor.side > 0 else 1


def start_heading(spec: Spec, yaw: float) -> float:
    """The unwrapped heading a tour starting at ``yaw`` begins with, ``yaw`` modulo 2 pi: the
    heading is bounded (``spec.heading_limits``), so it sets how far the tour may turn either way.
    A footprint to one side sees most while loitering in the sense that keeps it looking out of
    the regions (:func:`outward_sense`): the start leaves the most room for turning that way and
    ``LINGER_RAD`` the other way. A symmetric footprint (the disc) starts in the middle."""
    lo, hi = spec.heading_limits
    if spec.sensor.side == 0:
        return float(yaw + TWO_PI * np.round((0.5 * (lo + hi) - yaw) / TWO_PI))
    k = np.arange(np.ceil((lo + LINGER_RAD - yaw) / TWO_PI), np.floor((hi - LINGER_RAD - yaw) / TWO_PI) + 1)
    options = yaw + TWO_PI * k
    return float(options.max() if outward_sense(spec.sensor) < 0 else options.min())


def plan_dwell_aware(st: Stations, model: dw.SwitchModel, policy: str, margin_s: float | None = None) -> Plan:
    """A dwell-aware tour from the start region filling the time budget ``st.spec.horizon``
    (``margin_s`` replaces the spec's time margin: the stations do not depend on it)."""
    if margin_s is not None:
        st = copy.copy(st)
        st.spec = dataclasses.replace(st.spec, margin_s=margin_s)
    start = start_pose(st.world, st.spec, outward_sense(st.spec.sensor))
    rho2 = dw.initial_rho_sq(np.asarray(st.spec.initial_error), float(start[2]), model)
    return _Engine(st, model, policy).run(start, rho2)


def plan_lawnmower(world: World, spec: Spec, dub: DubinsPlanner) -> Plan:
    """Boustrophedon lanes along x, one sensor swath apart, over the free area, from the
    start region's loiter pose; blind to the feedback regions and the dwell-time conditions.
    Lanes cut by obstacles are joined by RRT* detours. Cut at the time budget. ``dub``:
    the excursion motions (the sweep is mostly without feedback)."""
    free_geom = world.free(spec.margin + spec.ds)
    x0, y0, x1, y1 = free_geom.bounds
    spacing = spec.sensor.swath
    lanes = y0 + spacing / 2 + spacing * np.arange(max(int((y1 - y0) // spacing), 1))
    waypoints = []
    for i, y in enumerate(lanes):
        span = free_geom.intersection(_hline(x0 - 1, x1 + 1, y))
        if span.is_empty:
            continue
        xa, _, xb, _ = span.bounds
        xa, xb = xa + spec.rho_u, xb - spec.rho_u  # room for the U-turns
        ends = [(xa, y, 0.0), (xb, y, 0.0)] if i % 2 == 0 else [(xb, y, np.pi), (xa, y, np.pi)]
        waypoints.extend(ends)
    pieces = _Pieces()
    # counter-clockwise: the first lanes leave northwards (a southward start has no room to turn)
    pose, budget = start_pose(world, spec, 1), spec.speed * spec.horizon
    for wp in waypoints:
        wp = np.asarray(wp)
        seg = dub.sample(pose, wp, spec.ds)
        if not dub.valid(seg[0]):
            seg = dub.detour(pose, wp, spec.ds)
            if seg is None:
                continue
        pieces.add(*seg)
        pose = wp
        if sum(pieces.lengths) >= budget:
            break
    plan = pieces.plan([{"kind": "lawnmower", "lanes": len(lanes)}])
    if plan.s[-1] < budget:
        raise PlanningError("the lawnmower sweep ends before the time budget (area too small for it)")
    return plan


def _hline(xa: float, xb: float, y: float):
    from shapely.geometry import LineString

    return LineString([(xa, y), (xb, y)])
