"""Multi-timescale DNN adaptive tracking control of chapter 4, batched over runs.

A run is one (seed, case) pair; every array carries the runs on its first axis, so the
cases A/B/C of every seed are one vectorised simulation.

Fast timescale (every integration step): the control law (4-8) with
``g_hat = diag(theta_hat)`` (so ``g_hat^+ = g_hat^-1``), the output-layer adaptation
(4-9) and the parameter adaptation (4-10): :func:`control`, :func:`weight_rate` and
:func:`theta_rate`, which the step of :func:`run_segment` calls in place (the step's
convergence is checked in ``tests/sim/test_adaptive.py``).

Slow timescale (retraining): every ``period`` seconds after a deployment, the inner
layers are retrained on the data measured so far while the loop keeps running with the
old network; the new network is deployed at ``start + latency``, a simulation-time
event (:class:`Policy`). The trainings of one row are handed to the caller at once, and
their results are only needed at the deploy row, so they may run in other processes
while the loop goes on.

Measured retraining data: per sample interval ``T_s``, the state and the drift estimate
``(x(t+dt) - x(t))/dt - Y(x,u) theta_hat``, i.e. what a real system can form from its
state measurements and its own control signals; never the true ``f``.

``theta_hat`` is kept at or above ``theta_min`` (componentwise projection), so
``g_hat`` stays invertible (Assumption 4.3); the log records whether it was active.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from models.drift import ACTIVATIONS, DriftNet, estimate_jacobian, features, output_weights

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
    e: np.ndarray,
    xd_dot: np.ndarray,
    f_hat: np.ndarray,
    theta_hat: np.ndarray,
    k: float,
    k_s: float,
    out: np.ndarray | None = None,
    tmp: np.ndarray | None = None,
) -> np.ndarray:
    """(4-8): ``u = g_hat^+ (-k e - k_s sgn(e) + xd' - W_hat^T sigma)``, ``g_hat = diag(theta_hat)``.

    ``f_hat = W_hat^T sigma``; ``out`` and ``tmp`` (shaped like ``e``) avoid allocation.
    """
    out = np.empty_like(e) if out is None else out
    tmp = np.empty_like(e) if tmp is None else tmp
    np.sign(e, out=tmp)
    tmp *= k_s
    np.subtract(xd_dot, f_hat, out=out)
    out -= tmp
    np.multiply(e, k, out=tmp)
    out -= tmp
    out /= theta_hat
    return out


def weight_rate(
    gamma_w: float, sigma: np.ndarray, e: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """(4-9): ``W_hat' = Gamma_W sigma e^T`` for ``sigma`` (..., L), ``e`` (..., n) -> (..., L, n)."""
    out = np.matmul(sigma[..., :, None], e[..., None, :], out=out)  # batched outer product
    out *= gamma_w
    return out


def theta_rate(
    gamma_theta: np.ndarray, u: np.ndarray, e: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """(4-10): ``theta_hat' = Gamma_theta Y^T e`` with ``Y = diag(u)``."""
    out = np.multiply(u, e, out=out)
    out *= gamma_theta
    return out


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
        self.x_gain = np.stack([n.x_scale.gain for n in nets])[:, None, :]
        self.x_offset = np.stack([n.x_scale.offset for n in nets])[:, None, :]
        batch = len(nets)
        self._xs = np.empty((batch, 1, self.x_gain.shape[2]))
        self._h = [np.empty((batch, 1, w.shape[2])) for w in self.weights]

    def replace(self, run: int, net: DriftNet) -> None:
        """Put ``net``'s inner layers (and input scaling) in place of run ``run``'s."""
        for i in range(len(self.weights)):
            self.weights[i][run] = net.weights[i]
            self.biases[i][run, 0] = net.biases[i]
        self.x_gain[run, 0] = net.x_scale.gain
        self.x_offset[run, 0] = net.x_scale.offset

    def features_into(self, x: np.ndarray, out: np.ndarray) -> None:
        """The last hidden layer for each run's ``x`` (B, n) into ``out`` (B, L - 1).

        With a trailing 1 this is ``sigma(Phi_i(x))``, as ``models.drift.features``.
        """
        h = self._xs
        np.multiply(x[:, None, :], self.x_gain, out=h)
        h += self.x_offset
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

    def measured_drift(self, rows: np.ndarray | slice, run: int, theta_hat: np.ndarray) -> np.ndarray:
        """Retraining targets at ``rows``: measured rate minus ``Y(x, u) theta_hat`` (the estimate
        in use when the targets are formed), i.e. ``f(x) + Y(x,u) theta_tilde`` plus the
        finite-difference error."""
        return self.x_rate[rows, run] - self.u[rows, run] * theta_hat

    def steady(self, row0: int, row1: int, run: int, max_error: float, max_error_rate: float) -> np.ndarray:
        """Rows of ``row0 .. row1-1`` with ``||e|| <= max_error`` and ``||e'|| <= max_error_rate``.

        Inside transients (the start, a deployment) the data are unreliable: the
        finite-difference rate is off by O(dt e''), and the target's
        ``Y(x,u) theta_tilde`` term carries the transient's large ``u``, so it disagrees
        with the steady data at nearby states. ``e'`` is measured from the logged errors
        of consecutive rows; the last row has no successor and is left out.
        """
        if row1 - row0 < 2:
            return np.zeros(0, dtype=int)
        e = self.e[row0:row1, run]
        rate = np.linalg.norm(np.diff(e, axis=0), axis=1) / (self.t[1] - self.t[0])
        keep = (rate <= max_error_rate) & (np.linalg.norm(e[:-1], axis=1) <= max_error)
        return row0 + np.flatnonzero(keep)


class LoopDiverged(ArithmeticError):
    """The state of runs ``runs`` (batch indices) stopped being finite by time ``t`` (s)."""

    def __init__(self, t: float, runs: tuple[int, ...]):
        super().__init__(f"the closed loop diverged by t = {t:g} s (runs {list(runs)})")
        self.t, self.runs = t, runs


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
    true f and ``theta`` the true diag(g) of (4-19): the plant. The controller is
    :func:`control` (4-8); (4-9) and (4-10) are integrated by the trapezoid rule in the
    fast variable ``e`` over the step (:func:`weight_rate` at the step's mean error with
    ``sigma`` at its start; :func:`theta_rate` at both ends, ``u`` at the end differing
    by its fast part ``-k (e(t+dt) - e(t)) / theta_hat``). The tracking error by
    exponential Euler, whose stiff part is the linear feedback ``-a e`` with
    ``a = k theta / theta_hat`` (the plant's own gain, known to the simulator):
    ``e(t+dt) = e + dt phi(a dt) e'``, ``phi(z) = (1 - exp(-z))/z``, exact for the decay
    of the initial error at any step (``phi`` is refreshed once per sample row:
    ``theta_hat`` moves slowly). Every array is preallocated: the step is a fixed
    sequence of in-place numpy calls. At the end of each sample row the state is checked:
    where ``x`` or ``theta_hat`` is no longer finite, :class:`LoopDiverged` is raised (the
    caller silences numpy's overflow warnings, :func:`closed_loop`).
    """
    x, w_hat, th = state.x, state.w_hat, state.theta_hat
    k, k_s, th_min = gains.k, gains.k_s, gains.theta_min
    half_gw, half_gth = 0.5 * dt * gains.gamma_w, 0.5 * dt * gains.gamma_theta
    batch, n = x.shape
    sigma = np.ones((batch, 1, w_hat.shape[1]))
    sigma_flat, hidden = sigma[:, 0, :], sigma[:, 0, :-1]
    f_hat, outer = np.empty((batch, 1, n)), np.empty_like(w_hat)
    e, e0, u, x_dot, tmp, tmp2, dphi, acc_e2 = (np.empty_like(x) for _ in range(8))
    sps = steps_per_sample
    for i in range(row0 * sps, row1 * sps):
        row, first = divmod(i, sps)
        nets.features_into(x, hidden)
        np.matmul(sigma, w_hat, out=f_hat)
        np.subtract(x, xd[i], out=e)
        control(e, xd_dot[i], f_hat[:, 0], th, k, k_s, out=u, tmp=tmp)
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
        # (4-9): W_hat += dt Gamma_W sigma (e(t) + e(t+dt))^T / 2
        np.add(e0, e, out=tmp)
        w_hat += weight_rate(half_gw, sigma_flat, tmp, out=outer)
        # (4-10): theta_hat += dt (Gamma_theta Y^T e (t) + Gamma_theta Y^T e (t+dt)) / 2, with
        # u(t+dt) = u - k (e(t+dt) - e(t)) / theta_hat
        np.subtract(e, e0, out=tmp)
        tmp *= k
        tmp /= th
        np.subtract(u, tmp, out=tmp)
        theta_rate(half_gth, tmp, e, out=tmp2)
        th += tmp2
        th += theta_rate(half_gth, u, e0, out=tmp2)
        if th.min() < th_min:  # projection onto theta_hat >= theta_min
            log.projected += (th < th_min).any(axis=1)
            np.maximum(th, th_min, out=th)
        if first == sps - 1:
            log.e2_mean[row] = (acc_e2 + 0.5 * e * e) / sps
            if not (np.isfinite(x).all() and np.isfinite(th).all()):
                bad = ~(np.isfinite(x).all(axis=1) & np.isfinite(th).all(axis=1))
                raise LoopDiverged((i + 1) * dt, tuple(int(r) for r in np.flatnonzero(bad)))


@dataclass(frozen=True)
class Policy:
    """The slow timescale: when to retrain, on which rows, and how to deploy.

    ``lag_rows[j]`` is the fixed deploy delay of retraining ``j + 1`` in sample rows
    (latency=paper); None deploys after the measured training wall time (``info["wall_s"]``,
    rounded up to the sample grid, at least one row). ``max_error``/``max_error_rate``
    gate the retraining rows (:meth:`Log.steady`; inf: no gate). ``w_hat`` (the estimates
    at a deployment, :func:`deployed_estimates`): ``keep`` leaves W_hat and theta_hat
    continuous (only the inner layers change), ``reset`` sets W_hat to the new network's
    output layer, ``model`` also sets theta_hat back to the estimate its targets were
    formed with. ``guard`` (ours) judges the new network on the rows measured since its
    retraining started, data it never saw (:func:`guard_accepts`): ``none`` deploys it
    always, ``error`` only if the model it deploys explains the measured rates there
    better than the running one, ``slope`` only if it changes the error system's state
    Jacobian there by less than the feedback gain k. ``data`` (the rows a retraining uses):
    ``all`` every row measured so far, ``collection`` only the rows of the collection periods,
    i.e. without those measured while an earlier retraining of the run was in progress (the
    paper's second retraining: "the first 25 seconds and the second 25 seconds").
    """

    period_rows: int
    count: int
    lag_rows: tuple[int, ...] | None = None
    max_error: float = np.inf
    max_error_rate: float = np.inf
    w_hat: str = "reset"
    guard: str = "none"
    data: str = "all"


def training_rows(
    mode: str, rows: np.ndarray, earlier: Sequence[tuple[int, int]]
) -> np.ndarray:
    """The retraining rows among ``rows`` (sample-row indices) for :class:`Policy` ``data``:
    ``all`` keeps them, ``collection`` drops those inside an earlier retraining's
    ``[start, decision)`` row interval of ``earlier``."""
    if mode == "all":
        return rows
    if mode == "collection":
        busy = np.zeros(rows.shape, dtype=bool)
        for start, stop in earlier:
            busy |= (rows >= start) & (rows < stop)
        return rows[~busy]
    raise ValueError(f"unknown retraining data mode {mode!r} (all | collection)")


def deployed_estimates(
    mode: str, w_hat_now: np.ndarray, theta_now: np.ndarray, net: DriftNet, theta_targets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(W_hat, theta_hat)`` right after ``net`` is deployed. ``keep``: both unchanged (the
    paper: only the inner layers change); ``reset``: W_hat becomes ``net``'s output layer;
    ``model``: also theta_hat becomes ``theta_targets``, the estimate ``net``'s targets
    ``x' - Y theta_targets`` were formed with, so the loop runs the pair the retraining
    identified from the data (with ``reset``, theta_hat has moved on while the network
    trained, and the pair no longer matches the measured rates: ``Y (theta_now -
    theta_targets)`` is a step in the modelled rate at the deployment)."""
    if mode == "keep":
        return w_hat_now.copy(), theta_now.copy()
    if mode == "reset":
        return output_weights(net), theta_now.copy()
    if mode == "model":
        return output_weights(net), theta_targets.copy()
    raise ValueError(f"unknown W_hat deployment mode {mode!r} (keep | reset | model)")


def guard_errors(
    running: DriftNet,
    w_running: np.ndarray,
    new: DriftNet,
    w_new: np.ndarray,
    x: np.ndarray,
    target: np.ndarray,
    target_new: np.ndarray | None = None,
) -> tuple[float, float]:
    """MSE of the running and of the new drift estimate ``W^T sigma(Phi(x))`` against
    measured targets (``target_new`` for the new one where its theta_hat differs; NaN where
    there are no rows)."""
    if x.shape[0] == 0:
        return np.nan, np.nan
    target_new = target if target_new is None else target_new
    mse = [
        float(np.mean((features(net, x) @ w - t) ** 2))
        for net, w, t in ((running, w_running, target), (new, w_new, target_new))
    ]
    return mse[0], mse[1]


def slope_change(
    running: DriftNet, w_running: np.ndarray, new: DriftNet, w_new: np.ndarray, x: np.ndarray
) -> float:
    """``max_x lambda_max(sym(J_running(x) - J_new(x)))`` with ``J`` the state Jacobian of the
    drift estimate (NaN where there are no rows).

    Linearised, (4-11) reads ``e' = (df/dx - J - k g g_hat^-1) e``: swapping the estimate
    adds ``J_running - J_new`` to a matrix that the gain k keeps stable. A change whose
    symmetric part exceeds k can make the loop locally unstable although the new network
    fits the data better: data along the tracked circle pin the estimate only along it.
    """
    if x.shape[0] == 0:
        return np.nan
    d = estimate_jacobian(running, w_running, x) - estimate_jacobian(new, w_new, x)
    return float(np.linalg.eigvalsh(0.5 * (d + d.transpose(0, 2, 1))).max())


def guard_accepts(guard: str, k: float, mse_running: float, mse_new: float, slope: float) -> bool:
    """The deployment decision of :class:`Policy` ``guard`` (NaN, i.e. no held-out rows: deploy)."""
    if guard == "none":
        return True
    if guard == "error":
        return not mse_new >= mse_running
    if guard == "slope":
        return not slope >= k
    raise ValueError(f"unknown guard {guard!r} (none | error | slope)")


@dataclass(frozen=True)
class Request:
    """A retraining to run: warm start ``net``, measured ``x`` and drift targets ``f`` formed
    with the estimate ``theta_hat``."""

    run: int
    iteration: int
    net: DriftNet
    x: np.ndarray
    f: np.ndarray
    theta_hat: np.ndarray


@dataclass(frozen=True)
class Retraining:
    """One retraining of one run: rows are sample-grid indices; ``deployed`` is False where the
    guard kept the running network (then ``deploy_row`` is the decision row)."""

    run: int
    iteration: int
    start_row: int
    deploy_row: int
    samples: int
    info: dict
    deployed: bool = True
    guard_mse_running: float = np.nan
    guard_mse_new: float = np.nan
    guard_slope_change: float = np.nan


# retrain(requests) -> one thunk per request; calling it returns (new_net, info with "wall_s").
# The loop calls a thunk only when it needs the result (at the deploy row, or at once for a
# measured latency), so the trainings may run elsewhere meanwhile.
RetrainFn = Callable[[list[Request]], list[Callable[[], tuple[DriftNet, dict]]]]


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
    policy: Policy,
    retrain: RetrainFn,
    progress: Callable = lambda it, **kw: it,
) -> tuple[Log, list[Retraining], list[DriftNet]]:
    """Run the batched loop over the whole step grid of ``xd`` with the retraining schedule.

    Retraining ``j`` of a run starts ``period_rows`` sample rows after its previous
    deployment (or after t = 0) and trains on the rows measured so far that pass the
    gate (:func:`training_rows` of ``policy.data``), with targets formed with the
    ``theta_hat`` of the start row (:meth:`Log.measured_drift`). Until its deploy row the
    old network keeps running. Deployments at a row happen before starts at that row. Returns the log, the
    retrainings and the network each run ends with (the last interval's); raises
    :class:`LoopDiverged` at the first sample row whose state is not finite.
    """
    batch, n = state.x.shape
    rows = xd.shape[0] // steps_per_sample
    log = Log.empty(rows, batch, n, state.w_hat.shape[1])
    stacked = StackedNets(nets)
    current = list(nets)
    next_start = [policy.period_rows if policy.count else rows] * batch
    pending: dict[
        int, tuple[int, Request, int, int, Callable]
    ] = {}  # run -> (deploy, req, start, samples, result)
    done: list[Retraining] = []
    row = 0
    bar = iter(progress(range(rows), total=rows, desc="closed loop"))
    gate = (policy.max_error, policy.max_error_rate)
    while row < rows:
        nxt = min([rows, *[s for s in next_start if s > row], *[p[0] for p in pending.values()]])
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # LoopDiverged says it
            run_segment(state, stacked, drift, theta, gains, xd, xd_dot, dt, steps_per_sample, row, nxt, log)
        for _ in range(nxt - row):
            next(bar, None)
        row = nxt
        for run in sorted(r for r, p in pending.items() if p[0] == row):
            _, req, start, samples, result = pending.pop(run)
            net, info = result()
            w_new, th_new = deployed_estimates(
                policy.w_hat, state.w_hat[run], state.theta_hat[run], net, req.theta_hat
            )
            checks = (np.nan, np.nan, np.nan)  # running MSE, new MSE, slope change
            if policy.guard != "none":
                window = log.steady(start, row, run, *gate)
                x_w = log.x[window, run]
                targets = (log.measured_drift(window, run, th) for th in (state.theta_hat[run], th_new))
                held = (current[run], state.w_hat[run], net, w_new, x_w)
                checks = (*guard_errors(*held, *targets), slope_change(*held))
            accept = guard_accepts(policy.guard, gains.k, *checks)
            if accept:
                stacked.replace(run, net)
                state.w_hat[run], state.theta_hat[run] = w_new, th_new
                current[run] = net
            done.append(Retraining(run, req.iteration, start, row, samples, info, accept, *checks))
            next_start[run] = row + policy.period_rows if req.iteration < policy.count else rows
        starting = [run for run in range(batch) if next_start[run] == row < rows]
        requests = []
        for run in starting:
            iteration = sum(r.run == run for r in done) + 1
            earlier = [(r.start_row, r.deploy_row) for r in done if r.run == run]
            use = training_rows(policy.data, log.steady(0, row, run, *gate), earlier)
            th = state.theta_hat[run].copy()
            target = log.measured_drift(use, run, th)
            requests.append(Request(run, iteration, current[run], log.x[use, run], target, th))
            next_start[run] = rows
        for req, result in zip(requests, retrain(requests) if requests else []):
            if policy.lag_rows is None:  # the deploy row needs the measured wall time: wait for it
                trained = result()
                lag = max(1, int(np.ceil(trained[1]["wall_s"] / (steps_per_sample * dt) - 1e-9)))
                result = functools.partial(tuple, trained)
            else:
                lag = policy.lag_rows[req.iteration - 1]
            pending[req.run] = (row + lag, req, row, req.x.shape[0], result)
    return log, done, current
