"""Chapter-3 controller (Section 3.2), predictor (3-11) with a continuous projection,
reset map psi (3.2.3), the exploration reference (3-6)-(3-9) and the batched switched
closed loop.

Signals are passed as components so every function works on any array shape (a batch
of Monte Carlo draws is a leading axis) without stacking: the error coordinates
``(x_e, y_e, theta_e)`` are ``q - q_d`` (3-10) while phi = a and ``q^ - q_d`` (3-14)
while phi = u; ``(c, s)`` are cos/sin of the heading the transform uses (theta or
theta^); ``(w, z_1, z_2)`` are the transformed errors (3-16)/(3-17).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.sim import bounds_ch3 as bnd

Arr = np.ndarray


def to_auxiliary(xe: Arr, ye: Arr, te: Arr, c: Arr, s: Arr) -> tuple[Arr, Arr, Arr]:
    """(3-16)/(3-17): ``w = -theta_e z_2 + 2(s x_e - c y_e)``, ``z_1 = theta_e``,
    ``z_2 = c x_e + s y_e``."""
    z2 = c * xe + s * ye
    return -te * z2 + 2 * (s * xe - c * ye), te, z2


def from_auxiliary(w: Arr, z1: Arr, z2: Arr, c: Arr, s: Arr) -> tuple[Arr, Arr, Arr]:
    """(3-61)/(3-70): the inverse of :func:`to_auxiliary` (theta_e = z_1)."""
    return (0.5 * s * w + 0.5 * (z1 * s + 2 * c) * z2,
            -0.5 * c * w - 0.5 * (z1 * c - 2 * s) * z2, z1)


def f_term(z1: Arr, z2: Arr, vd1: Arr, vd2: Arr) -> Arr:
    """(3-21)/(3-22): ``f = 2 (v_d2 z_2 - v_d1 sin z_1)``."""
    return 2 * (vd2 * z2 - vd1 * np.sin(z1))


def chi_terms(d1: Arr, d2: Arr, d3: Arr, c: Arr, s: Arr, w: Arr, z1: Arr, z2: Arr
              ) -> tuple[Arr, Arr, Arr]:
    """(3-23)/(3-24): the disturbance terms ``chi_1`` and ``chi_2 = (chi_21, chi_22)`` of (3-18)."""
    along = d1 * c + d2 * s
    chi1 = 2 * (d1 * s - d2 * c) + d3 * (z2 + z1 / 2 * (w + z1 * z2)) - z1 * along
    return chi1, np.broadcast_to(d3, np.shape(chi1)), along - d3 / 2 * (w + z1 * z2)


def auxiliary_input(v1: Arr, v2: Arr, xe: Arr, ye: Arr, te: Arr, c: Arr, s: Arr, vd1: Arr, vd2: Arr
                    ) -> tuple[Arr, Arr]:
    """(3-25)/(3-26): ``u = T^{-1} v - (v_d2, v_d1 cos theta_e)`` with T of (3-27)/(3-28)."""
    m = xe * s - ye * c
    return v2 - vd2, v1 - m * v2 - vd1 * np.cos(te)


def kappa(w_abs: Arr, z_sum: Arr, dbar3: float, dbar4: float) -> tuple[Arr, Arr]:
    """(3-48)/(3-49) taken with equality: upper bounds on ``|chi_1|``, ``||chi_2||`` (3-50).

    ``z_sum = ||z_de|| + ||z~_e||`` bounds ``||z_e||``.
    """
    half_w, z_sq = dbar3 / 2 * w_abs, z_sum * z_sum
    k1 = 2 * dbar4 + (dbar3 + dbar4 + half_w + dbar3 / 2 * z_sq) * z_sum
    k2 = np.sqrt(dbar3 ** 2 + (dbar4 + dbar3 / 2 * z_sq + half_w) ** 2)
    return k1, k2


def delta_profile(tau: Arr, alpha: float | Arr, rate: float | Arr, eps: float | Arr) -> tuple[Arr, Arr]:
    """(3-44)/(3-45): ``delta_d = alpha exp(-rate tau) + eps`` and its time derivative."""
    ex = alpha * np.exp(-rate * tau)
    return ex + eps, -rate * ex


def reinit_zd(z1: Arr, z2: Arr, delta: Arr) -> tuple[Arr, Arr]:
    """(3-40): z_d at a switch, of norm delta_d and aligned with z (so ``||z~||`` is
    smallest); ``(delta, 0)`` where z = 0."""
    n = np.hypot(z1, z2)
    safe = np.where(n > 0, n, 1.0)
    return delta * np.where(n > 0, z1 / safe, 1.0), delta * np.where(n > 0, z2 / safe, 0.0)


def dixon_control(w: Arr, z1: Arr, z2: Arr, xe: Arr, ye: Arr, c: Arr, s: Arr, zd1: Arr, zd2: Arr,
                  delta: Arr, ddelta: Arr, k1: Arr, k2: Arr, vd1: Arr, vd2: Arr
                  ) -> tuple[Arr, Arr, Arr, Arr]:
    """The implementable input ``(v_1, v_2)`` (3-30)/(3-31) and ``z_d'`` (3-38)/(3-39).

    With ``a = (k_1 w + f)/delta_d^2``: Omega_1 (3-42)/(3-43) ``= k_2 + delta_d'/delta_d + w a``,
    ``u_a = a J z_d + Omega_1 z_d`` (3-36)/(3-37), ``u = u_a - k_2 z`` (3-34)/(3-35),
    ``z_d' = (delta_d'/delta_d) z_d + (a + w Omega_1) J z_d`` (3-38)/(3-39), J of (3-20).
    """
    a = (k1 * w + f_term(z1, z2, vd1, vd2)) / (delta * delta)
    rate = ddelta / delta
    omega = k2 + rate + w * a
    u1 = omega * zd1 - a * zd2 - k2 * z1
    u2 = omega * zd2 + a * zd1 - k2 * z2
    rot = a + w * omega
    m = xe * s - ye * c
    v1 = m * (u1 + vd2) + u2 + vd1 * np.cos(z1)
    return v1, u1 + vd2, rate * zd1 - rot * zd2, rate * zd2 + rot * zd1


def project(qh: Arr, tau: Arr, lo: Arr, hi: Arr, layer: float) -> tuple[Arr, Arr]:
    """Continuous projection (3-11) of the velocity ``tau`` at ``q^`` (elementwise,
    Pomet-Praly type) onto the box ``[lo, hi]`` widened by ``layer``.

    Inside the box ``tau`` passes unchanged; in the boundary layer the outward component
    is scaled by ``1 - p``, ``p`` rising linearly from 0 to 1, so q^ never leaves the
    widened box and the map is continuous in (q^, tau). For q in the box the estimation
    error then obeys ``e~_i (tau_i - proj_i) <= 0``, which keeps (3-76) valid.
    Returns the projected velocity and ``p`` where it acted (0 elsewhere).
    """
    over = np.maximum(qh - hi, lo - qh)
    if over.max() <= 0:
        return tau, np.zeros_like(tau)
    p = np.clip(over / layer, 0.0, 1.0)
    outward = np.where(qh > hi, tau > 0, tau < 0) & (p > 0)
    p = np.where(outward, p, 0.0)
    return tau * (1.0 - p), p


@dataclass(frozen=True)
class ProjectionBox:
    """The known bounded set of the predictor (3-11): ``lo <= q^ <= hi`` widened by ``layer``."""

    lo: np.ndarray
    hi: np.ndarray
    layer: float

    def contains(self, q: Arr) -> Arr:
        """Whether poses q (3, ...) lie in the box (where (3-76) holds under projection)."""
        shape = (3,) + (1,) * (np.ndim(q) - 1)
        return np.all((q >= self.lo.reshape(shape)) & (q <= self.hi.reshape(shape)), axis=0)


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
        curve, _, setback = _corner_turn(dpsi, speed, omega_peak, alpha_peak)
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


@dataclass(frozen=True)
class ControllerParams:
    """Gains of Section 3.2: k_s, k_n2 (3-46)/(3-47); constant k_1e^, k_2e^ while phi = u;
    alpha_0, alpha_1, eps_1 (3-44); alpha_2, alpha_3, eps_2 (3-45); d-bar_3, d-bar_4 (3-48)/(3-49)."""

    k_s: float
    k_n2: float
    k1_hat: float
    k2_hat: float
    alpha0: float
    alpha1: float
    eps1: float
    alpha2: float
    alpha3: float
    eps2: float
    dbar3: float
    dbar4: float


@dataclass(frozen=True)
class Plant:
    """The world the loop runs in: feedback discs F_j (Assumption 3.2) and the predictor's
    projection set."""

    centers: np.ndarray
    radius: float
    box: ProjectionBox


@dataclass(frozen=True)
class Mode:
    """Per-draw parameters of the active subsystem (fixed between switches): delta_d's
    (alpha, rate, eps) of (3-44)/(3-45) and the gains ``k_i = base_i + gain kappa_i^2``
    ((3-46)/(3-47) while phi = a, the constants k_ie^ while phi = u)."""

    fb: Arr
    alpha: Arr
    rate: Arr
    eps: Arr
    k1: Arr
    k2: Arr
    gain: Arr
    all_fb: bool
    all_u: bool

    @classmethod
    def of(cls, fb: Arr, cp: ControllerParams) -> Mode:
        return cls(fb=fb, alpha=np.where(fb, cp.alpha0, cp.alpha2), rate=np.where(fb, cp.alpha1, cp.alpha3),
                   eps=np.where(fb, cp.eps1, cp.eps2), k1=np.where(fb, cp.k_s, cp.k1_hat),
                   k2=np.where(fb, cp.k_s, cp.k2_hat), gain=np.where(fb, 2 * cp.k_n2, 0.0),
                   all_fb=bool(np.all(fb)), all_u=not np.any(fb))

    def first(self) -> Mode:
        """Draw 0's parameters as Python scalars (numpy scalar arithmetic is several times
        cheaper than on 1-element arrays, which is what a single run is made of)."""
        return Mode(fb=bool(self.fb[0]), alpha=float(self.alpha[0]), rate=float(self.rate[0]),
                    eps=float(self.eps[0]), k1=float(self.k1[0]), k2=float(self.k2[0]),
                    gain=float(self.gain[0]), all_fb=self.all_fb, all_u=self.all_u)


def switched_rhs(x: Arr, q_d: Arr, v_d: Arr, d: Arr, mode: Mode, tau: Arr, cp: ControllerParams,
                 box: ProjectionBox) -> tuple[Arr, Arr, Arr, Arr]:
    """Right-hand side of the switched loop; ``x`` (8, N) = [q, q^, z_d] component-major.

    The controller always acts on q^ (3-29): the reset map psi makes ``q^ = q`` at each
    arrival and q^ moves with q while phi = a, so there ``e^ = e``; while phi = u, q^
    follows the predictor (3-11). ``tau`` is the time since the last switch (it sets
    delta_d). Returns (x', v_1, v_2, largest projection weight per draw).
    """
    thh = x[5]
    xe, ye, te = x[3] - q_d[0], x[4] - q_d[1], thh - q_d[2]
    c, s = np.cos(thh), np.sin(thh)
    w, z1, z2 = to_auxiliary(xe, ye, te, c, s)
    delta, ddelta = delta_profile(tau, mode.alpha, mode.rate, mode.eps)
    zd1, zd2 = x[6], x[7]
    if mode.all_u:  # constant gains k_ie^ (3-35)
        k1, k2 = mode.k1, mode.k2
    else:  # (3-46)/(3-47) with the bounding functions (3-48)/(3-49)
        kap1, kap2 = kappa(np.abs(w), np.hypot(zd1, zd2) + np.hypot(zd1 - z1, zd2 - z2), cp.dbar3, cp.dbar4)
        k1, k2 = mode.k1 + mode.gain * kap1 * kap1, mode.k2 + mode.gain * kap2 * kap2
    v1, v2, dzd1, dzd2 = dixon_control(w, z1, z2, xe, ye, c, s, zd1, zd2, delta, ddelta, k1, k2,
                                       v_d[0], v_d[1])
    out = np.empty_like(x)
    cq, sq = (c, s) if mode.all_fb else (np.cos(x[2]), np.sin(x[2]))  # theta^ = theta while phi = a
    out[0] = v1 * cq + d[0]  # (3-1)
    out[1] = v1 * sq + d[1]
    out[2] = v2 + d[2]
    out[6], out[7] = dzd1, dzd2
    if mode.all_fb:
        out[3:6] = out[0:3]
        return out, v1, v2, np.zeros_like(v1)
    shape = (3,) + (1,) * (x.ndim - 1)
    proj, p = project(x[3:6], np.stack([v1 * c, v1 * s, v2]), box.lo.reshape(shape), box.hi.reshape(shape),
                      box.layer)
    out[3:6] = np.where(mode.fb, out[0:3], proj)
    return out, v1, v2, p.max(axis=0)


EVENT_FIELDS = ("draw", "step", "t", "arrival", "region", "rho_sq", "e_norm", "bound", "certifiable")
WORST_FIELDS = ("rho_3_59", "rhohat_3_68", "e_3_54", "ehat_3_63", "etilde_3_76", "e_3_77")


@dataclass
class LoopResult:
    """Output of :func:`simulate`.

    ``events`` maps each of :data:`EVENT_FIELDS` to an array with one entry per switch
    (arrival: phi becomes a, carrying its (3-78) bound; departure: phi becomes u,
    carrying its (3-72) bound; ``rho_sq`` is ||rho||^2 at the switch). ``worst`` maps each
    of :data:`WORST_FIELDS` to the per-draw max over the run of observed/bound (0 where
    the bound never applied). ``stats`` holds per-draw extremes for the audit; ``trace``
    the recorded draw's signals at every step (T = steps + 1 rows).
    """

    t: Arr
    events: dict[str, Arr]
    worst: dict[str, Arr]
    stats: dict[str, Arr]
    trace: dict[str, Arr] = field(default_factory=dict)


def _chunk_statistics(xs: Arr, q_d: Arr, fb: Arr, tau: Arr, rho_sq: Arr, v1: Arr, cp: ControllerParams,
                      bp: bnd.BoundParams, box: ProjectionBox) -> tuple[dict[str, Arr], dict[str, Arr]]:
    """Bounds and audit signals for a block of steps at once (arrays are (steps, ..., N)).

    ``xs`` (n, 8, N) are the states at the step starts, ``q_d`` (n, 3) the reference there.
    Returns per-step signals (norms, bounds, delta_d, ||z_d||) and the ratios observed/bound
    (0 where a bound does not apply).
    """
    qd = q_d[:, :, None]
    e_n = np.sqrt(((xs[:, 0:3] - qd) ** 2).sum(axis=1))
    eh_n = np.sqrt(((xs[:, 3:6] - qd) ** 2).sum(axis=1))
    et_n = np.sqrt(((xs[:, 0:3] - xs[:, 3:6]) ** 2).sum(axis=1))
    w, z1, z2 = to_auxiliary(*(xs[:, 3:6] - qd).transpose(1, 0, 2), np.cos(xs[:, 5]), np.sin(xs[:, 5]))
    rho = np.sqrt(w ** 2 + (xs[:, 6] - z1) ** 2 + (xs[:, 7] - z2) ** 2)  # (3-58)/(3-67), on q^
    b_rho = np.where(fb, bnd.rho_bound(rho_sq, tau, bp), bnd.rho_hat_bound(rho_sq, tau, bp))
    b_e = bnd.error_bound_a(rho_sq, tau, bp)
    b_eh = bnd.error_bound_u(rho_sq, tau, bp)
    b_et = bnd.estimation_bound(tau, bp)
    u = ~fb
    ratios = {}
    moved = tau > 0  # at the switch instant (3-59), (3-68) hold with equality
    for name, obs, b, on in (("rho_3_59", rho, b_rho, fb & moved), ("rhohat_3_68", rho, b_rho, u & moved),
                             ("e_3_54", e_n, b_e, fb), ("ehat_3_63", eh_n, b_eh, u),
                             ("etilde_3_76", et_n, b_et, u & moved), ("e_3_77", e_n, b_eh + b_et, u)):
        ratios[name] = np.where(on, obs / np.where(on, b, 1.0), 0.0)
    delta = delta_profile(tau, np.where(fb, cp.alpha0, cp.alpha2), np.where(fb, cp.alpha1, cp.alpha3),
                          np.where(fb, cp.eps1, cp.eps2))[0]
    signals = {"zd_norm": np.hypot(xs[:, 6], xs[:, 7]), "delta": delta, "rho": rho, "bound_rho": b_rho,
               "bound_e": np.where(fb, b_e, np.nan),
               "bound_ehat": np.where(u, b_eh, np.nan), "bound_etilde": np.where(u, b_et, np.nan),
               "outside": ~box.contains(np.moveaxis(xs[:, 0:3], 1, 0)), "v1_u": np.where(u, np.abs(v1), 0.0)}
    return signals, ratios


def simulate(ref: Reference, q0: Arr, cp: ControllerParams, bp: bnd.BoundParams, plant: Plant,
             disturbance: Callable[[Arr], Arr], record: int | None = 0, chunk: int = 250,
             progress: Callable = lambda it: it) -> LoopResult:
    """Run the switched closed loop (3-1), (3-29), (3-11), psi for a batch of draws.

    ``q0`` is (N, 3); ``disturbance(t)`` maps times (C,) to d (N, C, 3). Fixed-step RK4
    with ``dt = 2 ref.h`` (the reference grid holds the RK stage times). phi is sampled
    at the start of each step and held over it, so switch times lie on the grid. The
    bounds (3-54), (3-63), (3-76) and (3-77) = (3-63) + (3-76) are evaluated at every step
    start from the composite errors stored at the last switch (in blocks of ``chunk``
    steps, which also sets how much disturbance is drawn at once).
    """
    q0 = np.asarray(q0, dtype=float)
    N, dt = len(q0), 2 * ref.h
    steps = (len(ref.t) - 1) // 2
    T = steps + 1
    x = np.concatenate([q0.T, q0.T, np.zeros((2, N))])
    qd, vd = ref.q_d.T.copy(), ref.v_d.T.copy()
    fb = np.zeros(N, dtype=bool)
    mode = Mode.of(fb, cp)
    mode_1 = mode.first()
    t_sw, rho_sq = np.zeros(N), np.zeros(N)
    worst = {n: np.zeros(N) for n in WORST_FIELDS}
    stats = {"v1_max_u": np.zeros(N), "proj_max": np.zeros(N), "outside_box_steps": np.zeros(N, dtype=int),
             "zd_norm_dev": np.zeros(N)}
    events: dict[str, list[Arr]] = {f: [] for f in EVENT_FIELDS}
    trace = ({"q": np.empty((T, 3)), "q_hat": np.empty((T, 3)), "phi": np.empty(T, dtype=bool),
              "v": np.empty((T, 2)), "zd_norm": np.empty(T), "delta": np.empty(T), "bound_e": np.empty(T),
              "bound_ehat": np.empty(T), "bound_etilde": np.empty(T), "rho": np.empty(T),
              "bound_rho": np.empty(T)} if record is not None else {})
    buf_x, buf_v = np.empty((chunk, 8, N)), np.empty((chunk, 2, N))
    buf_tau, buf_rho, buf_fb = np.empty((chunk, N)), np.empty((chunk, N)), np.empty((chunk, N), dtype=bool)
    dc, base = np.zeros((3, 0, N)), 0

    def rhs(xs: Arr, i: int, ts: Arr) -> tuple[Arr, Arr, Arr, Arr]:
        """switched_rhs at reference index i; a single draw runs on scalars."""
        if N > 1:
            return switched_rhs(xs, qd[:, i], vd[:, i], dc[:, i - base], mode, ts, cp, plant.box)
        out, v1, v2, p = switched_rhs(xs[:, 0], qd[:, i], vd[:, i], dc[:, i - base, 0], mode_1, float(ts[0]),
                                      cp, plant.box)
        return out[:, None], v1, v2, p

    def flush(k0: int, n: int) -> None:
        sig, ratios = _chunk_statistics(buf_x[:n], ref.q_d[2 * k0: 2 * (k0 + n): 2], buf_fb[:n], buf_tau[:n],
                                        buf_rho[:n], buf_v[:n, 0], cp, bp, plant.box)
        for name, r in ratios.items():
            np.maximum(worst[name], r.max(axis=0), out=worst[name])
        dev = np.abs(sig["zd_norm"] - sig["delta"]).max(axis=0)
        np.maximum(stats["zd_norm_dev"], dev, out=stats["zd_norm_dev"])
        np.maximum(stats["v1_max_u"], sig["v1_u"].max(axis=0), out=stats["v1_max_u"])
        stats["outside_box_steps"] += sig["outside"].sum(axis=0)
        if record is not None:
            rows, r = slice(k0, k0 + n), record
            trace["q"][rows], trace["q_hat"][rows] = buf_x[:n, 0:3, r], buf_x[:n, 3:6, r]
            trace["phi"][rows], trace["v"][rows] = buf_fb[:n, r], buf_v[:n, :, r]
            for name in ("zd_norm", "delta", "rho", "bound_rho", "bound_e", "bound_ehat", "bound_etilde"):
                trace[name][rows] = sig[name][:, r]

    for k in progress(range(T)):
        i0, row = 2 * k, k % chunk
        if row == 0:
            base = i0
            dc = np.ascontiguousarray(disturbance(ref.t[base: base + 2 * chunk + 1]).transpose(2, 1, 0))
        t = ref.t[i0]
        inside, region = region_membership(x[0], x[1], plant.centers, plant.radius)
        switched = (inside != fb) if k else np.ones(N, dtype=bool)
        if switched.any():
            fb = inside
            mode = Mode.of(fb, cp)
            mode_1 = mode.first()
            arrive = switched & fb
            x[3:6] = np.where(arrive, x[0:3], x[3:6])  # reset map psi: q^ <- q
            c, s = np.cos(x[5]), np.sin(x[5])
            w, z1, z2 = to_auxiliary(x[3] - qd[0, i0], x[4] - qd[1, i0], x[5] - qd[2, i0], c, s)
            zd1, zd2 = reinit_zd(z1, z2, mode.alpha + mode.eps)  # (3-40)
            x[6] = np.where(switched, zd1, x[6])
            x[7] = np.where(switched, zd2, x[7])
            r2 = w ** 2 + (x[6] - z1) ** 2 + (x[7] - z2) ** 2
            rho_sq = np.where(switched, r2, rho_sq)
            t_sw = np.where(switched, t, t_sw)
            idx = np.flatnonzero(switched)
            b_min, ok_min = bnd.min_dwell(r2[idx], bp)
            b_max, ok_max = bnd.max_dwell(r2[idx], bp)
            arr = fb[idx]
            e_sw = np.sqrt(((x[0:3, idx] - qd[:, i0, None]) ** 2).sum(axis=0))
            values = (idx, np.full(idx.size, k), np.full(idx.size, t), arr, region[idx], r2[idx], e_sw,
                      np.where(arr, b_min, b_max), np.where(arr, ok_min, ok_max))
            for name, val in zip(EVENT_FIELDS, values):
                events[name].append(np.asarray(val))
        tau = t - t_sw
        k1, v1, v2, p1 = rhs(x, i0, tau)
        buf_x[row], buf_tau[row], buf_rho[row], buf_fb[row] = x, tau, rho_sq, fb
        buf_v[row, 0], buf_v[row, 1] = v1, v2
        if row == chunk - 1 or k == steps:
            flush(k - row, row + 1)
        if k == steps:
            break
        k2 = rhs(x + dt / 2 * k1, i0 + 1, tau + dt / 2)
        k3 = rhs(x + dt / 2 * k2[0], i0 + 1, tau + dt / 2)
        k4 = rhs(x + dt * k3[0], i0 + 2, tau + dt)
        x = x + dt / 6 * (k1 + 2 * k2[0] + 2 * k3[0] + k4[0])
        np.maximum(stats["proj_max"], np.maximum.reduce([p1, k2[3], k3[3], k4[3]]), out=stats["proj_max"])
    ev = {f: np.concatenate(v) if v else np.zeros(0) for f, v in events.items()}
    return LoopResult(t=ref.t[::2].copy(), events=ev, worst=worst, stats=stats, trace=trace)
