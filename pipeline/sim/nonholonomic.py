"""Chapter-3 controller (Section 3.2), predictor (3-11) with a continuous projection,
reset map psi (3.2.3) and the batched switched closed loop (the exploration reference
(3-6)-(3-9) it tracks is :mod:`pipeline.sim.tour`).

Signals are passed as components so every function works on any array shape (a batch
of Monte Carlo draws is a leading axis) without stacking: the error coordinates
``(x_e, y_e, theta_e)`` are ``q - q_d`` (3-10) while phi = a and ``q^ - q_d`` (3-14)
while phi = u; ``(c, s)`` are cos/sin of the heading the transform uses (theta or
theta^); ``(w, z_1, z_2)`` are the transformed errors (3-16)/(3-17).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pipeline.sim import bounds_ch3 as bnd
from pipeline.sim.tour import Reference, region_membership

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

    def holds(self, q_hat: Sequence[Arr]) -> bool:
        """Whether q^ ((3, N), or a single draw's 3 Python numbers) lies in the box itself,
        where the projection (3-11) is the identity."""
        if isinstance(q_hat, np.ndarray):
            shape = (3,) + (1,) * (q_hat.ndim - 1)
            return bool(((self.lo.reshape(shape) <= q_hat) & (q_hat <= self.hi.reshape(shape))).all())
        (lo0, lo1, lo2), (hi0, hi1, hi2) = self._bounds
        a, b, c = q_hat
        return lo0 <= a <= hi0 and lo1 <= b <= hi1 and lo2 <= c <= hi2

    @functools.cached_property
    def _bounds(self) -> tuple[list[float], list[float]]:
        return self.lo.tolist(), self.hi.tolist()

    def contains(self, q: Arr) -> Arr:
        """Whether poses q (3, ...) lie in the box (where (3-76) holds under projection)."""
        shape = (3,) + (1,) * (np.ndim(q) - 1)
        return np.all((q >= self.lo.reshape(shape)) & (q <= self.hi.reshape(shape)), axis=0)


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
    """The world the loop runs in: feedback discs F_j (Assumption 3.2), the predictor's
    projection set and, optionally, the walls ``arena`` ((2, 2): x and y lower, upper): a
    draw whose position leaves them (or whose state stops being finite) is lost and stays
    where it was."""

    centers: np.ndarray
    radius: float
    box: ProjectionBox
    arena: np.ndarray | None = None


@dataclass(frozen=True)
class Mode:
    """Per-draw parameters of the active subsystem (fixed between switches): delta_d's
    (alpha, rate, eps) of (3-44)/(3-45) and the gains ``k_i = base_i + gain kappa_i^2``
    ((3-46)/(3-47) while phi = a, the constants k_ie^ while phi = u). ``continuous``: the
    estimate follows the true state while phi = a (exact state feedback)."""

    fb: Arr
    alpha: Arr
    rate: Arr
    eps: Arr
    k1: Arr
    k2: Arr
    gain: Arr
    all_fb: bool
    all_u: bool
    continuous: bool = True

    @classmethod
    def of(cls, fb: Arr, cp: ControllerParams, continuous: bool = True) -> Mode:
        return cls(fb=fb, alpha=np.where(fb, cp.alpha0, cp.alpha2), rate=np.where(fb, cp.alpha1, cp.alpha3),
                   eps=np.where(fb, cp.eps1, cp.eps2), k1=np.where(fb, cp.k_s, cp.k1_hat),
                   k2=np.where(fb, cp.k_s, cp.k2_hat), gain=np.where(fb, 2 * cp.k_n2, 0.0),
                   all_fb=bool(np.all(fb)), all_u=not np.any(fb), continuous=continuous)

    def first(self) -> Mode:
        """Draw 0's parameters as Python scalars (numpy scalar arithmetic is several times
        cheaper than on 1-element arrays, which is what a single run is made of)."""
        return Mode(fb=bool(self.fb[0]), alpha=float(self.alpha[0]), rate=float(self.rate[0]),
                    eps=float(self.eps[0]), k1=float(self.k1[0]), k2=float(self.k2[0]),
                    gain=float(self.gain[0]), all_fb=self.all_fb, all_u=self.all_u,
                    continuous=self.continuous)


def switched_rhs(x: Sequence[Arr], q_d: Sequence[Arr], v_d: Sequence[Arr], d: Sequence[Arr], mode: Mode,
                 tau: Arr, cp: ControllerParams, box: ProjectionBox) -> tuple[list[Arr], Arr, Arr, Arr]:
    """Right-hand side of the switched loop; ``x`` = [q, q^, z_d] as 8 components, each (N,)
    or, for a single draw, a scalar (a Python-number loop is several times cheaper than one
    on 1-element arrays, which is what a single run is made of).

    The controller always acts on q^ (3-29). With exact state feedback (``mode.continuous``)
    the reset map psi makes ``q^ = q`` at each arrival and q^ moves with q while phi = a,
    so there ``e^ = e``; otherwise (sampled measurements) and while phi = u, q^ follows the
    predictor (3-11). ``tau`` is the time since the last switch (it sets delta_d). Returns
    (x' as 8 components, v_1, v_2, largest projection weight per draw: 0.0 where q^ is in
    the box, so no projection acts).
    """
    thh, zd1, zd2 = x[5], x[6], x[7]
    xe, ye, te = x[3] - q_d[0], x[4] - q_d[1], thh - q_d[2]
    c, s = np.cos(thh), np.sin(thh)
    w, z1, z2 = to_auxiliary(xe, ye, te, c, s)
    delta, ddelta = delta_profile(tau, mode.alpha, mode.rate, mode.eps)
    if mode.all_u:  # constant gains k_ie^ (3-35)
        k1, k2 = mode.k1, mode.k2
    else:  # (3-46)/(3-47) with the bounding functions (3-48)/(3-49)
        kap1, kap2 = kappa(np.abs(w), np.hypot(zd1, zd2) + np.hypot(zd1 - z1, zd2 - z2), cp.dbar3, cp.dbar4)
        k1, k2 = mode.k1 + mode.gain * kap1 * kap1, mode.k2 + mode.gain * kap2 * kap2
    v1, v2, dzd1, dzd2 = dixon_control(w, z1, z2, xe, ye, c, s, zd1, zd2, delta, ddelta, k1, k2,
                                       v_d[0], v_d[1])
    exact = mode.all_fb and mode.continuous
    cq, sq = (c, s) if exact else (np.cos(x[2]), np.sin(x[2]))  # theta^ = theta under exact feedback
    dq = [v1 * cq + d[0], v1 * sq + d[1], v2 + d[2]]  # (3-1)
    if exact:
        return [*dq, *dq, dzd1, dzd2], v1, v2, 0.0
    dqh, p = [v1 * c, v1 * s, v2], 0.0
    if not box.holds(x[3:6]):
        shape = (3,) + (1,) * np.ndim(v1)
        dqh, weight = project(np.asarray(x[3:6]), np.array(dqh), box.lo.reshape(shape), box.hi.reshape(shape),
                              box.layer)
        p = weight.max(axis=0)
    if mode.continuous and not mode.all_u:
        dqh = np.where(mode.fb, dq, dqh)
    return [*dq, *dqh, dzd1, dzd2], v1, v2, p


class Feedback(Protocol):
    """Where the estimate q^ gets its corrections (the reset map psi of Section 3.2.3).

    Called at every ``every``-th step start (a measurement instant ``m``) with the true
    poses ``q`` (3, N), the estimates ``q_hat`` (3, N) and whether each draw is in a
    feedback region (``inside``, and the ``region`` index); returns phi (N,) for the next
    ``every`` steps (True: feedback available) and the corrected estimates. With
    ``continuous`` the estimate also follows the true state between instants while phi = a
    (exact state feedback; the paper's setting).
    """

    every: int
    continuous: bool

    def __call__(self, m: int, q: Arr, q_hat: Arr, inside: Arr, region: Arr) -> tuple[Arr, Arr]: ...


@dataclass(frozen=True)
class StateFeedback:
    """The paper's feedback: the true state wherever q is in a region (Definition 3.1),
    sampled at every step; psi sets q^ = q on arrival and q^ then moves with q."""

    every: int = 1
    continuous: bool = True

    def __call__(self, m: int, q: Arr, q_hat: Arr, inside: Arr, region: Arr) -> tuple[Arr, Arr]:
        return inside, np.where(inside, q, q_hat)


def reset_map(q_hat: Arr, y: Arr, use: Arr) -> Arr:
    """psi with a measured pose: ``q^ <- y`` where ``use`` (3, N poses, (N,) mask); the measured
    heading (any branch) is moved to the branch of 2 pi nearest theta^ (q^ is continuous)."""
    theta = y[2] + 2 * np.pi * np.round((q_hat[2] - y[2]) / (2 * np.pi))
    return np.where(use, np.stack([y[0], y[1], theta]), q_hat)


@dataclass(frozen=True)
class FilterParams:
    """The gated correction of the predictor (3-11) by measured poses (ours, a diagonal
    Kalman-type filter): measurement variances ``r`` (x, y, theta; (3,) or per draw (3, N)),
    per-axis disturbance bounds ``dbar`` (Assumption 3.1) that widen the spread between
    instants, the speed bound ``c`` (3-74) that turns heading spread into position spread,
    and the innovation ``gate`` (in standard deviations)."""

    r: np.ndarray
    dbar: np.ndarray
    c: float
    gate: float


def filter_update(q_hat: Arr, var: Arr, y: Arr, avail: Arr, elapsed: float, fp: FilterParams
                  ) -> tuple[Arr, Arr, Arr]:
    """One instant of the gated filter. ``var`` (3, N): variances of q^'s error. Over
    ``elapsed`` s the standard deviations grow as the worst case of (3-53) does, linearly:
    by ``dbar_i elapsed`` (a bounded disturbance is a drift, not white noise) plus, in x and
    y, ``c elapsed sd_theta`` (a heading error turns into a position error at speed <= c).
    A measurement is used where
    ``avail`` and its normalised innovation ``sum nu_i^2 / (var_i + r_i)`` is at most
    ``gate^2``; then ``q^ += K nu`` with ``K_i = var_i / (var_i + r_i)`` (heading innovation
    wrapped) and ``var_i <- (1 - K_i) var_i``. Returns (q^, var, used)."""
    r = fp.r.reshape(3, -1)
    sd = np.sqrt(var)
    sd_theta = sd[2] + fp.dbar[2] * elapsed
    grown = np.stack([(sd[0] + fp.dbar[0] * elapsed + fp.c * elapsed * sd_theta) ** 2,
                      (sd[1] + fp.dbar[1] * elapsed + fp.c * elapsed * sd_theta) ** 2, sd_theta ** 2])
    nu = y - q_hat
    nu[2] = np.angle(np.exp(1j * nu[2]))
    s = grown + r
    used = avail & ((nu * nu / s).sum(axis=0) <= fp.gate ** 2)
    gain = np.where(used, grown / s, 0.0)
    return q_hat + gain * nu, (1 - gain) * grown, used


def _within(x: Arr, walls: Arr) -> bool:
    """Whether every draw's state ``x`` (8, N) is finite, its position inside ``walls``
    ((2, 2, 1): lower, upper): the common case, tested before the per-draw one."""
    return bool(((walls[0] <= x[:2]) & (x[:2] <= walls[1])).all() and np.isfinite(x).all())


def _euler(x: Arr | list[float], h: float, rate: Arr | list[float]) -> Arr | list[float]:
    """``x + h rate``, on arrays or component by component on a single draw's Python numbers."""
    return x + h * rate if isinstance(x, np.ndarray) else [a + h * b for a, b in zip(x, rate)]


def _weighted(k1: Arr | list[float], k2: Arr | list[float], k3: Arr | list[float], k4: Arr | list[float]
              ) -> Arr | list[float]:
    """RK4's ``k1 + 2 k2 + 2 k3 + k4``, on arrays or component by component."""
    if isinstance(k1, np.ndarray):
        return k1 + 2 * k2 + 2 * k3 + k4
    return [a + 2 * b + 2 * c + d for a, b, c, d in zip(k1, k2, k3, k4)]


EVENT_FIELDS = ("draw", "step", "t", "arrival", "region", "rho_sq", "etilde", "e_norm", "bound",
                "certifiable")
WORST_FIELDS = ("rho_3_59", "rhohat_3_68", "e_3_54", "ehat_3_63", "etilde_3_76", "e_3_77")
TRACE_FIELDS = ("zd_norm", "delta", "rho", "bound_rho", "bound_e", "bound_ehat", "bound_etilde")


@dataclass
class LoopResult:
    """Output of :func:`simulate`.

    ``events`` maps each of :data:`EVENT_FIELDS` to an array with one entry per switch
    (arrival: phi becomes a, carrying its (3-78) bound; departure: phi becomes u,
    carrying its (3-72) bound; ``rho_sq`` is ||rho||^2 and ``etilde`` ||e~|| just after the
    switch's correction). ``worst`` maps each of :data:`WORST_FIELDS` to the per-draw max over
    the run of observed/bound (0 where the bound never applied). ``stats`` holds per-draw
    extremes for the audit and the tracking error's sum of squares; ``trace`` the recorded
    draws' signals at every step (T = steps + 1 rows; a single recorded draw drops the draw axis).
    """

    t: Arr
    events: dict[str, Arr]
    worst: dict[str, Arr]
    stats: dict[str, Arr]
    trace: dict[str, Arr] = field(default_factory=dict)


def _chunk_statistics(xs: Arr, q_d: Arr, fb: Arr, tau: Arr, rho_sq: Arr, et0: Arr, v1: Arr,
                      cp: ControllerParams, bp: bnd.BoundParams, box: ProjectionBox
                      ) -> tuple[dict[str, Arr], dict[str, Arr]]:
    """Bounds and audit signals for a block of steps at once (arrays are (steps, ..., N)).

    ``xs`` (n, 8, N) are the states at the step starts, ``q_d`` (n, 3) the reference there,
    ``et0`` ||e~|| at the last switch (the initial condition of (3-76)). Returns per-step
    signals (norms, bounds, delta_d, ||z_d||) and the ratios observed/bound (0 where a bound
    does not apply).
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
    b_et = bnd.estimation_bound(tau, bp, et0)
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
               "outside": ~box.contains(np.moveaxis(xs[:, 0:3], 1, 0)), "v1_u": np.where(u, np.abs(v1), 0.0),
               "e_norm": e_n, "etilde_norm": et_n}
    return signals, ratios


def simulate(ref: Reference, q0: Arr, cp: ControllerParams, bp: bnd.BoundParams, plant: Plant,
             disturbance: Callable[[Arr], Arr], record: int | Sequence[int] | None = 0, chunk: int = 250,
             progress: Callable = lambda it: it, feedback: Feedback | None = None) -> LoopResult:
    """Run the switched closed loop (3-1), (3-29), (3-11), psi for a batch of draws.

    ``q0`` is (N, 3); ``disturbance(t)`` maps times (C,) to d (N, C, 3). Fixed-step RK4
    with ``dt = 2 ref.h`` (the reference grid holds the RK stage times). ``feedback``
    (default :class:`StateFeedback`, the paper's) is consulted at every ``feedback.every``-th
    step start; phi and the correction it returns hold until the next, so switch times
    lie on the grid. The bounds (3-54), (3-63), (3-76) (from the ||e~|| left at the last
    switch) and (3-77) = (3-63) + (3-76) are evaluated at every step start from the
    composite errors stored at the last switch (in blocks of ``chunk`` steps, which also
    sets how much disturbance is drawn at once). ``record``: the draw (or draws) whose
    signals are kept at every step.
    """
    feedback = feedback if feedback is not None else StateFeedback()
    q0 = np.asarray(q0, dtype=float)
    N, dt = len(q0), 2 * ref.h
    steps = (len(ref.t) - 1) // 2
    T = steps + 1
    x = np.concatenate([q0.T, q0.T, np.zeros((2, N))])
    qd, vd = ref.q_d.T.copy(), ref.v_d.T.copy()
    qd_rows, vd_rows, dc_rows = ref.q_d.tolist(), ref.v_d.tolist(), []  # a single draw's, as Python numbers
    fb, lost = np.zeros(N, dtype=bool), np.zeros(N, dtype=bool)  # lost: held where it left the walls
    lost_any, walls = False, None if plant.arena is None else plant.arena[:, :, None]
    unswitched = np.zeros(N, dtype=bool)
    mode = Mode.of(fb, cp, feedback.continuous)
    mode_1 = mode.first()
    t_sw, rho_sq, et0 = np.zeros(N), np.zeros(N), np.zeros(N)
    worst = {n: np.zeros(N) for n in WORST_FIELDS}
    stats = {"v1_max_u": np.zeros(N), "proj_max": np.zeros(N), "outside_box_steps": np.zeros(N, dtype=int),
             "zd_norm_dev": np.zeros(N), "e_sq_sum": np.zeros(N), "e_max": np.zeros(N),
             "etilde_max": np.zeros(N), "fb_steps": np.zeros(N, dtype=int), "lost_step": np.full(N, -1)}
    events: dict[str, list[Arr]] = {f: [] for f in EVENT_FIELDS}
    single = isinstance(record, (int, np.integer))
    rec = np.atleast_1d(np.asarray([] if record is None else record, dtype=int))
    R = len(rec)
    trace = ({"q": np.empty((T, R, 3)), "q_hat": np.empty((T, R, 3)), "phi": np.empty((T, R), dtype=bool),
              "v": np.empty((T, R, 2)), **{name: np.empty((T, R)) for name in TRACE_FIELDS}} if R else {})
    buf_x, buf_v = np.empty((chunk, 8, N)), np.empty((chunk, 2, N))
    buf_tau, buf_rho, buf_et0 = np.empty((chunk, N)), np.empty((chunk, N)), np.empty((chunk, N))
    buf_fb = np.empty((chunk, N), dtype=bool)
    dc, base = np.zeros((3, 0, N)), 0

    def rhs(xs: Arr | list[float], i: int, ts: Arr | float) -> tuple[Arr | list[float], Arr, Arr, Arr]:
        """switched_rhs at reference index i: on (8, N) arrays, or a single draw's Python numbers."""
        if N > 1:
            rates, v1, v2, p = switched_rhs(xs, qd[:, i], vd[:, i], dc[:, i - base], mode, ts, cp, plant.box)
            return np.array(rates), v1, v2, p
        return switched_rhs(xs, qd_rows[i], vd_rows[i], dc_rows[i - base], mode_1, ts, cp, plant.box)

    def flush(k0: int, n: int) -> None:
        sig, ratios = _chunk_statistics(buf_x[:n], ref.q_d[2 * k0: 2 * (k0 + n): 2], buf_fb[:n], buf_tau[:n],
                                        buf_rho[:n], buf_et0[:n], buf_v[:n, 0], cp, bp, plant.box)
        for name, r in ratios.items():
            np.maximum(worst[name], r.max(axis=0), out=worst[name])
        for name, value in (("zd_norm_dev", np.abs(sig["zd_norm"] - sig["delta"])), ("v1_max_u", sig["v1_u"]),
                            ("e_max", sig["e_norm"]), ("etilde_max", sig["etilde_norm"])):
            np.maximum(stats[name], value.max(axis=0), out=stats[name])
        stats["outside_box_steps"] += sig["outside"].sum(axis=0)
        stats["e_sq_sum"] += (sig["e_norm"] ** 2).sum(axis=0)
        stats["fb_steps"] += buf_fb[:n].sum(axis=0)
        if R:
            rows = slice(k0, k0 + n)
            trace["q"][rows], trace["q_hat"][rows] = buf_x[:n, 0:3, rec].transpose(0, 2, 1), \
                buf_x[:n, 3:6, rec].transpose(0, 2, 1)
            trace["phi"][rows], trace["v"][rows] = buf_fb[:n, rec], buf_v[:n, :, rec].transpose(0, 2, 1)
            for name in TRACE_FIELDS:
                trace[name][rows] = sig[name][:, rec]

    # a draw that leaves the arena may overflow before it is found lost and frozen
    quiet = (np.errstate(over="ignore", invalid="ignore") if plant.arena is not None
             else contextlib.nullcontext())
    with quiet:
        for k in progress(range(T)):
            i0, row = 2 * k, k % chunk
            if row == 0:
                base = i0
                dc = np.ascontiguousarray(disturbance(ref.t[base: base + 2 * chunk + 1]).transpose(2, 1, 0))
                if N == 1:
                    dc_rows = dc[:, :, 0].T.tolist()
            t = ref.t[i0]
            switched = unswitched  # phi changes only at measurement instants
            if k % feedback.every == 0:
                inside, region = region_membership(x[0], x[1], plant.centers, plant.radius)
                inside &= ~lost
                phi, x[3:6] = feedback(k // feedback.every, x[0:3], x[3:6], inside, region)
                switched = (phi != fb) if k else np.ones(N, dtype=bool)
            if switched.any():
                fb = phi
                mode = Mode.of(fb, cp, feedback.continuous)
                mode_1 = mode.first()
                c, s = np.cos(x[5]), np.sin(x[5])
                w, z1, z2 = to_auxiliary(x[3] - qd[0, i0], x[4] - qd[1, i0], x[5] - qd[2, i0], c, s)
                zd1, zd2 = reinit_zd(z1, z2, mode.alpha + mode.eps)  # (3-40)
                x[6] = np.where(switched, zd1, x[6])
                x[7] = np.where(switched, zd2, x[7])
                r2 = w ** 2 + (x[6] - z1) ** 2 + (x[7] - z2) ** 2
                et = np.sqrt(((x[0:3] - x[3:6]) ** 2).sum(axis=0))
                rho_sq = np.where(switched, r2, rho_sq)
                et0 = np.where(switched, et, et0)
                t_sw = np.where(switched, t, t_sw)
                idx = np.flatnonzero(switched)
                b_min, ok_min = bnd.min_dwell(r2[idx], bp)
                b_max, ok_max = bnd.max_dwell(r2[idx], bp, et[idx])
                arr = fb[idx]
                e_sw = np.sqrt(((x[0:3, idx] - qd[:, i0, None]) ** 2).sum(axis=0))
                values = (idx, np.full(idx.size, k), np.full(idx.size, t), arr, region[idx], r2[idx], et[idx],
                          e_sw, np.where(arr, b_min, b_max), np.where(arr, ok_min, ok_max))
                for name, val in zip(EVENT_FIELDS, values):
                    events[name].append(np.asarray(val))
            tau = t - t_sw
            xs, ts = (x, tau) if N > 1 else (x[:, 0].tolist(), float(tau[0]))
            k1 = rhs(xs, i0, ts)
            buf_x[row], buf_tau[row], buf_rho[row], buf_et0[row], buf_fb[row] = x, tau, rho_sq, et0, fb
            buf_v[row, 0], buf_v[row, 1] = k1[1], k1[2]
            if row == chunk - 1 or k == steps:
                flush(k - row, row + 1)
            if k == steps:
                break
            k2 = rhs(_euler(xs, dt / 2, k1[0]), i0 + 1, ts + dt / 2)
            k3 = rhs(_euler(xs, dt / 2, k2[0]), i0 + 1, ts + dt / 2)
            k4 = rhs(_euler(xs, dt, k3[0]), i0 + 2, ts + dt)
            x_new = np.asarray(_euler(xs, dt / 6, _weighted(k1[0], k2[0], k3[0], k4[0]))).reshape(8, N)
            if walls is not None and (lost_any or not _within(x_new, walls)):
                gone = ~np.isfinite(x_new).all(axis=0) | np.any((x_new[:2].T < plant.arena[0]) |
                                                                (x_new[:2].T > plant.arena[1]), axis=1)
                if gone.any() or lost_any:
                    stats["lost_step"] = np.where(gone & ~lost, k + 1, stats["lost_step"])
                    lost, lost_any = stats["lost_step"] >= 0, True
                    x_new[:, lost] = x[:, lost]
            x = x_new
            np.maximum(stats["proj_max"], np.maximum(np.maximum(k1[3], k2[3]), np.maximum(k3[3], k4[3])),
                       out=stats["proj_max"])
    ev = {f: np.concatenate(v) if v else np.zeros(0) for f, v in events.items()}
    if single:
        trace = {name: a[:, 0] for name, a in trace.items()}
    return LoopResult(t=ref.t[::2].copy(), events=ev, worst=worst, stats=stats, trace=trace)
