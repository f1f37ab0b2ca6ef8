"""Levenberg-Marquardt training with MATLAB ``trainlm`` conventions (section 4.5).

Each epoch solves ``(J^T J + mu I) dp = -J^T r`` for the training residuals ``r``.
A step that lowers the training MSE is taken and ``mu`` shrinks by ``mu_dec``;
otherwise ``mu`` grows by ``mu_inc`` and the step is re-solved, until ``mu`` exceeds
``mu_max`` (then training stops). Training stops when the training MSE falls below
``goal`` or after ``max_fail`` consecutive epochs without a new best validation MSE;
the parameters with the best validation MSE are returned (as ``trainlm`` does).
``mu`` never shrinks below the smallest normal double (an underflow to 0 would leave a
failed step unable to raise it: the loop would never end). A training whose start MSE
or Jacobian is not finite raises :class:`pipeline.errors.TrainingDiverged`, one line
naming the stage and the key to look at (``LMOptions.key``).

:func:`levenberg_marquardt` is generic (any residual/Jacobian function);
:func:`train_drift_net` applies it to the drift DNN with a random 70/15/15 split;
:func:`train_jobs` runs independent trainings (seeds, cases), one BLAS thread each, in
an optional process pool: the result never depends on the pool.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context

import numpy as np
from scipy.linalg.blas import dsyrk
from threadpoolctl import threadpool_limits

from models.drift import DriftNet, Scaling, flatten, jacobian_scaled, layer_outputs, unflatten
from pipeline.errors import TrainingDiverged

MU_MIN = float(np.finfo(float).tiny)  # the damping's floor


@dataclass(frozen=True)
class LMOptions:
    """trainlm defaults: mu 1e-3, x0.1 / x10, mu_max 1e10, goal, 6 validation failures."""

    goal: float = 1e-3
    mu: float = 1e-3
    mu_dec: float = 0.1
    mu_inc: float = 10.0
    mu_max: float = 1e10
    max_fail: int = 6
    max_epochs: int = 1000
    key: str = "lm"  # the config node of these options ("<stage>.lm"), named by a divergence error


@dataclass(frozen=True)
class LMResult:
    params: np.ndarray
    best_epoch: int
    epochs: int
    stop: str  # "goal" | "validation" | "mu_max" | "max_epochs"
    curve: np.ndarray  # (epochs + 1, 3): train, val, test MSE per epoch (epoch 0 = start)
    mu: np.ndarray  # (epochs + 1,): damping after each epoch
    wall_s: float
    cpu_s: float  # CPU time of this process during the fit


VectorFn = Callable[[np.ndarray], np.ndarray]
EvalFn = Callable[[np.ndarray], tuple[float, float]]


def levenberg_marquardt(
    residuals: VectorFn,
    jacobian: VectorFn,
    p0: np.ndarray,
    options: LMOptions,
    held_out: EvalFn | None = None,
    label: str = "",
) -> LMResult:
    """Minimise ``mean(r(p)^2)``; ``held_out(p) -> (val_mse, test_mse)`` drives early stopping.

    ``jacobian(p)`` is ``dr/dp``; it is evaluated once per accepted step only. ``label``
    names the training in a divergence error (e.g. ``"case A seed 0"``).
    """
    start, cpu = time.perf_counter(), time.process_time()
    p = np.asarray(p0, dtype=float).copy()
    r = residuals(p)
    perf = float(r @ r) / r.size
    mu, fails, stop, epoch = options.mu, 0, "max_epochs", 0
    val, test = held_out(p) if held_out else (np.nan, np.nan)
    first = {"train": perf, **({"validation": val, "test": test} if held_out else {})}
    if not np.isfinite(list(first.values())).all():
        mse = ", ".join(f"{k} {v:g}" for k, v in first.items())
        raise _diverged(options, label, 0, f"start MSE {mse}", "its data are not finite")
    best_val, best_p, best_epoch = val, p.copy(), 0
    curve, mus = [(perf, val, test)], [mu]
    eye = np.eye(p.size)
    while epoch < options.max_epochs:
        if perf < options.goal:
            stop = "goal"
            break
        jac = jacobian(p)
        jj, je = gram(jac), jac.T @ r
        # a non-finite entry of J makes its column's sum of squares, a diagonal entry of
        # J^T J, non-finite (no cancellation among squares): 151 checks instead of J's 10^6
        if not np.isfinite(np.diagonal(jj)).all():
            raise _diverged(options, label, epoch, "the Jacobian is not finite",
                            f"raise {options.key}.mu (now {options.mu:g}) or {options.key}.mu_dec "
                            f"(now {options.mu_dec:g})")
        while mu <= options.mu_max:
            trial = p - np.linalg.solve(jj + mu * eye, je)
            r_new = residuals(trial)
            perf_new = float(r_new @ r_new) / r_new.size
            if perf_new < perf:
                p, r, perf = trial, r_new, perf_new
                mu = max(mu * options.mu_dec, MU_MIN)
                break
            mu *= options.mu_inc
        if mu > options.mu_max:
            stop = "mu_max"
            break
        epoch += 1
        val, test = held_out(p) if held_out else (np.nan, np.nan)
        curve.append((perf, val, test))
        mus.append(mu)
        if held_out is None or val < best_val:
            best_val, best_p, best_epoch, fails = val, p.copy(), epoch, 0
        else:
            fails += 1
            if fails >= options.max_fail:
                stop = "validation"
                break
    if stop == "goal":  # goal met: keep the final parameters
        best_p, best_epoch = p.copy(), epoch
    return LMResult(
        params=best_p,
        best_epoch=best_epoch,
        epochs=epoch,
        stop=stop,
        curve=np.array(curve),
        mu=np.array(mus),
        wall_s=time.perf_counter() - start,
        cpu_s=time.process_time() - cpu,
    )


def _diverged(options: LMOptions, label: str, epoch: int, what: str, fix: str) -> TrainingDiverged:
    where = ", ".join(filter(None, (label, f"epoch {epoch}")))
    return TrainingDiverged(f"{options.key.split('.')[0]}: LM training diverged ({where}: {what}); {fix}")


def gram(jac: np.ndarray) -> np.ndarray:
    """``J^T J`` by BLAS ``syrk`` (half the flops of a general product, symmetric result)."""
    upper = dsyrk(1.0, jac, trans=1)  # the lower triangle stays 0
    return upper + np.triu(upper, 1).T


def split_indices(
    rng: np.random.Generator, n: int, fractions: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random train/validation/test index sets (``dividerand``): 70/15/15 in the paper."""
    perm = rng.permutation(n)
    n_train = int(round(fractions[0] * n))
    n_val = int(round(fractions[1] * n))
    return perm[:n_train], perm[n_train : n_train + n_val], perm[n_train + n_val :]


def train_drift_net(
    net: DriftNet,
    x: np.ndarray,
    y: np.ndarray,
    rng: np.random.Generator,
    options: LMOptions,
    split: tuple[float, float, float] = (0.70, 0.15, 0.15),
    label: str = "",
) -> tuple[DriftNet, LMResult]:
    """Fit ``net`` (its weights are the start point) to ``(x, y)`` in physical units
    (``label`` names the training in a divergence error).

    The input and target scalings are re-fitted to the data first (mapminmax), so the
    MSE, the goal and the curve are in scaled target units.
    """
    net = DriftNet(net.weights, net.biases, net.activations, Scaling.fit(x), Scaling.fit(y))
    ys = net.y_scale.forward(y)
    i_tr, i_va, i_te = split_indices(rng, x.shape[0], split)
    i_out = np.concatenate([i_va, i_te])
    # the scaled inputs are fixed during training; LM evaluates the Jacobian at the point of
    # its last residuals (the accepted step), whose layer outputs are kept for it
    xs_tr, xs_out = net.x_scale.forward(x[i_tr]), net.x_scale.forward(x[i_out])
    ys_tr, ys_out = ys[i_tr], ys[i_out]
    last: dict = {}

    def residuals(p: np.ndarray) -> np.ndarray:
        last["p"], last["outs"] = p, layer_outputs(unflatten(net, p), xs_tr)
        return (last["outs"][-1] - ys_tr).T.ravel()

    def jacobian(p: np.ndarray) -> np.ndarray:
        outs = last["outs"] if last.get("p") is p else None
        return jacobian_scaled(unflatten(net, p), x[i_tr], ys_tr, outs)[1]

    def held_out(p: np.ndarray) -> tuple[float, float]:
        err = (layer_outputs(unflatten(net, p), xs_out)[-1] - ys_out) ** 2
        return float(np.mean(err[: i_va.size])), float(np.mean(err[i_va.size :]))

    result = levenberg_marquardt(residuals, jacobian, flatten(net), options, held_out if i_va.size else None,
                                 label)
    return unflatten(net, result.params), result


@dataclass(frozen=True)
class TrainJob:
    """One :func:`train_drift_net` call; ``rng`` draws its split; ``label`` names it."""

    net: DriftNet
    x: np.ndarray
    y: np.ndarray
    rng: np.random.Generator
    options: LMOptions
    split: tuple[float, float, float] = (0.70, 0.15, 0.15)
    label: str = ""


def run_job(job: TrainJob) -> tuple[DriftNet, LMResult]:
    """Train one job on one BLAS thread (multithreaded BLAS is far slower for these sizes
    on a shared machine, and ``LMResult.wall_s`` is then a single-core time)."""
    with threadpool_limits(1, user_api="blas"):
        return train_drift_net(job.net, job.x, job.y, job.rng, job.options, job.split, job.label)


def train_jobs(jobs: Sequence[TrainJob], pool: Executor | None = None) -> list[tuple[DriftNet, LMResult]]:
    """Every job, in ``pool`` where given (results in job order, identical either way)."""
    if pool is None or len(jobs) < 2:
        return [run_job(j) for j in jobs]
    return list(pool.map(run_job, jobs))


@contextmanager
def job_pool(workers: int, initializer: Callable[[], None] | None = None) -> Iterator[Executor | None]:
    """``workers`` spawned processes for :func:`train_jobs` (None, i.e. in-process, below 2),
    each running ``initializer`` first."""
    if workers < 2:
        yield None
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                             initializer=initializer) as pool:
        yield pool
