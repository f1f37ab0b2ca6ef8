"""The chapter-3 exploration reference (Remark 3.1, (3-6)-(3-9)): a closed tour through the
feedback regions at constant speed with smooth raised-cosine turns (Assumption 3.5), its
corner points, its schedule, and phi of Definition 3.1 along a path.

Apart from the closed loop (:mod:`pipeline.sim.nonholonomic`) because the landmark dataset
renders frames along this tour too: a change to the controller or the predictor leaves
the dataset and the localizers trained on it valid.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Arr = np.ndarray

def region_membership(x: Arr, y: Arr, centers: np.ndarray, radius: float) -> tuple[Arr, Arr]:
    """phi (Definition 3.1): True where (x, y) lies in a feedback disc F_j; and the index of
    the nearest centre."""
    d2 = (np.asarray(x)[..., None] - centers[:, 0]) ** 2 + (np.asarray(y)[..., None] - centers[:, 1]) ** 2
    return d2.min(axis=-1) <= radius ** 2, d2.argmin(axis=-1)


def _turn_curve(dpsi: float, T: float, speed: float, n: int = 4001) -> tuple[np.ndarray, np.ndarray]:
    """Local path of a turn (start at origin heading 0): positions (n, 2) and headings (n,)."""
    tau = np.linspace(0.0, T, n)
    psi = dpsi / T * (tau - T / (2 * np.pi) * np.sin(2 * np.pi * tau / T))
    vel = speed * np.stack([np.cos(psi), np.sin(psi)], axis=1)
    steps = (vel[1:] + vel[:-1]) / 2 * np.diff(tau)[:, None]
    pos = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    return pos, psi


@dataclass(frozen=True)
class Reference:
    """The desired trajectory on a uniform grid ``t`` (step ``h``): q_d (M, 3), v_d (M, 2),
    v_d' (M, 2)."""

    t: np.ndarray
    q_d: np.ndarray
    v_d: np.ndarray
    dv_d: np.ndarray
    h: float


def _edge_turns(wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Headings of the closed tour's edges (edge k: wp_k -> wp_k+1) and the turn at each waypoint."""
    edges = np.roll(wp, -1, axis=0) - wp
    heading = np.arctan2(edges[:, 1], edges[:, 0])
    return heading, np.angle(np.exp(1j * (heading - np.roll(heading, 1))))


def turn_duration(dpsi: float, omega_peak: float, alpha_peak: float = np.inf) -> float:
    """Length of the raised-cosine turn by ``dpsi``: the shortest whose peak rate
    ``2|dpsi|/T`` and peak angular acceleration ``2 pi |dpsi|/T^2`` stay within
    ``omega_peak`` and ``alpha_peak`` (Assumption 3.5: bounded v_d and v_d')."""
    return max(2 * abs(dpsi) / omega_peak, float(np.sqrt(2 * np.pi * abs(dpsi) / alpha_peak)))


def _corner_turn(dpsi: float, speed: float, omega_peak: float, alpha_peak: float, n: int = 4001
                 ) -> tuple[np.ndarray, np.ndarray, float]:
    """The raised-cosine turn by ``dpsi`` at a corner, in the corner's frame (corner at the
    origin, incoming edge along +x): path points (n, 2), headings (n,) and the setback
    (distance from the corner to where the turn starts and ends; the turn is symmetric
    about the corner's bisector)."""
    if abs(np.sin(dpsi)) < 1e-9:
        raise ValueError("the tour reverses at a waypoint (a U-turn): choose another order")
    pos, psi = _turn_curve(dpsi, turn_duration(dpsi, omega_peak, alpha_peak), speed, n)
    setback = pos[-1, 1] / np.sin(dpsi)
    return pos - [setback, 0.0], psi, setback


def _corner_offset(dpsi: float, speed: float, omega_peak: float, alpha_peak: float, pass_offset_m: float
                   ) -> float:
    """Where a landmark must sit, on the left normal n of the apex heading (corner frame of
    :func:`_corner_turn`), for the path near the corner to pass it at closest distance
    ``pass_offset_m``: the ``b`` of the point ``b n``.

    A path point c is within the offset of ``b n`` for ``b`` in ``c.n +- sqrt(p^2 - perp^2)``;
    the largest upper end over the turn's points and the two straight edges is where the
    closest approach is exactly the offset (every point is then at least that far).
    """
    n = np.array([-np.sin(dpsi / 2), np.cos(dpsi / 2)])
    p2 = pass_offset_m ** 2
    roots = []
    setback = 0.0
    if abs(dpsi) >= 1e-12:
        curve, _, setback = _corner_turn(dpsi, speed, omega_peak, alpha_peak, n=1001)  # ~1e-6 m
        along = curve @ n
        perp2 = (curve ** 2).sum(axis=1) - along ** 2
        near = perp2 < p2
        roots.append(float((along[near] + np.sqrt(p2 - perp2[near])).max(initial=-np.inf)))
    # the incoming edge (y = 0, x <= -setback) and, by symmetry, the outgoing one
    b_edge = pass_offset_m / n[1]
    if b_edge * n[0] <= -setback + 1e-12:
        roots.append(b_edge)
    return max(roots)


def tour_waypoints(landmarks: np.ndarray, order: Sequence[int], pass_offset_m: float, speed: float,
                   omega_peak: float, alpha_peak: float = np.inf, tol: float = 1e-10, max_iter: int = 200
                   ) -> np.ndarray:
    """Corner points (K, 2) of the closed tour (Remark 3.1) visiting ``landmarks[order]``
    so that it passes each landmark at closest distance ``pass_offset_m`` with the
    landmark on its left (the side the camera looks, mount yaw +90 deg, Section 3.4).

    Each corner lies on the line through its landmark along the left normal of the turn's
    apex (the turn's bisector), at the distance :func:`_corner_offset` where the path's
    closest approach (turn curve and adjacent edges of :func:`tour_schedule`) equals the
    offset. A corner's turn depends on its neighbours, so the corners are found by
    fixed-point iteration. ``pass_offset_m = 0`` gives the landmarks themselves (the
    tour then cuts each corner on its inside, leaving a left turn's landmark on its right).
    """
    centres = np.asarray(landmarks, dtype=float)[list(order)]
    if pass_offset_m == 0:
        return centres
    wp = centres.copy()
    for _ in range(max_iter):
        heading, dpsi = _edge_turns(wp)
        new = np.empty_like(wp)
        for k, turn in enumerate(dpsi):
            b = _corner_offset(turn, speed, omega_peak, alpha_peak, pass_offset_m)
            ang = heading[k - 1] + turn / 2  # apex heading in the world frame
            new[k] = centres[k] - b * np.array([-np.sin(ang), np.cos(ang)])
        moved = float(np.abs(new - wp).max())
        wp = new
        if moved < tol:
            return wp
    raise ValueError(f"tour corners did not converge for pass_offset_m = {pass_offset_m}")


def tour_schedule(waypoints: np.ndarray, speed: float, omega_peak: float, alpha_peak: float = np.inf
                  ) -> tuple[list[tuple[float, float, float]], np.ndarray, float]:
    """A closed tour through ``waypoints`` (K, 2) at constant speed, straight along each
    edge and turning smoothly about each waypoint; it starts at the apex of the turn at
    waypoint 0 (inside its feedback region, Assumption 3.3).

    Returns the lap's segments ``[(duration, dpsi, T)]`` (dpsi = 0: straight; T: the
    length of the whole turn the segment belongs to), the start pose q_d(t_0) and the lap
    duration.
    """
    wp = np.asarray(waypoints, dtype=float)
    K = len(wp)
    heading, dpsi = _edge_turns(wp)
    T, setback, curves = np.zeros(K), np.zeros(K), []
    for k in range(K):
        if abs(dpsi[k]) < 1e-12:
            curves.append(None)
            continue
        try:
            curve, psi, setback[k] = _corner_turn(dpsi[k], speed, omega_peak, alpha_peak)
        except ValueError:
            raise ValueError(f"waypoint {k} reverses the tour (a U-turn): choose another order") from None
        T[k] = turn_duration(dpsi[k], omega_peak, alpha_peak)
        curves.append((curve, psi))
    straight = np.linalg.norm(np.roll(wp, -1, axis=0) - wp, axis=1) - setback - np.roll(setback, -1)
    if np.any(straight < 0):
        raise ValueError("turns too wide for the waypoint spacing: raise omega_peak or lower speed")
    segs: list[tuple[float, float, float]] = []
    if T[0] > 0:
        segs.append((T[0] / 2, dpsi[0], T[0]))
    for k in range(K):
        segs.append((straight[k] / speed, 0.0, 0.0))
        nxt = (k + 1) % K
        if T[nxt] > 0:
            segs.append((T[nxt] / 2 if nxt == 0 else T[nxt], dpsi[nxt], T[nxt]))
    # start pose: apex of the turn at waypoint 0
    h_in = heading[-1]
    if curves[0] is None:
        start = np.array([wp[0, 0], wp[0, 1], heading[0]])
    else:
        curve, psi = curves[0]
        mid = len(psi) // 2
        rot = np.array([[np.cos(h_in), -np.sin(h_in)], [np.sin(h_in), np.cos(h_in)]])
        xy = wp[0] + rot @ curve[mid]
        start = np.array([xy[0], xy[1], h_in + psi[mid]])
    lap = float(sum(seg[0] for seg in segs))
    return segs, start, lap


def _turn_angle(tau: np.ndarray, dpsi: float, T: float) -> np.ndarray:
    """Heading gained ``tau`` s into a raised-cosine turn of ``dpsi`` rad over ``T`` s."""
    return dpsi / T * (tau - T / (2 * np.pi) * np.sin(2 * np.pi * tau / T))


def _turn_profile(t: np.ndarray, segs: list[tuple[float, float, float]], lap: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading gained since t_0, v_d2 and its derivative at times ``t`` (the schedule repeats).

    A turn by dpsi over T s (:func:`turn_duration`) has rate ``(dpsi/T)(1 - cos(2 pi tau/T))``
    (C^1). The first segment is the second half of waypoint 0's turn, the last its first half.
    """
    n_lap, tl = np.divmod(t, lap)
    psi = n_lap * sum(seg[1] for seg in segs[1:])  # the two halves of turn 0 make one turn
    w, dw = np.zeros_like(t), np.zeros_like(t)
    start, gained = 0.0, 0.0
    for i, (dur, dpsi, T) in enumerate(segs):
        sel = (tl >= start) & (tl < start + dur)
        if dpsi != 0.0:
            offset = T / 2 if i == 0 else 0.0
            tau = tl - start + offset
            w = np.where(sel, dpsi / T * (1 - np.cos(2 * np.pi * tau / T)), w)
            dw = np.where(sel, dpsi / T * 2 * np.pi / T * np.sin(2 * np.pi * tau / T), dw)
            part = _turn_angle(tau, dpsi, T) - _turn_angle(offset, dpsi, T)
            psi = psi + np.where(sel, gained + part, 0.0)
            gained += _turn_angle(dur + offset, dpsi, T) - _turn_angle(offset, dpsi, T)
        else:
            psi = psi + np.where(sel, gained, 0.0)
        start += dur
    return psi, w, dw


def exploration_reference(waypoints: np.ndarray, speed: float, omega_peak: float, laps: float,
                          h: float, alpha_peak: float = np.inf) -> Reference:
    """(3-6)-(3-9): q_d' = S(q_d) v_d with v_d = [speed, smooth turn rate] for ``laps``
    tours (Remark 3.1, Assumption 3.5), on a grid of step ``h``.

    The heading is integrated in closed form; the position by Simpson's rule on the
    exact headings at the grid and mid points (what RK4 does for this system).
    """
    segs, start, lap = tour_schedule(waypoints, speed, omega_peak, alpha_peak)
    n = int(round(laps * lap / h))
    t = np.arange(n + 1) * h
    psi, w, dw = _turn_profile(t, segs, lap)
    psi_mid = _turn_profile(t[:-1] + h / 2, segs, lap)[0]
    th, th_mid = start[2] + psi, start[2] + psi_mid

    def simpson(f, f_mid):
        return np.concatenate([[0.0], np.cumsum(h / 6 * (f[:-1] + 4 * f_mid + f[1:]))])

    q = np.stack([start[0] + speed * simpson(np.cos(th), np.cos(th_mid)),
                  start[1] + speed * simpson(np.sin(th), np.sin(th_mid)), th], axis=1)
    v = np.stack([np.full(n + 1, speed), w], axis=1)
    return Reference(t=t, q_d=q, v_d=v, dv_d=np.stack([np.zeros(n + 1), dw], axis=1), h=h)


def tour_reference(landmarks: np.ndarray, *, order: Sequence[int], pass_offset_m: float, speed: float,
                   omega_peak: float, alpha_peak: float, laps: float, h: float) -> Reference:
    """The exploration tour of Remark 3.1 from its parameters (the fields of the
    ``nonholonomic.reference`` config node): :func:`tour_waypoints`, then
    :func:`exploration_reference` on a grid of step ``h``."""
    wp = tour_waypoints(landmarks, order, pass_offset_m, speed, omega_peak, alpha_peak)
    return exploration_reference(wp, speed, omega_peak, laps, h, alpha_peak)


def tour_intervals(landmarks: np.ndarray, order: Sequence[int], pass_offset_m: float, speed: float,
                   omega_peak: float, alpha_peak: float, laps: float, radius: float, h: float = 0.01
                   ) -> tuple[float, float]:
    """The tour's horizon and the shortest stretch its desired path q_d spends inside or
    outside the feedback discs (phi of Definition 3.1 along q_d), from one lap sampled at
    ``h`` (the stretch cut by the horizon is left out). Raises ValueError for a tour that
    cannot be built (a U-turn, turns too wide for the spacing)."""
    centres = np.asarray(landmarks, dtype=float)
    wp = tour_waypoints(centres, order, pass_offset_m, speed, omega_peak, alpha_peak)
    lap = tour_schedule(wp, speed, omega_peak, alpha_peak)[2]
    ref = exploration_reference(wp, speed, omega_peak, min(laps, 1.0), h, alpha_peak)
    inside, _ = region_membership(ref.q_d[:, 0], ref.q_d[:, 1], centres, radius)
    edges = np.flatnonzero(np.diff(inside.astype(np.int8))) + 1
    closed = np.diff(np.concatenate([[0], edges])) * h
    return laps * lap, float(closed.min()) if closed.size else laps * lap
