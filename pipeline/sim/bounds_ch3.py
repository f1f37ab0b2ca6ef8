"""Chapter-3 stability bounds and dwell-time conditions (Theorems 3.1-3.4).

Pure functions of the gains and of the composite errors at the switch instants:
``rho_sq`` is ``||rho_e(t_i^a)||^2`` (3-58) at an arrival, ``rhoh_sq`` is
``||rho_e^(t_i^u)||^2`` (3-67) at a departure, ``tau`` the time since that switch.
Bounds whose argument leaves its domain come back with ``certifiable = False``
(and value ``inf``), never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SQRT3 = float(np.sqrt(3.0))


@dataclass(frozen=True)
class BoundParams:
    """Constants the theorems use. ``dbar`` bounds ||d|| (Assumption 3.1), ``c`` bounds
    ``|v_1|`` while phi = u (the Lipschitz constant of S(q)v in q, (3-74))."""

    k_s: float
    k_n2: float
    k1_hat: float
    k2_hat: float
    alpha0: float
    eps1: float
    alpha2: float
    eps2: float
    dbar: float
    c: float
    e_M: float
    e_T: float

    @property
    def lambda_e(self) -> float:
        """(3-56): lambda_e = 2 k_s."""
        return 2.0 * self.k_s

    @property
    def lambda_hat(self) -> float:
        """(3-65): lambda_e^ = 2 min(k_1e^, k_2e^)."""
        return 2.0 * min(self.k1_hat, self.k2_hat)

    @property
    def lambda_u(self) -> float:
        """(3-74): lambda_u = 2 c + 1."""
        return 2.0 * self.c + 1.0

    @property
    def eps(self) -> float:
        """(3-72): epsilon = d-bar^2 / 2."""
        return 0.5 * self.dbar ** 2

    @property
    def beta1(self) -> float:
        """Theorem 3.1: (3/2 + alpha_0 + eps_1)^2 / (2 lambda_e k_n2)."""
        return (1.5 + self.alpha0 + self.eps1) ** 2 / (2 * self.lambda_e * self.k_n2)

    @property
    def beta3(self) -> float:
        """Theorem 3.1: 1/(4 lambda_e k_n2) + eps_1^2/2 + eps_1 + alpha_0^2/2 + alpha_0 eps_1 + alpha_0."""
        a, e = self.alpha0, self.eps1
        return 1 / (4 * self.lambda_e * self.k_n2) + 0.5 * e ** 2 + e + 0.5 * a ** 2 + a * e + a

    @property
    def beta6(self) -> float:
        """Theorem 3.2: eps_2^2/2 + eps_2 + alpha_2^2/2 + alpha_2 eps_2 + alpha_2."""
        a, e = self.alpha2, self.eps2
        return 0.5 * e ** 2 + e + 0.5 * a ** 2 + a * e + a

    @property
    def ultimate_ball(self) -> float:
        """Limit of (3-54) as t -> inf: sqrt(3) (sqrt(beta_1) + beta_3); Theorem 3.4 needs e_T above it."""
        return SQRT3 * (np.sqrt(self.beta1) + self.beta3)


def betas_arrival(rho_sq: np.ndarray, p: BoundParams) -> tuple[np.ndarray, np.ndarray]:
    """beta_0(t_i^a), beta_2(t_i^a) of Theorem 3.1 (either may be negative)."""
    r = 1 / (2 * p.lambda_e * p.k_n2)
    return (1.5 + p.alpha0 + p.eps1) ** 2 * (rho_sq - r), 0.5 * rho_sq - 0.5 * r


def rho_bound(rho_sq: np.ndarray, tau: np.ndarray, p: BoundParams) -> np.ndarray:
    """(3-59): bound on ||rho_e(t)||, t = t_i^a + tau."""
    ex = np.exp(-p.lambda_e * tau)
    return np.sqrt(rho_sq * ex + (1 - ex) / (2 * p.lambda_e * p.k_n2))


def rho_hat_bound(rhoh_sq: np.ndarray, tau: np.ndarray, p: BoundParams) -> np.ndarray:
    """(3-68): bound on ||rho_e^(t)||, t = t_i^u + tau (an equality when k_1e^ = k_2e^)."""
    return np.sqrt(rhoh_sq * np.exp(-p.lambda_hat * tau))


def error_bound_a(rho_sq: np.ndarray, tau: np.ndarray, p: BoundParams) -> np.ndarray:
    """(3-54): bound on ||e(t)|| while phi = a."""
    b0, b2 = betas_arrival(rho_sq, p)
    ex = np.exp(-p.lambda_e * tau)
    return SQRT3 * np.sqrt(np.maximum(b0 * ex + p.beta1, 0.0)) + SQRT3 * (b2 * ex + p.beta3)


def betas_departure(rhoh_sq: np.ndarray, p: BoundParams) -> tuple[np.ndarray, np.ndarray]:
    """beta_4(t_i^u), beta_5(t_i^u) of Theorem 3.2."""
    return (1.5 + p.alpha2 + p.eps2) ** 2 * rhoh_sq, 0.5 * rhoh_sq


def error_bound_u(rhoh_sq: np.ndarray, tau: np.ndarray, p: BoundParams) -> np.ndarray:
    """(3-63): bound on ||e^(t)|| while phi = u."""
    b4, b5 = betas_departure(rhoh_sq, p)
    ex = np.exp(-p.lambda_hat * tau)
    return SQRT3 * np.sqrt(b4 * ex) + SQRT3 * (b5 * ex + p.beta6)


def estimation_bound(tau: np.ndarray, p: BoundParams, e0: np.ndarray | float = 0.0) -> np.ndarray:
    """(3-76): bound on ||e~(t)||, t = t_i^u + tau, from ``||e~(t_i^u)|| = e0``.

    The paper's reset map makes e0 = 0; a measured pose leaves e0 > 0, and the comparison
    lemma on (3-74) then gives ``V(t) <= V(0) exp(lambda_u tau) + (eps/lambda_u)(exp(lambda_u tau) - 1)``,
    i.e. ``sqrt(e0^2 exp(lambda_u tau) + (2 eps/lambda_u)(exp(lambda_u tau) - 1))`` (ours).
    """
    x = p.lambda_u * np.asarray(tau, dtype=float)
    e0 = np.asarray(e0, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        grown = np.where(e0 > 0, e0 * e0 * np.exp(x), 0.0)
    return np.sqrt(grown + 2 * p.eps / p.lambda_u * np.expm1(x))


def beta7(rhoh_sq: np.ndarray, p: BoundParams) -> np.ndarray:
    """Theorem 3.3: beta_7 = sqrt(3) (sqrt(beta_4) + beta_5 + beta_6), i.e. (3-63) at tau = 0."""
    b4, b5 = betas_departure(rhoh_sq, p)
    return SQRT3 * (np.sqrt(b4) + b5 + p.beta6)


def max_dwell(rhoh_sq: np.ndarray, p: BoundParams, e0: np.ndarray | float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """(3-72): longest admissible loss of feedback after a departure, and whether it exists.

    ``e0 = ||e~(t_i^u)||``: (3-77) with :func:`estimation_bound` from e0 gives
    ``(1/lambda_u) ln(((e_M - beta_7)^2 + 2 eps/lambda_u) / (e0^2 + 2 eps/lambda_u))``, which is
    (3-72) at e0 = 0. Not certifiable when ``beta_7 + e0 >= e_M``: then (3-77) fails at tau = 0.
    """
    b7 = beta7(rhoh_sq, p)
    e0 = np.asarray(e0, dtype=float)
    ok = b7 + e0 < p.e_M
    gap = np.where(ok, p.e_M - b7, 0.0)
    floor = 2 * p.eps / p.lambda_u
    bound = np.log1p((gap ** 2 - e0 ** 2) / (e0 ** 2 + floor)) / p.lambda_u
    return np.where(ok, bound, np.inf), ok


def min_dwell(rho_sq: np.ndarray, p: BoundParams) -> tuple[np.ndarray, np.ndarray]:
    """(3-78): shortest feedback interval after an arrival, and whether it exists.

    Not certifiable when e_T <= sqrt(3)(sqrt(beta_1) + beta_3). beta_0 and beta_2 share
    the sign of ||rho_e(t_i^a)||^2 - 1/(2 lambda_e k_n2); when negative, (3-54) stays
    below e_T for every tau and the requirement is 0 (we clip them at 0, which keeps
    (3-79) sufficient).
    """
    b0, b2 = betas_arrival(np.asarray(rho_sq, dtype=float), p)
    den = p.e_T / SQRT3 - np.sqrt(p.beta1) - p.beta3
    num = np.sqrt(np.maximum(b0, 0.0)) + np.maximum(b2, 0.0)
    ok = np.full(np.shape(num), den > 0)
    with np.errstate(divide="ignore"):
        ratio = np.where(ok & (num > 0), num / max(den, 1e-300), 0.0)
        bound = np.maximum(2 / p.lambda_e * np.log(np.where(ratio > 0, ratio, 1.0)), 0.0)
    return np.where(ok, bound, np.inf), ok


# ----------------------------------------------------------------------------- measurement error
# The error budget of the vision-in-the-loop stage (ours; docs/deviations/ch3.md): feedback is a
# measured pose at period h, each correction leaving ||e~|| <= eps_m, so between corrections and
# at a departure ||e~|| <= e_bar(eps_m) (3-76 from eps_m over h).


def sampled_error_bound(eps_m: np.ndarray | float, h: float, p: BoundParams) -> np.ndarray:
    """e_bar: bound on ||e~|| up to ``h`` s after a correction that left ||e~|| <= ``eps_m``."""
    return estimation_bound(h, p, eps_m)


def measurement_budget(e_bar: np.ndarray | float, h: float, p: BoundParams) -> np.ndarray:
    """The largest eps_m with :func:`sampled_error_bound` ``<= e_bar`` (0 where none is)."""
    x = p.lambda_u * h
    room = np.asarray(e_bar, dtype=float) ** 2 - 2 * p.eps / p.lambda_u * np.expm1(x)
    return np.sqrt(np.maximum(room, 0.0) * np.exp(-x))


def departure_budget(rhoh_sq: np.ndarray, gap: np.ndarray, p: BoundParams) -> np.ndarray:
    """The largest ``||e~(t_i^u)||`` for which a loss of feedback lasting ``gap`` s keeps
    (3-77) <= e_M (the (3-72) condition with that initial error); 0 where none is."""
    b7 = beta7(rhoh_sq, p)
    floor = 2 * p.eps / p.lambda_u
    room = (np.maximum(p.e_M - b7, 0.0) ** 2 + floor) * np.exp(-p.lambda_u * np.asarray(gap, float)) - floor
    return np.sqrt(np.maximum(room, 0.0))


def arrival_budget(rho_sq: np.ndarray, duration: np.ndarray, p: BoundParams) -> np.ndarray:
    """The largest ||e~|| at a departure, ``duration`` s after the arrival, for which
    ``||e|| <= (3-54) + ||e~||`` stays within e_T (the (3-78)/(3-79) goal with a measured pose):
    ``e_T - (3-54)(duration)``, clipped at 0."""
    return np.maximum(p.e_T - error_bound_a(np.asarray(rho_sq, float), np.asarray(duration, float), p), 0.0)
