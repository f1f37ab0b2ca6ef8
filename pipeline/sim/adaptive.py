"""Multi-timescale DNN adaptive tracking control of chapter 4, batched over cases.

Fast timescale (every integration step): the control law (4-8) with
``g_hat = diag(theta_hat)`` (so ``g_hat^+ = g_hat^-1``), the output-layer adaptation
(4-9) and the parameter adaptation (4-10), integrated by forward Euler with a fixed
step (the signum term is discontinuous, so a higher-order scheme buys nothing; the
step's convergence is checked in ``tests/sim/test_adaptive.py``).

Slow timescale (retraining): every ``period`` seconds after a deployment, the inner
layers are retrained on all data measured so far while the loop keeps running with
the old network; the new network (inner layers and output layer) replaces it at the
deploy time ``start + latency``, a deterministic simulation-time event.

Measured retraining data: per sample interval ``T_s``, the state average and the
drift estimate ``(x(t+T_s) - x(t))/T_s - mean(Y(x,u) theta_hat)``, i.e. what a real
system can form from its state measurements and its own control signals; never the
true ``f``.

``theta_hat`` is kept at or above ``theta_min`` (componentwise projection), so
``g_hat`` stays invertible (Assumption 4.3); the log records whether it was active.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from models.drift import ACTIVATIONS, DriftNet, output_weights

# the plant's true drift, written into ``out``: drift(x, out) -> out
DriftFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Gains:
    """(4-8)-(4-10): ``Gamma_W = gamma_w * I_L``, ``Gamma_theta = diag(gamma_theta)``."""

    k: float
    k_s: float
    gamma_w: float
    gamma_theta: np.ndarray
    theta_min: float


def control(
    e: np.ndarray, xd_dot: np.ndarray, f_hat: np.ndarray, theta_hat: np.ndarray, k: float, k_s: float
) -> np.ndarray:
    """(4-8): ``u = g_hat^+ (-k e - k_s sgn(e) + xd' - W_hat^T sigma)``, ``g_hat = diag(theta_hat)``."""
    return (-k * e - k_s * np.sign(e) + xd_dot - f_hat) / theta_hat


def weight_rate(gamma_w: float, sigma: np.ndarray, e: np.ndarray) -> np.ndarray:
    """(4-9): ``W_hat' = Gamma_W sigma e^T`` for ``sigma`` (..., L), ``e`` (..., n) -> (..., L, n)."""
    return gamma_w * sigma[..., :, None] * e[..., None, :]


def theta_rate(gamma_theta: np.ndarray, u: np.ndarray, e: np.ndarray) -> np.ndarray:
    """(4-10): ``theta_hat' = Gamma_theta Y^T e`` with ``Y = diag(u)``."""
    return gamma_theta * u * e


def desired(t: np.ndarray, radius: float, omega: float) -> tuple[np.ndarray, np.ndarray]:
    """``x_d = r [cos wt, sin wt]`` (section 4.5: r = 5, w = 1) and its rate, (T, 2) each."""
    c, s = np.cos(omega * t), np.sin(omega * t)
    return radius * np.stack([c, s], axis=1), radius * omega * np.stack([-s, c], axis=1)


@dataclass
class LoopState:
    """Batched closed-loop state: ``x`` (B, n), ``w_hat`` (B, L, n), ``theta_hat`` (B, n)."""

    x: np.ndarray
    w_hat: np.ndarray
    theta_hat: np.ndarray


class StackedNets:
    """The inner layers of B networks of one architecture, stacked for the fast loop."""

    def __init__(self, nets: Sequence[DriftNet]):
        hidden = range(len(nets[0].weights) - 1)
        self.acts = [ACTIVATIONS[nets[0].activations[i]][0] for i in hidden]
        self.weights = [np.stack([n.weights[i] for n in nets]) for i in hidden]
        self.biases = [np.stack([n.biases[i] for n in nets])[:, None, :] for i in hidden]
        self.x_gain = np.stack([n.x_scale.gain for n in nets])
        self.x_offset = np.stack([n.x_scale.offset for n in nets])
        batch = len(nets)
        self._xs = np.empty((batch, 1, self.x_gain.shape[1]))
        self._h = [np.empty((batch, 1, w.shape[2])) for w in self.weights]

    def replace(self, case: int, net: DriftNet) -> None:
        for i in range(len(self.weights)):
            self.weights[i][case] = net.weights[i]
            self.biases[i][case, 0] = net.biases[i]
        self.x_gain[case] = net.x_scale.gain
        self.x_offset[case] = net.x_scale.offset

    def features_into(self, x: np.ndarray, out: np.ndarray) -> None:
        """The last hidden layer for each case's ``x`` (B, n) into ``out`` (B, L - 1).

        With a trailing 1 this is ``sigma(Phi_i(x))``, as ``models.drift.features``.
        """
        h = self._xs
        np.multiply(x[:, None, :], self.x_gain[:, None, :], out=h)
        h += self.x_offset[:, None, :]
        for w, b, act, z in zip(self.weights, self.biases, self.acts, self._h):
            np.matmul(h, w, out=z)
            z += b
            act(z, out=z)
            h = z
        out[:] = h[:, 0, :]

    def features(self, x: np.ndarray) -> np.ndarray:
        """``sigma(Phi_i(x))`` (B, L)."""
        out = np.ones((x.shape[0], self.weights[-1].shape[2] + 1))
        self.features_into(x, out[:, :-1])
        return out


@dataclass
class Log:
    """Per sample row (every ``steps_per_sample`` steps): t, x, e, u, w_hat, theta_hat
    at the row's first step; the time mean of e^2 over the row (trapezoid rule); the
    measured state rate ``(x(t+dt) - x(t))/dt`` at the row's first step (needs
    ``steps_per_sample >= 2``)."""

    t: np.ndarray
    x: np.ndarray
    e: np.ndarray
    u: np.ndarray
    w_hat: np.ndarray
    theta_hat: np.ndarray
    e2_mean: np.ndarray
    x_rate: np.ndarray
    projected: np.ndarray  # (B,) steps with theta_hat held at theta_min

    @classmethod
    def empty(cls, rows: int, batch: int, n: int, L: int) -> Log:
        z = lambda *s: np.zeros((rows, batch, *s))  # noqa: E731
        return cls(
            t=np.zeros(rows),
            x=z(n),
            e=z(n),
            u=z(n),
            w_hat=z(L, n),
            theta_hat=z(n),
            e2_mean=z(n),
            x_rate=z(n),
            projected=np.zeros(batch, dtype=int),
        )

    def measured_drift(self, rows: int, case: int, theta_hat: np.ndarray) -> np.ndarray:
        """Retraining targets: measured rate minus ``Y(x, u) theta_hat`` (current estimate)."""
        return self.x_rate[:rows, case] - self.u[:rows, case] * theta_hat

    def steady(self, rows: int, case: int, max_error: float, max_error_rate: float) -> np.ndarray:
        """Rows (of the first ``rows``) with ``||e|| <= max_error`` and ``||e'|| <= max_error_rate``.

        Inside transients (the start, a deployment) the data are unreliable: the
        finite-difference rate is off by O(dt e''), and the target's
        ``Y(x,u) theta_tilde`` term carries the transient's large ``u``, so it disagrees
        with the steady data at nearby states. ``e'`` is measured from the logged errors
        of consecutive rows; the last row has no successor and is left out.
        """
        if rows < 2:
            return np.zeros(0, dtype=int)
        e = self.e[:rows, case]
        rate = np.linalg.norm(np.diff(e, axis=0), axis=1) / (self.t[1] - self.t[0])
        return np.flatnonzero((rate <= max_error_rate) & (np.linalg.norm(e[:-1], axis=1) <= max_error))


def run_segment(
    state: LoopState,
    nets: StackedNets,
    drift: DriftFn,
    theta: np.ndarray,
    gains: Gains,
    xd: np.ndarray,
    xd_dot: np.ndarray,
    dt: float,
    steps_per_sample: int,
    row0: int,
    row1: int,
    log: Log,
) -> None:
    """Advance ``state`` over sample rows ``row0 .. row1-1`` (in place), filling ``log``.

    ``xd``/``xd_dot`` are on the step grid (one row past the end); ``drift(x, out)`` is the
    true f and ``theta`` the true diag(g) of (4-19): the plant. Integrator: exponential
    Euler for the tracking error, whose stiff part is the linear feedback ``-a e`` with
    ``a = k theta / theta_hat`` (the plant's own gain, known to the simulator):
    ``e(t+dt) = e + dt phi(a dt) e'``, ``phi(z) = (1 - exp(-z))/z``, exact for the
    decay of the initial error at any step (``phi`` is refreshed once per sample row:
    ``theta_hat`` moves slowly); (4-9) and (4-10) by the trapezoid rule in ``e`` over the
    step (the fast variable; ``sigma`` is taken at the step's start). Every array is
    preallocated: the step is a fixed sequence of in-place numpy calls.
    """
    x, w_hat, th = state.x, state.w_hat, state.theta_hat
    k, k_s, gw, gth, th_min = gains.k, gains.k_s, gains.gamma_w, gains.gamma_theta, gains.theta_min
    batch, n = x.shape
    sigma = np.ones((batch, 1, w_hat.shape[1]))
    sigma_t, hidden = sigma.transpose(0, 2, 1), sigma[:, 0, :-1]
    f_hat, outer = np.empty((batch, 1, n)), np.empty_like(w_hat)
    e, e0, u, x_dot, tmp, dphi, acc_e2 = (np.empty_like(x) for _ in range(7))
    sps = steps_per_sample
    for i in range(row0 * sps, row1 * sps):
        row, first = divmod(i, sps)
        nets.features_into(x, hidden)
        np.matmul(sigma, w_hat, out=f_hat)
        np.subtract(x, xd[i], out=e)
        # (4-8): u = (xd' - W^T sigma - k e - k_s sgn(e)) / theta_hat
        np.sign(e, out=tmp)
        tmp *= k_s
        np.subtract(xd_dot[i], f_hat[:, 0], out=u)
        u -= tmp
        np.multiply(e, k, out=tmp)
        u -= tmp
        u /= th
        drift(x, x_dot)
        np.multiply(u, theta, out=tmp)
        x_dot += tmp
        if first == 0:
            log.t[row] = i * dt
            log.x[row], log.e[row], log.u[row] = x, e, u
            log.w_hat[row], log.theta_hat[row] = w_hat, th
            # phi(a dt) of the exponential-Euler step, refreshed once per sample row
            z = (k * dt) * theta / th
            np.divide(-np.expm1(-z), z, out=dphi)
            dphi *= dt
            np.multiply(e, e, out=acc_e2)
            acc_e2 *= 0.5  # trapezoid rule: half weight on the row's first point
        else:
            np.multiply(e, e, out=tmp)
            acc_e2 += tmp
            if first == 1:  # finite difference of two consecutive state measurements
                log.x_rate[row] = (x - log.x[row]) / dt
        # e(t+dt) = e + dt phi (x' - xd'); x = xd + e
        np.copyto(e0, e)
        np.subtract(x_dot, xd_dot[i], out=tmp)
        tmp *= dphi
        e += tmp
        np.add(xd[i + 1], e, out=x)
        # (4-9): W_hat += dt Gamma_W sigma e^T, e by the trapezoid rule over the step
        np.add(e0, e, out=tmp)
        tmp *= 0.5 * dt * gw
        np.matmul(sigma_t, tmp[:, None, :], out=outer)
        w_hat += outer
        # (4-10): theta_hat += dt Gamma_theta diag(u) e, trapezoid rule; u at the step's end
        # differs from u by its fast part -k (e(t+dt) - e(t)) / theta_hat
        np.subtract(e, e0, out=tmp)
        tmp *= k
        tmp /= th
        np.subtract(u, tmp, out=tmp)
        tmp *= e
        e0 *= u
        tmp += e0
        tmp *= 0.5 * dt * gth
        th += tmp
        if th.min() < th_min:  # projection onto theta_hat >= theta_min
            log.projected += (th < th_min).any(axis=1)
            np.maximum(th, th_min, out=th)
        if first == sps - 1:
            log.e2_mean[row] = (acc_e2 + 0.5 * e * e) / sps


def deploy(state: LoopState, nets: StackedNets, case: int, net: DriftNet) -> None:
    """Swap in a retrained network: its inner layers and its output layer (W_hat)."""
    nets.replace(case, net)
    state.w_hat[case] = output_weights(net)


@dataclass(frozen=True)
class Retraining:
    """One retraining of one case: rows are sample-grid indices."""

    case: int
    iteration: int
    start_row: int
    deploy_row: int
    samples: int
    info: dict


# retrain(case, iteration, current_net, x, f_meas) -> (new_net, info with "wall_s")
RetrainFn = Callable[[int, int, DriftNet, np.ndarray, np.ndarray], tuple[DriftNet, dict]]
# latency(iteration, wall_s) -> simulated seconds from start to deployment
LatencyFn = Callable[[int, float], float]


def closed_loop(
    nets: Sequence[DriftNet],
    state: LoopState,
    drift: DriftFn,
    theta: np.ndarray,
    gains: Gains,
    xd: np.ndarray,
    xd_dot: np.ndarray,
    dt: float,
    steps_per_sample: int,
    period_rows: int,
    retrainings: int,
    retrain: RetrainFn,
    latency: LatencyFn,
    max_error: float = np.inf,
    max_error_rate: float = np.inf,
    progress: Callable = lambda it, **kw: it,
) -> tuple[Log, list[Retraining]]:
    """Run the batched loop over the whole step grid of ``xd`` with the retraining schedule.

    Retraining ``j`` of a case starts ``period_rows`` sample rows after its previous
    deployment (or after t = 0), trains on every steady row measured so far
    (:meth:`Log.steady`), and deploys
    ``latency(j, wall_s)`` seconds later (rounded up to the sample grid, at least one
    row); until then the old network keeps running. Deployments at a row happen before
    starts at that row.
    """
    batch, n = state.x.shape
    rows = xd.shape[0] // steps_per_sample
    log = Log.empty(rows, batch, n, state.w_hat.shape[1])
    stacked = StackedNets(nets)
    current = list(nets)
    next_start = [period_rows if retrainings else rows] * batch
    pending: dict[int, tuple[int, DriftNet]] = {}
    done: list[Retraining] = []
    row = 0
    bar = iter(progress(range(rows), total=rows, desc="closed loop"))
    sample_dt = steps_per_sample * dt
    while row < rows:
        nxt = min([rows, *[s for s in next_start if s > row], *[d for d, _ in pending.values()]])
        run_segment(state, stacked, drift, theta, gains, xd, xd_dot, dt, steps_per_sample, row, nxt, log)
        for _ in range(nxt - row):
            next(bar, None)
        row = nxt
        for case in [c for c, (d, _) in pending.items() if d == row]:
            _, net = pending.pop(case)
            deploy(state, stacked, case, net)
            current[case] = net
            finished = sum(r.case == case for r in done)
            next_start[case] = row + period_rows if finished < retrainings else rows
        for case in range(batch):
            if next_start[case] != row or row >= rows:
                continue
            iteration = sum(r.case == case for r in done) + 1
            use = log.steady(row, case, max_error, max_error_rate)
            target = log.measured_drift(row, case, state.theta_hat[case])[use]
            net, info = retrain(case, iteration, current[case], log.x[use, case], target)
            lag = max(1, int(np.ceil(latency(iteration, info["wall_s"]) / sample_dt - 1e-9)))
            pending[case] = (row + lag, net)
            next_start[case] = rows
            done.append(Retraining(case, iteration, row, row + lag, use.size, info))
    return log, done
