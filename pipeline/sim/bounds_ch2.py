"""Chapter 2 bounds and the theory audit (Theorems 2.1-2.6, Remark 2.2), pure functions.

Every bound is evaluated on the parameters actually used. Where the dissertation's
printed formula and its own derivation disagree, both are given:

* (2-31) prints the prefactor ``1/lambda_r_hat`` (``lambda_r_hat = 2 k_r_hat``); solving
  (2-35) for the dwell time gives ``1/lambda_r_tilde`` (``lambda_r_tilde = 2 c_r + 1``).
* (2-50) needs ``E^T (L x I) E >= Lambda_min ||E||^2``, which no Laplacian satisfies with
  ``Lambda_min > 0`` (``L 1 = 0``). The leader term of (2-19) makes the closed-loop matrix
  ``k (L + I)``; with ``mu = lambda_min(L + I)`` the same Lyapunov argument gives
  ``phi = (k mu - c_1)/2`` and ``eps = (delta + c_2)^2 / (2 (k mu - c_1))``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pipeline.sim.relay_explorer import Ch2Stats


def relay_dwell_bound(k_r_hat: float, c_r: float, d_r_bar: float, e_M_r: float, e_hat_M_r: float,
                      prefactor: str = "printed") -> float:
    """Maximum loss-of-feedback dwell time of the relay, (2-31).

    ``prefactor="printed"`` uses (2-31)'s ``1/lambda_r_hat``; ``"derived"`` the
    ``1/lambda_r_tilde`` that solving (2-35) gives. 0 when ``e_hat_M_r >= e_M_r``:
    (2-35) then admits no loss of feedback at all.
    """
    lam_tilde = 2 * c_r + 1
    if e_M_r <= e_hat_M_r:
        return 0.0
    log_term = math.log(lam_tilde / d_r_bar ** 2 * (e_M_r - e_hat_M_r) ** 2 + 1)
    if prefactor == "printed":
        return log_term / (2 * k_r_hat)
    if prefactor == "derived":
        return log_term / lam_tilde
    raise ValueError("prefactor must be 'printed' or 'derived'")


def relay_estimation_growth(dt_u: np.ndarray | float, c_r: float, d_r_bar: float) -> np.ndarray:
    """(2-34): ``||e~_r|| <= sqrt(d_r^2/lambda_r_tilde (exp(lambda_r_tilde dt) - 1))``."""
    lam = 2 * c_r + 1
    return np.sqrt(d_r_bar ** 2 / lam * np.expm1(lam * np.asarray(dt_u, float)))


def relay_estimation_drift_ratio(t: np.ndarray, e_tilde_norm: np.ndarray, phi_r: np.ndarray,
                                 d_r_bar: float) -> np.ndarray:
    """``max ||e~_r(t)|| / (d_r_bar (t - t_l^u))`` over the loss-of-feedback steps, per draw.

    With ``f_r = 0`` (Section 2.4) the observer (2-6) receives the plant's input, so (2-22)
    reduces to ``e~_r' = d_r`` and ``||e~_r(t)|| <= d_r_bar (t - t_l^u)`` (the estimate is exact
    at the last feedback instant, or at ``t_0``): a ratio above 1 means the estimator run is
    not (2-6). ``t`` (T,), ``e_tilde_norm`` and ``phi_r`` (T, B); 0 where feedback never drops.
    """
    idx = np.arange(len(t))[:, None]
    last_fb = np.maximum.accumulate(np.where(phi_r, idx, 0), axis=0)  # t_0: exact estimate
    elapsed = t[:, None] - t[last_fb]
    lost = ~phi_r & (elapsed > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(lost, e_tilde_norm / (d_r_bar * elapsed), 0.0)
    return ratio.max(axis=0)


def leader_dwell_bound(c_e: float, d_0_bar: float, e_tilde_M_e: float, e_tilde_m_e: float) -> float:
    """Maximum loss-of-communication dwell time of the leader, (2-42).

    0 when ``e_tilde_M_e <= e_tilde_m_e`` (Theorem 2.5 requires ``>``; with the paper's
    equal values 0.05 = 0.05 the logarithm is exactly 0).
    """
    lam = 2 * c_e + 1
    q = d_0_bar ** 2 / lam
    return max(math.log((e_tilde_M_e ** 2 + q) / (e_tilde_m_e ** 2 + q)) / lam, 0.0)


def leader_estimation_growth(dt_u: np.ndarray | float, e0: float, c_e: float, d_0_bar: float) -> np.ndarray:
    """(2-45): ``||e~_0|| <= sqrt((e0^2 + d^2/lam) exp(lam dt) - d^2/lam)``, ``lam = 2 c_e + 1``."""
    lam = 2 * c_e + 1
    q = d_0_bar ** 2 / lam
    return np.sqrt((e0 ** 2 + q) * np.exp(lam * np.asarray(dt_u, float)) - q)


def leader_error_at_service(e_hat_M_e: float, e_tilde_M_e: float) -> float:
    """(2-46): ``||e_0(t_{m+1}^a)|| <= e^_M,e + e~_M,e``."""
    return e_hat_M_e + e_tilde_M_e


def leader_error_at_loss(e_hat_M_e: float, e_tilde_m_e: float) -> float:
    """(2-49): ``||e_0(t_m^u)|| <= e^_M,e + e~_m,e``."""
    return e_hat_M_e + e_tilde_m_e


@dataclass(frozen=True)
class Guub:
    """``||E(t)|| <= sqrt(||E(t0)||^2 exp(-2 phi (t - t0)) + eps/phi)`` (2-50)."""

    phi: float
    eps: float

    @property
    def ultimate(self) -> float:
        """The ultimate bound ``sqrt(eps/phi)``; inf when ``phi <= 0``."""
        return math.sqrt(self.eps / self.phi) if self.phi > 0 else math.inf

    def at(self, t: np.ndarray, E0: float) -> np.ndarray:
        return np.sqrt(E0 ** 2 * np.exp(-2 * self.phi * np.asarray(t, float)) + self.eps / self.phi)


def guub_paper(k_ef: float, lambda_min: float, c_1: float, c_2: float, P_norm: float) -> Guub:
    """Theorem 2.6 as printed: ``phi = k Lambda_min - c_1``, ``eps = (c_1 ||P|| + c_2)^2 / (4k)``."""
    return Guub(k_ef * lambda_min - c_1, (c_1 * P_norm + c_2) ** 2 / (4 * k_ef))


def guub_pinned(k_ef: float, mu: float, c_1: float, c_2: float, P_norm: float) -> Guub:
    """(2-50) re-derived with ``mu = lambda_min(L + I)`` (see the module docstring)."""
    gain = k_ef * mu - c_1
    return Guub(gain / 2, (c_1 * P_norm + c_2) ** 2 / (2 * gain) if gain > 0 else math.inf)


def graph_constants(laplacian: np.ndarray) -> dict[str, float]:
    """Eigen-quantities of the follower graph used by Theorem 2.6 and Assumption 2.1."""
    eig = np.linalg.eigvalsh(laplacian)
    mu = np.linalg.eigvalsh(laplacian + np.eye(len(laplacian)))
    return {"lambda_min_L": float(eig[0]), "lambda_2_L": float(eig[1]) if len(eig) > 1 else 0.0,
            "norm_L": float(np.abs(eig).max()), "mu_pinned": float(mu[0])}


@dataclass(frozen=True)
class Ch2Theory:
    """The parameters the chapter-2 bounds read (Table 2-1 plus the constants we choose)."""

    k_r_hat: float
    c_r: float
    d_r_bar: float
    e_M_r: float
    e_hat_M_r: float
    e_tilde_M_r: float
    R_com: float
    c_e: float
    d_0_bar: float
    e_hat_M_e: float
    e_tilde_M_e: float
    e_tilde_m_e: float
    k_ef_hat: float
    c_1: float
    P_norm: float
    laplacian: np.ndarray

    def graph(self) -> dict[str, float]:
        return graph_constants(self.laplacian)

    def guub(self, c_2: float) -> dict[str, Guub]:
        """Both readings of (2-50): the paper's with ``Lambda_min = ||L x I||``, and the pinned one."""
        g = self.graph()
        return {"paper": guub_paper(self.k_ef_hat, g["norm_L"], self.c_1, c_2, self.P_norm),
                "pinned": guub_pinned(self.k_ef_hat, g["mu_pinned"], self.c_1, c_2, self.P_norm)}

    def dwell_bounds(self) -> dict[str, float]:
        return {"relay_printed": relay_dwell_bound(self.k_r_hat, self.c_r, self.d_r_bar, self.e_M_r,
                                                   self.e_hat_M_r, "printed"),
                "relay_derived": relay_dwell_bound(self.k_r_hat, self.c_r, self.d_r_bar, self.e_M_r,
                                                   self.e_hat_M_r, "derived"),
                "leader": leader_dwell_bound(self.c_e, self.d_0_bar, self.e_tilde_M_e, self.e_tilde_m_e)}


def _row(check: str, equation: str, value: float, requirement: str, holds: bool, note: str = "",
         by_construction: bool = False) -> dict:
    return {"check": check, "equation": equation, "value": float(value), "requirement": requirement,
            "holds": bool(holds), "note": note, "by_construction": by_construction}


def theory_audit(th: Ch2Theory, observed: Mapping[str, float]) -> list[dict]:
    """Every precondition and gain condition of Section 2.3 on the parameters used.

    ``observed`` holds the run's numbers: ``relay_loss_max_s``, ``leader_loss_max_s``,
    ``c_e_observed``, ``c2_observed``, ``explorer_speed_max``, ``v_e_max``,
    ``relay_init_in_region`` (0/1), ``disturbance_max_ratio`` (max over agents of
    ``bound / d_bar``), ``literal_et_max`` (max_t ||e~_0|| of a run with the literal
    ``x^2`` plant), ``plant_drift_literal`` (0/1, the plant of the main run),
    ``aim_offset_max`` (max over the (2-56) legs of ``||x^_0|| / k_vrd``), ``turn_radius`` and
    ``relay_estimator_ratio`` (:func:`relay_estimation_drift_ratio` of the run).

    Each row says whether it can fail at all (``by_construction``): a value taken from the
    run, or a bound the disturbance generator enforces, holds whatever the config.
    """
    dw, g = th.dwell_bounds(), th.graph()
    lam_hat, lam_tilde = 2 * th.k_r_hat, 2 * th.c_r + 1
    literal = bool(observed["plant_drift_literal"])
    return [
        _row("relay dwell prefactor: printed 1/lambda_r_hat vs derived 1/lambda_r_tilde", "(2-31) vs (2-35)",
             lam_tilde / lam_hat, "= 1 (the two prefactors agree)", math.isclose(lam_hat, lam_tilde),
             f"lambda_r_hat = {lam_hat:g}, lambda_r_tilde = {lam_tilde:g}; solving (2-35) gives "
             "1/lambda_r_tilde. With Table 2-1's k_r_hat = 0.5 they agree only at c_r = 0, which "
             "Theorem 2.3 excludes (row 'c_r > 0')"),
        _row("c_r > 0", "Theorem 2.3, (2-31)", th.c_r, "> 0", th.c_r > 0,
             "Theorem 2.3 takes c_r > 0; f_r = 0 (Section 2.4) makes c_r = 0 exact, and any c_r > 0 "
             "makes lambda_r_tilde = 2 c_r + 1 > 1 = lambda_r_hat, so (2-31) and (2-35) disagree"),
        _row("e_hat_M_r < e_M_r", "(2-35)", th.e_M_r - th.e_hat_M_r, "> 0", th.e_M_r > th.e_hat_M_r,
             "otherwise (2-35) admits no loss of feedback"),
        _row("e_tilde_M_e > e_tilde_m_e", "Theorem 2.5, (2-42)", th.e_tilde_M_e - th.e_tilde_m_e, "> 0",
             th.e_tilde_M_e > th.e_tilde_m_e, "Table 2-1 gives 0.05 for both: the (2-42) bound is 0 s"),
        _row("e_tilde_M_e > e_tilde_M_r", "text after (2-45)", th.e_tilde_M_e - th.e_tilde_M_r, "> 0",
             th.e_tilde_M_e > th.e_tilde_M_r, "Table 2-1 gives 0.05 < 0.13"),
        _row("e_tilde_M_r <= e_tilde_m_e", "Theorem 2.5 at a service, 2.2.3",
             th.e_tilde_m_e - th.e_tilde_M_r, ">= 0", th.e_tilde_M_r <= th.e_tilde_m_e,
             "the reset x^_0 = x^_r + x_r0 hands the relay's error to the leader (e~_0 = e~_r), which "
             "Theorem 2.5 then needs within e~_m,e at t_m^u; Table 2-1 allows the relay 0.13 > 0.05"),
        _row("e_tilde_M_r + e_tilde_M_e <= R_com", "Remark 2.2", th.e_tilde_M_r + th.e_tilde_M_e,
             f"<= R_com = {th.R_com:g} m", th.e_tilde_M_r + th.e_tilde_M_e <= th.R_com),
        _row("leader dwell bound is positive", "(2-42)", dw["leader"], "> 0 s", dw["leader"] > 0),
        _row("relay switching within the printed dwell bound", "(2-31)", observed["relay_loss_max_s"],
             f"<= {dw['relay_printed']:.3g} s", observed["relay_loss_max_s"] <= dw["relay_printed"],
             "observed longest loss-of-feedback interval"),
        _row("relay switching within the derived dwell bound", "(2-35)", observed["relay_loss_max_s"],
             f"<= {dw['relay_derived']:.3g} s", observed["relay_loss_max_s"] <= dw["relay_derived"]),
        _row("leader switching within the dwell bound", "(2-42)", observed["leader_loss_max_s"],
             f"<= {dw['leader']:.3g} s", observed["leader_loss_max_s"] <= dw["leader"],
             "observed longest loss-of-communication interval"),
        _row("(2-56) aims within turn_radius of the leader", "(2-56)", observed["aim_offset_max"],
             f"<= turn_radius = {observed['turn_radius']:g} m",
             observed["aim_offset_max"] <= observed["turn_radius"],
             "the printed numerator x^_0 + k_vrd (x^_0 - x_rd) heads for (1 + 1/k_vrd) x^_0, "
             "||x^_0|| / k_vrd beyond the leader (max over the outbound legs); the relay turns back only "
             "within turn_radius, so a larger offset lets it pass the leader and never return"),
        _row("relay estimator is the observer (2-6)", "Section 2.4.1 vs (2-6), (2-22)",
             observed["relay_estimator_ratio"], "<= 1: ||e~_r|| <= d_r_bar (t - t_l^u)",
             observed["relay_estimator_ratio"] <= 1 + 1e-6,
             "Section 2.4.1 runs the estimator of its ref. [57], which the dissertation does not give; we "
             "run (2-6) with f_r = 0, for which (2-22) is e~_r' = d_r: the row checks the run's e~_r "
             "against it"),
        _row("k_ef_hat > c_1 / Lambda_min", "Theorem 2.6", th.k_ef_hat * g["norm_L"] - th.c_1, "phi > 0",
             th.k_ef_hat * g["norm_L"] > th.c_1,
             f"Lambda_min = ||L x I|| = {g['norm_L']:g} as the paper defines it"),
        _row("E^T (L x I) E >= Lambda_min ||E||^2", "(2-53) to (2-54)", g["lambda_min_L"],
             f">= Lambda_min = {g['norm_L']:g}", g["lambda_min_L"] >= g["norm_L"],
             "a Laplacian has eigenvalue 0; the pinned re-derivation uses lambda_min(L + I) = "
             f"{g['mu_pinned']:g}"),
        _row("follower graph connected", "Assumption 2.1", g["lambda_2_L"], "lambda_2(L) > 0",
             g["lambda_2_L"] > 1e-12),
        _row("relay starts in the feedback region", "Assumption 2.6", observed["relay_init_in_region"], "= 1",
             bool(observed["relay_init_in_region"])),
        _row("disturbances bounded by d_bar", "Assumption 2.2", observed["disturbance_max_ratio"], "<= 1",
             observed["disturbance_max_ratio"] <= 1 + 1e-12,
             "sum-of-sinusoid amplitudes sum to fill * d_bar <= d_bar", by_construction=True),
        _row("c_e is a Lipschitz constant of x^2 on the run", "(2-23), (2-42)", observed["c_e_observed"],
             f"<= c_e = {th.c_e:g}", observed["c_e_observed"] <= th.c_e,
             "max_t ||x_0 + x^_0||_inf" + ("" if literal else "; with plant_drift=estimate the drift "
                                            "cancels in (2-23), so any c_e >= 0 is valid for the plant")),
        _row("c_2 bounds ||N_d||", "(2-21), (2-50)", observed["c2_observed"], "taken from the run", True,
             "c_2 = max_t ||N_d(t)||, N_d = -(x^_0' + p_i') with the rotating body-frame offsets",
             by_construction=True),
        _row("explorer speed within v_e_max", "Table 2-1, Assumption 2.7", observed["explorer_speed_max"],
             f"<= {observed['v_e_max']:g} m/s", observed["explorer_speed_max"] <= observed["v_e_max"]),
        _row("literal x^2 plant keeps e~_0 within e_tilde_M_e", "(2-2) with f_e = x^2, (2-42)",
             observed["literal_et_max"], f"<= e_tilde_M_e = {th.e_tilde_M_e:g} m",
             observed["literal_et_max"] <= th.e_tilde_M_e,
             "max_t ||e~_0|| when the true leader has the x^2 drift: e~_0' = (x_0 + x^_0) e~_0 + d_0"),
    ]


@dataclass(frozen=True)
class Check:
    """One bound against its observation, per draw (arrays of shape (B,)).

    ``observed`` is NaN in a draw where the instant it is taken at never occurred.
    ``kind`` is ``"dwell"`` (seconds) or ``"error"`` (metres).
    """

    agent: str
    quantity: str
    equation: str
    kind: str
    bound: np.ndarray
    observed: np.ndarray

    @property
    def holds(self) -> np.ndarray:
        return ~(self.observed > self.bound * (1 + 1e-9))

    @property
    def ratio(self) -> np.ndarray:
        """observed / bound (inf where the bound is 0 and something was observed)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            zero_bound = np.where(self.observed > 0, np.inf, 0.0)
            return np.where(self.bound > 0, self.observed / self.bound, zero_bound)


def bound_checks(th: Ch2Theory, stats: Ch2Stats) -> list[Check]:
    """Every chapter-2 bound against the matching observation of ``stats`` (all draws).

    The GUUB rows compare ``sqrt(max_t ||E^||^2 - ||E^(0)||^2 exp(-2 phi t))`` with
    ``sqrt(eps/phi)``, which is (2-50) at every t; ``stats.formation_excess`` must hold
    the paper's and the pinned rate in that order (``Ch2Params.guub_rates``).
    """
    def seen(x: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(x), x, np.nan)

    B = stats.relay_loss_max_s.shape[0]

    def const(v: float) -> np.ndarray:
        return np.full(B, float(v))

    dw = th.dwell_bounds()
    guub = [th.guub(float(c2)) for c2 in stats.c2_observed]
    rows = [
        Check("relay", "longest loss-of-feedback interval (printed prefactor)", "(2-31)", "dwell",
              const(dw["relay_printed"]), stats.relay_loss_max_s),
        Check("relay", "longest loss-of-feedback interval (prefactor from (2-35))", "(2-35)", "dwell",
              const(dw["relay_derived"]), stats.relay_loss_max_s),
        Check("leader", "longest loss-of-communication interval", "(2-42)", "dwell", const(dw["leader"]),
              stats.leader_loss_max_s),
        Check("relay", "||e_r|| while phi_r = u_r", "Theorem 2.3, (2-35)", "error", const(th.e_M_r),
              seen(stats.relay_e_loss)),
        Check("relay", "||e^_r(t_l^u)||", "Theorem 2.2", "error", const(th.e_hat_M_r),
              seen(stats.relay_eh_at_exit)),
        Check("relay", "||e~_r(t_l^a)|| before the reset", "Section 2.3.1", "error", const(th.e_tilde_M_r),
              seen(stats.relay_et_at_entry)),
        Check("relay", "||e~_r(t_l^a)|| vs (2-34) at the longest interval", "(2-34)", "error",
              relay_estimation_growth(stats.relay_loss_max_s, th.c_r, th.d_r_bar),
              seen(stats.relay_et_at_entry)),
        Check("leader", "||e^_0(t_m^u)||", "Theorem 2.4", "error", const(th.e_hat_M_e),
              seen(stats.leader_eh_at_loss)),
        Check("leader", "||e~_0(t_m^u)||", "Theorem 2.5", "error", const(th.e_tilde_m_e),
              seen(stats.leader_et_at_loss)),
        Check("leader", "||e~_0(t_m^a)|| before the reset", "Theorem 2.5, (2-42)", "error",
              const(th.e_tilde_M_e), seen(stats.leader_et_at_service)),
        Check("leader", "||e_0(t_m^a)|| before the reset", "(2-46)", "error",
              const(leader_error_at_service(th.e_hat_M_e, th.e_tilde_M_e)), seen(stats.leader_e_at_service)),
        Check("leader", "||e_0(t_m^u)||", "(2-49)", "error",
              const(leader_error_at_loss(th.e_hat_M_e, th.e_tilde_m_e)), seen(stats.leader_e_at_loss)),
    ]
    for k, (name, label) in enumerate((("paper", "Lambda_min = ||L x I||"), ("pinned", "lambda_min(L + I)"))):
        rows.append(Check("followers", f"||E^(t)|| (2-50) with {label}", "(2-50)" if name == "paper"
                          else "(2-50) re-derived", "error", np.array([g[name].ultimate for g in guub]),
                          np.sqrt(np.maximum(stats.formation_excess[:, k], 0.0))))
    return rows
