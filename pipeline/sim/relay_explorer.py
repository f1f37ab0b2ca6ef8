"""Chapter 2 relay-explorer closed loop (Sections 2.1-2.2 and the simulation of Section 2.4).

Pure, typed numpy. Agents live in the plane (n = 2). Agent axis order everywhere:
0 = relay, 1 = explorer leader, 2.. = explorer followers. Every array carries a leading
Monte Carlo draw axis ``B``; a single run is ``B = 1``.

The relay alternates between two legs: *outbound* with the desired velocity (2-56)
towards the leader's estimate, and *inbound* with (2-57) back to the feedback region's
centre. Its desired position ``x_rd`` is integrated (Euler, as Section 2.4 says) and reset
to the relay's estimate at each leg switch. Feedback (``phi_r = a_r``) is available while
the relay's true position is in the region; entering it resets ``x^_r = x_r`` (2.2.3).
The leader is serviced (``phi_e`` rises to ``a_e``) when ``||x_r0|| <= R_com``
(Assumption 2.4), which resets ``x^_0 = x^_r + x_r0`` (2.2.3).

The relay's free design values (``k_vrd``, ``turn_radius``, ``x_r_init``) may be given per
draw, so a sensitivity study or a calibration grid is one batched run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from pipeline.sim.disturbance import SinusoidDisturbance, sinusoid_disturbance

PLANT_DRIFTS = ("estimate", "literal")
RELAY, LEADER = 0, 1


# --- building blocks (each cites its equation) ---------------------------------------------

def drift_square(x: np.ndarray) -> np.ndarray:
    """The explorer drift of Section 2.4, ``f_e(x) = x^2`` elementwise."""
    return x * x


def relay_control_feedback(e_r: np.ndarray, xrd_dot: np.ndarray, k_r: float, d_r_bar: float) -> np.ndarray:
    """(2-13) with ``f_r = 0`` (Section 2.4): ``v_r = -k_r e_r - d_r_bar sgn(e_r) + x_rd'``."""
    return -k_r * e_r - d_r_bar * np.sign(e_r) + xrd_dot


def relay_control_estimate(eh_r: np.ndarray, xrd_dot: np.ndarray, k_r_hat: float) -> np.ndarray:
    """(2-14) with ``f_r = 0``: ``v_r = -k_r^ e^_r + x_rd'``."""
    return -k_r_hat * eh_r + xrd_dot


def leader_control(xh0: np.ndarray, x0d: np.ndarray, x0d_dot: np.ndarray, k_e0: float) -> np.ndarray:
    """(2-17): ``v_0 = -k_e0^ e^_0 - f_e(x^_0) + x_0d'`` with ``e^_0 = x^_0 - x_0d`` (2-8)."""
    return -k_e0 * (xh0 - x0d) - drift_square(xh0) + x0d_dot


def follower_control(xhf: np.ndarray, xh0: np.ndarray, p: np.ndarray, laplacian: np.ndarray,
                     k_ef: float) -> np.ndarray:
    """(2-19) for all followers at once.

    ``v_i = k sum_j a_ij ((x^_j - p_j) - (x^_i - p_i)) + k (p_i + x^_0 - x^_i)``; the
    neighbour sum is ``-(L z)_i`` with ``z_i = x^_i - p_i``. Shapes: ``xhf`` (B, N, 2),
    ``xh0`` (B, 2), ``p`` (N, 2) or (B, N, 2), ``laplacian`` (N, N).
    """
    z = xhf - p
    return -k_ef * (laplacian @ z) + k_ef * (xh0[:, None, :] - z)


def desired_velocity_outbound(xh0: np.ndarray, xrd: np.ndarray, v_max: float,
                              k_vrd: float | np.ndarray) -> np.ndarray:
    """(2-56) as printed: ``v_max * u / ||u||`` with ``u = x^_0 + k_vrd (x^_0 - x_rd)``.

    ``u`` points from ``x_rd`` to :func:`outbound_aim_point`, a point beyond the leader
    along the ray from the origin (see docs/deviations/ch2.md). ``k_vrd``: a scalar or one
    value per draw, shape (B, 1).
    """
    u = xh0 + k_vrd * (xh0 - xrd)
    return v_max * u / np.maximum(np.sqrt(np.add.reduce(u * u, axis=-1, keepdims=True)), 1e-12)


def outbound_aim_point(xh0: np.ndarray, k_vrd: float | np.ndarray) -> np.ndarray:
    """Where (2-56)'s numerator points: ``u = k_vrd ((1 + 1/k_vrd) x^_0 - x_rd)``, so the relay
    heads for ``(1 + 1/k_vrd) x^_0``, ``||x^_0|| / k_vrd`` beyond the leader's estimate."""
    return (1 + 1 / np.asarray(k_vrd, float)) * xh0


def desired_velocity_inbound(goal: np.ndarray, xrd: np.ndarray, v_max: float, k_vrd: float) -> np.ndarray:
    """(2-57): ``v_max * k_vrd (x_goal - x_rd) / ||k_vrd (x_goal - x_rd)||``."""
    u = k_vrd * (goal - xrd)
    return v_max * u / np.maximum(np.sqrt(np.add.reduce(u * u, axis=-1, keepdims=True)), 1e-12)


def leader_desired(t: np.ndarray, a: float, omega: float) -> tuple[np.ndarray, np.ndarray]:
    """Section 2.4's circle ``x_0d = a [cos wt, sin wt]`` and its derivative; (T, 2) each."""
    c, s = np.cos(omega * t), np.sin(omega * t)
    return a * np.stack([c, s], -1), a * omega * np.stack([-s, c], -1)


def formation_offsets(t: np.ndarray, p_body: np.ndarray, omega: float) -> tuple[np.ndarray, np.ndarray]:
    """World-frame offsets ``R(psi) p_i`` and their derivatives; (T, N, 2) each.

    ``p_body`` (N, 2) is given in the leader's body frame (Section 2.4); the leader's
    heading is taken as the desired circle's tangent, ``psi = wt + sign(w) pi/2``.
    """
    psi = omega * t + np.sign(omega) * np.pi / 2
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    px, py = p_body[:, 0], p_body[:, 1]
    p = np.stack([c * px - s * py, s * px + c * py], -1)
    pdot = omega * np.stack([-s * px - c * py, c * px - s * py], -1)
    return p, pdot


def laplacian(adjacency: np.ndarray) -> np.ndarray:
    """Graph Laplacian ``L = Delta - A`` of an undirected graph (Section 1.3.2)."""
    a = np.asarray(adjacency, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.allclose(a, a.T) or np.any(np.diag(a) != 0):
        raise ValueError("adjacency must be square, symmetric, with a zero diagonal")
    if np.any(a < 0):
        raise ValueError("adjacency weights must be >= 0")
    return np.diag(a.sum(axis=1)) - a


def reset_relay(xr: np.ndarray, xhr: np.ndarray, entering: np.ndarray) -> np.ndarray:
    """2.2.3 at ``t_l^a``: ``x^_r <- x_r`` where ``entering`` (B,) is true."""
    return np.where(entering[:, None], xr, xhr)


def reset_leader(xhr: np.ndarray, x_r0: np.ndarray, xh0: np.ndarray, serviced: np.ndarray) -> np.ndarray:
    """2.2.3 at ``t_m^a``: ``x^_0 <- x^_r + x_r0`` (``x_r0 = x_0 - x_r`` is measured)."""
    return np.where(serviced[:, None], xhr + x_r0, xh0)


def reset_followers(xh0: np.ndarray, x_0i: np.ndarray, xhf: np.ndarray, serviced: np.ndarray) -> np.ndarray:
    """Our follower update at a service (not in the paper): ``x^_i <- x^_0 + x_0i``.

    ``x_0i = x_i - x_0`` (B, N, 2) is the measured leader-follower offset; the paper only
    says the leader passes its update on through the connected graph.
    """
    return np.where(serviced[:, None, None], xh0[:, None, :] + x_0i, xhf)


# --- the simulation -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Ch2Params:
    """Everything the closed loop needs (Table 2-1 plus our choices; see conf/relay_explorer)."""

    dt: float
    horizon_s: float
    # relay (2-1), (2-13), (2-14), (2-56), (2-57)
    k_r: float
    k_r_hat: float
    d_r_bar: float
    v_r_max: float
    R_com: float
    # free design values (calibrated): scalars, or one per draw ((B,), (B,), (B, 2))
    k_vrd: float | np.ndarray
    region_center: tuple[float, float]
    region_radius: float
    turn_radius: float | np.ndarray
    x_r_init: tuple[float, float] | np.ndarray
    # leader (2-2), (2-11), (2-17)
    k_e0_hat: float
    a: float
    omega: float
    d_0_bar: float
    plant_drift: str
    # followers (2-19)
    k_ef_hat: float
    p_body: tuple[tuple[float, float], ...]
    adjacency: tuple[tuple[float, ...], ...]
    d_f_bar: float
    follower_reset: bool
    # GUUB bookkeeping (2-50): decay rates phi whose transient ||E(t0)||^2 exp(-2 phi t) is removed
    guub_rates: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.plant_drift not in PLANT_DRIFTS:
            raise ValueError(f"plant_drift must be one of {PLANT_DRIFTS}")

    @property
    def steps(self) -> int:
        return int(round(self.horizon_s / self.dt))

    @property
    def n_followers(self) -> int:
        return len(self.p_body)

    @property
    def disturbance_bounds(self) -> np.ndarray:
        """Per-agent ``d_bar`` (Assumption 2.2), agent order relay, leader, followers."""
        return np.array([self.d_r_bar, self.d_0_bar] + [self.d_f_bar] * self.n_followers)


@dataclass
class Ch2Stats:
    """Per-draw observations the bounds are checked against; each array has shape (B,).

    ``*_loss_max_s``: longest loss-of-feedback (relay) / loss-of-communication (leader)
    interval, an interval still open at the horizon counted up to it. ``*_at_entry`` and
    ``*_at_service`` are taken just before the reset; ``*_at_exit``/``*_at_loss`` at the
    instant feedback / communication is lost.
    """

    relay_loss_max_s: np.ndarray
    leader_loss_max_s: np.ndarray
    relay_e_loss: np.ndarray          # max ||e_r|| while phi_r = u_r (Theorem 2.3)
    relay_eh_at_exit: np.ndarray      # max ||e^_r(t_l^u)||
    relay_et_at_entry: np.ndarray     # max ||e~_r(t_l^a-)||
    leader_eh_at_loss: np.ndarray     # max ||e^_0(t_m^u)||
    leader_et_at_loss: np.ndarray     # max ||e~_0(t_m^u)||
    leader_et_at_service: np.ndarray  # max ||e~_0(t_m^a-)||
    leader_e_at_loss: np.ndarray      # max ||e_0(t_m^u)||  (2-49)
    leader_e_at_service: np.ndarray   # max ||e_0(t_m^a-)|| (2-46)
    leader_e_max: np.ndarray          # max_t ||e_0||
    leader_et_max: np.ndarray         # max_t ||e~_0||
    formation_max: np.ndarray         # max_t ||E^||
    formation_excess: np.ndarray      # (B, R): max_t ||E^||^2 - ||E^(0)||^2 exp(-2 phi_k t)
    c2_observed: np.ndarray           # max_t ||N_d|| (2-21), the run's c_2
    c_e_observed: np.ndarray          # max_t ||x_0 + x^_0||_inf: Lipschitz constant of x^2 used
    explorer_speed_max: np.ndarray    # max_t commanded explorer speed (Assumption 2.7, v_e_max)

    def draw(self, i: int) -> dict[str, float]:
        """The scalars of draw ``i`` (formation_excess expanded by index)."""
        out = {}
        for name, arr in vars(self).items():
            if arr.ndim == 1:
                out[name] = float(arr[i])
            else:
                out.update({f"{name}_{k}": float(v) for k, v in enumerate(arr[i])})
        return out


@dataclass(frozen=True)
class Switching:
    """The switching signals of every draw: ``phi_r`` (T, B), True = a_r (feedback), and
    ``phi_e`` (T, B), True = a_e (relay in communication range), on the time grid ``t``."""

    t: np.ndarray
    phi_r: np.ndarray
    phi_e: np.ndarray

    def events(self, draw: int = 0) -> dict[str, np.ndarray]:
        """Rising / falling edge times of phi_r and phi_e for one draw (seconds)."""
        def edges(flag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            prev = np.concatenate([[False], flag[:-1]])
            return self.t[flag & ~prev], self.t[~flag & prev]
        entries, exits = edges(self.phi_r[:, draw])
        services, losses = edges(self.phi_e[:, draw])
        return {"feedback_region_entry": entries, "feedback_region_exit": exits,
                "service": services, "communication_loss": losses}

    def rising_edges(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Feedback-region entries and services of all draws at once, as ``(draw, t)`` arrays
        sorted by draw, then time."""
        out = {}
        for name, flag in (("feedback_region_entry", self.phi_r), ("service", self.phi_e)):
            rise = flag.copy()
            rise[1:] &= ~flag[:-1]
            draw, k = np.nonzero(rise.T)
            out[name] = (draw, self.t[k])
        return out


def event_time_mae(ours: Mapping[str, Sequence[float]], paper: Mapping[str, Sequence[float]],
                   horizon_s: float) -> float:
    """Mean ``|t_ours - t_paper|`` over the paper's events, paired in order per kind
    (Figure 2-3's entries and services). A paper event the run lacks counts as
    ``horizon_s - t_paper``, the least it can be off by; extra events of the run are ignored."""
    errors = []
    for kind, theirs in paper.items():
        mine = ours.get(kind, ())
        errors += [abs(float(mine[i]) - p) if i < len(mine) else max(horizon_s - p, 0.0)
                   for i, p in enumerate(theirs)]
    return float(np.mean(errors)) if errors else math.nan


@dataclass
class Ch2Record:
    """Full trajectories of a run (time axis first): for figures and the event table."""

    t: np.ndarray         # (T,)
    x: np.ndarray         # (T, B, A, 2) true positions
    xh: np.ndarray        # (T, B, A, 2) estimates
    xd: np.ndarray        # (T, B, A, 2) desired: x_rd, x_0d, x_0d + R(psi) p_i
    p: np.ndarray         # (T, A-2, 2) world-frame formation offsets
    phi_r: np.ndarray     # (T, B) bool, True = a_r (feedback available)
    phi_e: np.ndarray     # (T, B) bool, True = a_e (relay in communication range)
    outbound: np.ndarray  # (T, B) bool, relay on the (2-56) leg

    def errors(self) -> dict[str, np.ndarray]:
        """e, e^, e~ (T, B, A, 2) as (2-3)-(2-5), (2-7)-(2-9); followers' e^ is (2-12)."""
        e = self.x - self.xd
        eh = self.xh - self.xd
        eh[:, :, 2:] = self.xh[:, :, 2:] - self.xh[:, :, 1:2] - self.p[:, None]
        return {"e": e, "e_hat": eh, "e_tilde": self.x - self.xh}

    def events(self, draw: int = 0) -> dict[str, np.ndarray]:
        """Rising / falling edge times of phi_r and phi_e for one draw (seconds)."""
        return Switching(self.t, self.phi_r, self.phi_e).events(draw)


class Ch2Run(NamedTuple):
    """What :func:`simulate` returns: per-draw statistics, the switching signals of every
    draw, and (with ``record``) the full trajectories."""

    stats: Ch2Stats
    switching: Switching
    record: Ch2Record | None


def longest_run(flag: np.ndarray) -> np.ndarray:
    """Length (in steps) of the longest run of True along axis 0 of a (T, B) bool array."""
    idx = np.arange(flag.shape[0], dtype=np.int32)[:, None]
    last_false = np.maximum.accumulate(np.where(flag, np.int32(-1), idx), axis=0)
    return (idx - last_false).max(axis=0)


Disturbance = Callable[[np.ndarray], np.ndarray]
RUNNING_MAXIMA = ("relay_e_loss", "relay_eh_at_exit", "relay_et_at_entry", "leader_eh_at_loss",
                  "leader_et_at_loss", "leader_et_at_service", "leader_e_at_loss", "leader_e_at_service",
                  "leader_e_max", "leader_et_max", "formation_max", "c2_observed", "c_e_observed",
                  "explorer_speed_max")


@dataclass(frozen=True)
class AgentDisturbance:
    """Independent bounded disturbances for every (draw, agent): ``d(t)`` is (T, B, A, 2)."""

    source: SinusoidDisturbance  # B * A rows, row ``b * A + j`` bounded by ``d_bar_j``
    agents: int

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        d = self.source(t)  # (B * A, T, 2)
        return d.reshape(-1, self.agents, t.size, 2).transpose(2, 0, 1, 3)


def agent_disturbance(rng: np.random.Generator, draws: int, bounds: np.ndarray, terms: int = 3,
                      freq_hz: tuple[float, float] = (0.05, 0.5), fill: float = 1.0) -> AgentDisturbance:
    """Seeded sum-of-sinusoid disturbances with ``||d_j(t)|| <= fill * bounds[j]`` (Assumption 2.2)."""
    bounds = np.asarray(bounds, float)
    unit = sinusoid_disturbance(rng, draws * bounds.size, 2, 1.0, terms=terms, freq_hz=freq_hz, fill=fill)
    scale = np.tile(bounds, draws)[:, None]
    scaled = SinusoidDisturbance(unit.amplitude * scale, unit.freq_hz, unit.phase, unit.direction)
    return AgentDisturbance(scaled, bounds.size)


def simulate(prm: Ch2Params, disturbance: Disturbance, draws: int, record: bool = False,
             block_bytes: int = 8 << 20,
             progress: Callable[[Iterable[int]], Iterable[int]] = lambda it: it) -> Ch2Run:
    """Integrate the closed loop with forward Euler on ``t_k = k dt``, k = 0..steps.

    ``disturbance(t)`` maps times (T,) to (T, draws, A, 2) with ``||d_j|| <= d_bar_j``
    (Assumption 2.2); it is evaluated in blocks of about ``block_bytes``. At each step:
    switching signals and resets from the current state, then controls, then one Euler
    step. ``progress`` wraps the step range (a progress bar). Returns the per-draw
    :class:`Ch2Stats`, the switching signals and, with ``record``, the trajectories.
    """
    n, dt, B, N = prm.steps, prm.dt, draws, prm.n_followers
    A = 2 + N
    t = np.arange(n + 1) * dt
    x0d_all, x0d_dot_all = leader_desired(t, prm.a, prm.omega)
    p_all, pdot_all = formation_offsets(t, np.asarray(prm.p_body, float), prm.omega)
    lap = laplacian(np.asarray(prm.adjacency, float))
    center = np.asarray(prm.region_center, float)
    rho2, com2 = prm.region_radius ** 2, prm.R_com ** 2
    turn2 = np.broadcast_to(np.asarray(prm.turn_radius, float) ** 2, (B,))
    k_vrd = np.broadcast_to(np.asarray(prm.k_vrd, float), (B,))[:, None]
    literal = prm.plant_drift == "literal"
    rates = np.asarray(prm.guub_rates, float)
    block = int(max(1, min(n, block_bytes // (B * A * 16))))
    sq = np.add.reduce  # sums over the follower axis, without the ndarray.sum wrapper

    # initial conditions: exact estimates (Assumption 2.6), explorers on their desired paths
    xr = np.broadcast_to(np.asarray(prm.x_r_init, float), (B, 2)).copy()
    xhr, xrd = xr.copy(), xr.copy()
    x0 = np.tile(x0d_all[0], (B, 1))
    xh0 = x0.copy()
    xf = np.tile(x0d_all[0] + p_all[0], (B, 1, 1))
    xhf = xf.copy()
    outbound = np.ones(B, bool)
    fb_prev = np.zeros(B, bool)
    com_prev = np.zeros(B, bool)
    E0_sq = float(((xhf[0] - xh0[0] - p_all[0]) ** 2).sum())
    transient = E0_sq * np.exp(-2 * np.outer(t, rates))  # (T, R)

    # running maxima of squared norms (square roots taken at the end)
    acc = {k: np.full(B, -np.inf) for k in RUNNING_MAXIMA}
    excess = np.full((B, rates.size), -np.inf)
    phi_r = np.zeros((n + 1, B), bool)
    phi_e = np.zeros((n + 1, B), bool)
    # per-step snapshots, folded into the maxima one span at a time (the whole run when recording)
    span = n + 1 if record else block
    X, XH = np.empty((span, B, A, 2)), np.empty((span, B, A, 2))
    XRD, XH0D, VF = np.empty((span, B, 2)), np.empty((span, B, 2)), np.empty((span, B, N, 2))
    OUT = np.empty((span, B), bool)

    def runmax(name: str, value_sq: np.ndarray, mask: np.ndarray) -> None:
        np.maximum(acc[name], np.where(mask, value_sq, -np.inf), out=acc[name])

    def fold(name: str, value_sq: np.ndarray) -> None:
        np.maximum(acc[name], value_sq.max(axis=0), out=acc[name])

    def dist2(v: np.ndarray) -> np.ndarray:  # squared planar norm; explicit: a reduce over 2 is slow
        return v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1]

    def observe(k0: int, m: int) -> None:
        """Fold the snapshots of steps k0 .. k0+m-1 into the running maxima."""
        sl = slice(k0, k0 + m)
        xr, x0, xh0, xhf = X[:m, :, 0], X[:m, :, 1], XH[:m, :, 1], XH[:m, :, 2:]
        runmax("relay_e_loss", dist2(xr - XRD[:m]).max(axis=0, initial=-np.inf, where=~phi_r[sl]), True)
        fold("leader_e_max", dist2(x0 - x0d_all[sl, None]))
        fold("leader_et_max", dist2(x0 - xh0))
        E_sq = sq(dist2(xhf - xh0[:, :, None] - p_all[sl, None]), axis=-1)  # ||E^||^2, (2-12) stacked
        fold("formation_max", E_sq)
        np.maximum(excess, (E_sq[:, :, None] - transient[sl, None]).max(axis=0), out=excess)
        N_d = XH0D[:m, :, None] + pdot_all[sl, None]                       # -N_d of (2-21) with f = 0
        fold("c2_observed", sq(dist2(N_d), axis=-1))
        fold("c_e_observed", np.abs(x0 + xh0).max(-1) ** 2)
        fold("explorer_speed_max", np.maximum(dist2(XH0D[:m]), dist2(VF[:m]).max(-1)))

    with np.errstate(over="ignore", invalid="ignore"):
        for k in progress(range(n + 1)):
            x0d, x0d_dot, p = x0d_all[k], x0d_dot_all[k], p_all[k]
            # --- switching signals and reset maps (2.2.3) ---
            fb = dist2(xr - center) <= rho2
            x_r0 = x0 - xr
            r0_sq = dist2(x_r0)
            com = r0_sq <= com2
            turning = outbound & (r0_sq <= turn2)
            if (fb ^ fb_prev).any() or (com ^ com_prev).any() or turning.any():
                entering, leaving = fb & ~fb_prev, fb_prev & ~fb
                serviced, lost = com & ~com_prev, com_prev & ~com
                runmax("relay_et_at_entry", dist2(xr - xhr), entering)
                runmax("relay_e_loss", dist2(xr - xrd), entering)
                to_out = entering & ~outbound
                outbound = outbound | to_out
                xrd = np.where(to_out[:, None], xr, xrd)  # x_rd <- x^_r (= x_r after the reset)
                xhr = reset_relay(xr, xhr, fb)
                outbound = outbound & ~turning
                xrd = np.where(turning[:, None], xhr, xrd)
                runmax("relay_eh_at_exit", dist2(xhr - xrd), leaving)
                runmax("leader_et_at_service", dist2(x0 - xh0), serviced)
                runmax("leader_e_at_service", dist2(x0 - x0d), serviced)
                xh0 = reset_leader(xhr, x_r0, xh0, serviced)
                if prm.follower_reset:
                    xhf = reset_followers(xh0, xf - x0[:, None], xhf, serviced)
                runmax("leader_eh_at_loss", dist2(xh0 - x0d), lost)
                runmax("leader_et_at_loss", dist2(x0 - xh0), lost)
                runmax("leader_e_at_loss", dist2(x0 - x0d), lost)
            elif fb.all():
                xhr = xr  # feedback available: the estimate is the state
            elif fb.any():
                xhr = reset_relay(xr, xhr, fb)
            fb_prev, com_prev = fb, com
            phi_r[k], phi_e[k] = fb, com
            # --- controls (each branch is the np.where of both, without computing the unused one) ---
            if outbound.all():
                xrd_dot = desired_velocity_outbound(xh0, xrd, prm.v_r_max, k_vrd)
            elif not outbound.any():
                xrd_dot = desired_velocity_inbound(center, xrd, prm.v_r_max, k_vrd)
            else:
                xrd_dot = np.where(outbound[:, None],
                                   desired_velocity_outbound(xh0, xrd, prm.v_r_max, k_vrd),
                                   desired_velocity_inbound(center, xrd, prm.v_r_max, k_vrd))
            if not fb.any():
                v_r = relay_control_estimate(xhr - xrd, xrd_dot, prm.k_r_hat)
            else:
                v_r = np.where(fb[:, None], relay_control_feedback(xr - xrd, xrd_dot, prm.k_r, prm.d_r_bar),
                               relay_control_estimate(xhr - xrd, xrd_dot, prm.k_r_hat))
            v0 = leader_control(xh0, x0d, x0d_dot, prm.k_e0_hat)
            xh0_dot = drift_square(xh0) + v0                       # observer (2-11)
            v_f = follower_control(xhf, xh0, p, lap, prm.k_ef_hat)  # (2-19); 2.4: no follower drift
            # --- snapshot at t_k ---
            j = k % span
            X[j, :, 0], X[j, :, 1], X[j, :, 2:] = xr, x0, xf
            XH[j, :, 0], XH[j, :, 1], XH[j, :, 2:] = xhr, xh0, xhf
            XRD[j], XH0D[j], VF[j], OUT[j] = xrd, xh0_dot, v_f, outbound
            if j == span - 1 or k == n:
                observe(k - j, j + 1)
            if k == n:
                break
            # --- one Euler step ---
            if k % block == 0:
                d_block = disturbance(t[k:min(k + block, n)])
            d = d_block[k % block]
            xr = xr + dt * (v_r + d[:, RELAY])
            xhr = xhr + dt * v_r                                   # observer (2-6), f_r = 0
            xrd = xrd + dt * xrd_dot
            plant_drift = drift_square(x0) if literal else drift_square(xh0)
            x0 = x0 + dt * (plant_drift + v0 + d[:, LEADER])     # (2-2)
            xh0 = xh0 + dt * xh0_dot
            xf = xf + dt * (v_f + d[:, 2:])
            xhf = xhf + dt * v_f                                   # observer (2-10), no drift

    roots = {k: np.where(v >= 0, np.sqrt(np.maximum(v, 0.0)), -np.inf) for k, v in acc.items()}
    stats = Ch2Stats(relay_loss_max_s=longest_run(~phi_r) * dt, leader_loss_max_s=longest_run(~phi_e) * dt,
                     formation_excess=excess, **roots)
    switching = Switching(t, phi_r, phi_e)
    if not record:
        return Ch2Run(stats, switching, None)
    xd = np.empty_like(X)
    xd[:, :, 0], xd[:, :, 1], xd[:, :, 2:] = XRD, x0d_all[:, None], (x0d_all[:, None] + p_all)[:, None]
    return Ch2Run(stats, switching,
                  Ch2Record(t=t, x=X, xh=XH, xd=xd, p=p_all, phi_r=phi_r, phi_e=phi_e, outbound=OUT))
