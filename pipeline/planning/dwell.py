"""The chapter-3 dwell-time conditions as planner constraints.

The chapter evaluates its maximum loss-of-feedback time (3-72) and minimum feedback time
(3-78) online, from the composite errors rho at the switch instants. A planner has to know
them before the run, so we predict an upper bound on ||rho||^2 at every switch from the
durations of the intervals before it, chaining the chapter's own bounds:

* feedback interval of length ``dwell``: (3-59) bounds ||rho_e|| at the departure and
  ||z_de|| = delta_de (3-41), (3-44); at the switch z_d is re-initialised with norm
  delta_de^(t_i^u) = alpha_2 + eps_2 (3-40), so the new z~ is at most
  |alpha_2 + eps_2 - delta_de| + ||rho_e|| (:func:`departure_rho_sq`);
* loss-of-feedback interval of length ``dwell``: (3-68) bounds ||rho_e^|| and
  ||z_de^|| = delta_de^ (3-45); the reset map psi replaces q^ by q, which moves the
  transformed errors (3-16) by at most what the estimation error e~ allows, and z_d is
  re-initialised with norm alpha_0 + eps_1 (:func:`arrival_rho_sq`).

For e~ we do not use (3-76): its Young-inequality step makes it grow like
exp(lambda_u tau / 2) (0.53 m after 3 s on the paper parameters, where the Monte Carlo
observes about 0.05 m). The predictor (3-11) integrates v_2 exactly, so theta~' = d_3 and
||p~'|| <= |v_1| |theta~| + ||(d_1, d_2)||, which gives the bound of :func:`drift_bound`
(ours, valid while the projection is inactive and |v_1| <= c, both audited by the
nonholonomic stage's checks). (3-72) and (3-78) themselves are the chapter's, evaluated by
:mod:`pipeline.sim.bounds_ch3`.

The chain is guaranteed but loose: the Monte Carlo sees about half of the predicted
||rho||^2, mostly because (3-59) keeps its ultimate ball 1/(2 lambda_e k_n2) however small
the error is. ``scale_departure`` / ``scale_arrival`` below 1 replace it by a calibrated
prediction (:func:`calibration`, fitted on tuning draws); the plan is then certified by the
Monte Carlo alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sim import bounds_ch3 as bnd
from pipeline.sim import nonholonomic as nh

Arr = np.ndarray


@dataclass(frozen=True)
class SwitchModel:
    """Constants of the prediction: the bound parameters, the decay rates alpha_1, alpha_3
    of delta_d (3-44)/(3-45) and the disturbance bounds ||(d-bar_1, d-bar_2)||, d-bar_3."""

    bp: bnd.BoundParams
    alpha1: float
    alpha3: float
    dbar_xy: float
    dbar_th: float
    scale_departure: float = 1.0  # calibration factors on the predicted ||rho||^2 (1: the bounds alone)
    scale_arrival: float = 1.0

    @property
    def delta_a0(self) -> float:
        """||z_de|| right after an arrival: delta_de(t_i^a) = alpha_0 + eps_1 (3-40), (3-44)."""
        return self.bp.alpha0 + self.bp.eps1

    @property
    def delta_u0(self) -> float:
        """||z_de^|| right after a departure: alpha_2 + eps_2 (3-40), (3-45)."""
        return self.bp.alpha2 + self.bp.eps2


def drift_bound(tau: Arr, m: SwitchModel) -> tuple[Arr, Arr]:
    """Bounds on the position and heading parts of e~ a time ``tau`` after a departure
    (e~ = 0 there): |theta~| <= d-bar_3 tau, ||p~|| <= ||d-bar_xy|| tau + c d-bar_3 tau^2 / 2."""
    tau = np.asarray(tau, dtype=float)
    th = m.dbar_th * tau
    return m.dbar_xy * tau + 0.5 * m.bp.c * m.dbar_th * tau * tau, th


def departure_rho_sq(rho_sq_arrival: Arr, dwell: Arr, m: SwitchModel) -> Arr:
    """Upper bound on ||rho_e^(t_i^u)||^2 after a feedback interval of length ``dwell`` that
    began with ||rho_e(t_i^a)||^2 = ``rho_sq_arrival`` ((3-59), then (3-40) with (3-45))."""
    rho = bnd.rho_bound(np.asarray(rho_sq_arrival, float), np.asarray(dwell, float), m.bp)
    delta = m.bp.alpha0 * np.exp(-m.alpha1 * np.asarray(dwell, float)) + m.bp.eps1
    return m.scale_departure * (np.abs(m.delta_u0 - delta) + rho) ** 2


def arrival_rho_sq(rho_sq_departure: Arr, dwell: Arr, m: SwitchModel) -> Arr:
    """Upper bound on ||rho_e(t_{i+1}^a)||^2 after a loss of feedback of length ``dwell``
    that began with ||rho_e^(t_i^u)||^2 = ``rho_sq_departure``.

    Before the reset, (3-68) bounds |w^| and ||z~^|| by r and ||z^|| lies within r of
    delta_de^ (3-45); the lateral error follows from w = -z_1 z_2 + 2 l (3-16). The reset
    adds e~ (:func:`drift_bound`): z_1 moves by |theta~|, z_2 and l by
    a = ||p~|| + |theta~| ||p^_e||; then z_d gets norm alpha_0 + eps_1 (3-40)."""
    dwell = np.asarray(dwell, dtype=float)
    r = bnd.rho_hat_bound(np.asarray(rho_sq_departure, float), dwell, m.bp)
    delta = m.bp.alpha2 * np.exp(-m.alpha3 * dwell) + m.bp.eps2
    z_hi = delta + r
    lateral = 0.5 * (r + 0.5 * z_hi * z_hi)
    p, th = drift_bound(dwell, m)
    a = p + th * np.hypot(z_hi, lateral)
    w = (z_hi + th) * (z_hi + a) + 2 * (lateral + a)
    z_lo = np.maximum(delta - r - th - a, 0.0)
    z_tilde = np.maximum(m.delta_a0 - z_lo, z_hi + th + a - m.delta_a0)
    return m.scale_arrival * (w * w + z_tilde * z_tilde)


def initial_rho_sq(error: Arr, heading: float, m: SwitchModel) -> float:
    """||rho_e(t_0)||^2 exactly, for q(t_0) = q_d(t_0) + ``error`` inside a region (Assumption
    3.3): the transform (3-16) at the initial heading, z_d from (3-40)."""
    xe, ye, te = (float(v) for v in error)
    th = heading + te
    w, z1, z2 = nh.to_auxiliary(xe, ye, te, np.cos(th), np.sin(th))
    zd1, zd2 = nh.reinit_zd(np.asarray(z1), np.asarray(z2), m.delta_a0)
    return float(w * w + (zd1 - z1) ** 2 + (zd2 - z2) ** 2)


def max_dwell(rho_sq_departure: Arr, m: SwitchModel) -> Arr:
    """(3-72) for the predicted departure error (inf where not certifiable is mapped to 0:
    a planner must not leave a region it could not certify)."""
    bound, ok = bnd.max_dwell(np.asarray(rho_sq_departure, float), m.bp)
    return np.where(ok, bound, 0.0)


def longest_excursion(m: SwitchModel) -> float:
    """The (3-72) maximum for the least departure error the prediction can give (s): no
    excursion of a planned tour is longer."""
    least = departure_rho_sq(0.0, np.linspace(0.0, 20.0, 401), m).min()
    return float(max_dwell(least, m))


def min_dwell(rho_sq_arrival: Arr, m: SwitchModel) -> Arr:
    """(3-78) for the predicted arrival error (inf where not certifiable)."""
    return bnd.min_dwell(np.asarray(rho_sq_arrival, float), m.bp)[0]


@dataclass(frozen=True)
class Prediction:
    """Per interval of a plan (alternating feedback / loss of feedback, starting with
    feedback): the predicted ||rho||^2 at its start and its dwell bound ((3-78) minimum for
    feedback, (3-72) maximum for loss of feedback)."""

    feedback: Arr
    duration: Arr
    rho_sq: Arr
    bound: Arr

    @property
    def slack(self) -> Arr:
        """duration - minimum (feedback) or maximum - duration (loss of feedback)."""
        return np.where(self.feedback, self.duration - self.bound, self.bound - self.duration)


def calibration(
    durations: Arr, rho_sq: Arr, rho_sq0: float, m: SwitchModel, safety: float
) -> tuple[float, float]:
    """Factors (departure, arrival) on the predicted ||rho||^2: the largest observed/predicted
    ratio over draws (rows of ``rho_sq``, one column per switch of a run whose intervals last
    ``durations``) times ``1 + safety``, never above 1 (the chain is a bound)."""
    pred = predict(durations, rho_sq0, m).rho_sq
    ratio = (np.asarray(rho_sq) / pred)[:, 1:]  # the first arrival is known exactly
    arrival = np.arange(1, len(pred)) % 2 == 0
    factor = [
        min(float(ratio[:, ~arrival].max()) * (1 + safety), 1.0),
        min(float(ratio[:, arrival].max()) * (1 + safety), 1.0) if arrival.any() else 1.0,
    ]
    return factor[0], factor[1]


def predict(durations: Arr, rho_sq0: float, m: SwitchModel) -> Prediction:
    """Chain the predictions along a plan whose intervals alternate feedback, loss of
    feedback, ... with the given ``durations``, starting from ||rho_e(t_0)||^2 = ``rho_sq0``."""
    durations = np.asarray(durations, dtype=float)
    feedback = np.arange(len(durations)) % 2 == 0
    rho_sq, bound = np.empty(len(durations)), np.empty(len(durations))
    r2 = rho_sq0
    for i, d in enumerate(durations):
        rho_sq[i] = r2
        if feedback[i]:
            bound[i] = float(min_dwell(r2, m))
            r2 = float(departure_rho_sq(r2, d, m))
        else:
            bound[i] = float(max_dwell(r2, m))
            r2 = float(arrival_rho_sq(r2, d, m))
    return Prediction(feedback=feedback, duration=durations, rho_sq=rho_sq, bound=bound)
