"""Stage ``adaptive``, compute: the chapter-4 loop for cases x seeds in one batch.

Runs every (seed, case) of the config (DNN1 from ``drift_pretrain``) in one batched
closed loop (``pipeline.sim.adaptive``) with retraining by Levenberg-Marquardt on the
measured data; the trainings of one row run in ``runtime.workers`` processes while the
loop goes on (their results are needed only at the deploy row). Writes

- ``loop.npz``: the trajectories of the figure seed (the first of ``seeds``) for every
  case, and ``||e||`` of every run (``e_norm``: rows x seeds x cases);
- ``rmse.json``: per seed, case and DNN (:func:`evaluate.dnn_rows`);
- ``retraining.json``: one row per retraining (times, samples, LM result, guard);
- ``theory.json``: the run-based estimates for (4-12) per seed and case;
- ``pretrain_curve_A.npz``: Figure 4-3's curve (figure seed) and every seed's best
  validation MSE and epoch count.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import numpy as np

from models.drift import DriftNet, net_from_arrays, output_weights
from models.lm import TrainJob, job_pool, run_job
from pipeline.artifacts import load_npz
from pipeline.errors import DataError, DwellError, TrainingDiverged
from pipeline.runtime import die_with_parent
from pipeline.sim import adaptive as sim
from pipeline.sim.vdp import drift
from pipeline.stage import StageContext
from pipeline.stages.adaptive.evaluate import dnn_rows, summary_metrics, theory
from pipeline.stages.adaptive.schema import CASES, AdaptiveConfig
from pipeline.stages.drift_pretrain import seed_prefix


def runs_of(cfg: AdaptiveConfig) -> list[tuple[int, str]]:
    """The batch: (seed, case) pairs, seed-major (run index = seed index * cases + case index)."""
    return [(seed, case) for seed in cfg.seeds for case in cfg.cases]


def load_nets(path: Path, runs: list[tuple[int, str]]) -> list[DriftNet]:
    """DNN1 of every run from ``drift_pretrain``'s ``net_<case>.npz``."""
    files = {case: load_npz(path / f"net_{case}.npz") for case in sorted({c for _, c in runs})}
    nets = []
    for seed, case in runs:
        if f"{seed_prefix(seed)}params" not in files[case]:
            raise DataError(
                f"{path / f'net_{case}.npz'}: no network for seed {seed} (drift_pretrain.seeds "
                "must cover adaptive.seeds)"
            )
        nets.append(net_from_arrays(files[case], seed_prefix(seed)))
    if {n.layers[-1] for n in nets} != {2}:
        raise DataError(f"{path}: networks must output the 2 drift components")
    return nets


def policy_of(cfg: AdaptiveConfig) -> sim.Policy:
    """The slow timescale of ``cfg.retraining`` (latency=paper: the paper's durations)."""
    rt = cfg.retraining
    lag = None
    if rt.latency == "paper":
        lag = tuple(max(1, int(np.ceil((r.end - r.start) / cfg.sample_dt - 1e-9))) for r in rt.reference)
    return sim.Policy(
        period_rows=int(round(rt.period_s / cfg.sample_dt)),
        count=rt.count,
        lag_rows=lag,
        max_error=np.inf if rt.max_error is None else rt.max_error,
        max_error_rate=np.inf if rt.max_error_rate is None else rt.max_error_rate,
        w_hat=rt.deployment.w_hat,
        guard=rt.deployment.guard,
        data=rt.data,
    )


def _retrainer(cfg: AdaptiveConfig, runs: list[tuple[int, str]], pool, tracking) -> sim.RetrainFn:
    """Requests -> thunks; each training's split is seeded by (seed, case letter, iteration)."""
    options, split = cfg.retraining.lm.options("adaptive.retraining.lm"), tuple(cfg.retraining.lm.split)

    def retrain(requests: list[sim.Request]):
        thunks = []
        for req in requests:
            seed, case = runs[req.run]
            label = f"case {case} seed {seed} retraining {req.iteration}"
            if len(req.x) < 2:  # the schema asks for 2 rows per period: the data gate dropped them
                raise DwellError(
                    f"adaptive: {label}: {len(req.x)} sample(s) pass the data gate, LM needs 2 or more; "
                    f"raise adaptive.retraining.max_error (now {cfg.retraining.max_error}) or "
                    f"max_error_rate (now {cfg.retraining.max_error_rate}), or set them to null")
            rng = np.random.default_rng([seed, CASES.index(case), req.iteration])
            job = TrainJob(req.net, req.x, req.f, rng, options, split, label)
            get = pool.submit(run_job, job).result if pool is not None else (lambda job=job: run_job(job))

            def result(get=get, seed=seed, case=case, it=req.iteration):
                net, res = get()
                name = f"retrain_{case}_s{seed}_it{it}"
                for epoch, (tr, va, te) in enumerate(res.curve):
                    tracking.log_metrics(
                        {
                            f"{name}_train_mse": float(tr),
                            f"{name}_val_mse": float(va),
                            f"{name}_test_mse": float(te),
                        },
                        step=epoch,
                    )
                best = res.curve[res.best_epoch]
                return net, {
                    "wall_s": res.wall_s,
                    "cpu_s": res.cpu_s,
                    "epochs": res.epochs,
                    "stop": res.stop,
                    "final_mse": float(best[0]),
                    "val_mse": float(best[1]),
                    "test_mse": float(best[2]),
                }

            thunks.append(result)
        return thunks

    return retrain


@contextlib.contextmanager
def _diverged_names(cfg: AdaptiveConfig, runs: list[tuple[int, str]]):
    """:class:`sim.LoopDiverged` as a one-line :class:`TrainingDiverged` naming the runs and the keys."""
    try:
        yield
    except sim.LoopDiverged as err:
        names = ", ".join(f"case {runs[r][1]} seed {runs[r][0]}" for r in err.runs)
        raise TrainingDiverged(
            f"adaptive: the closed loop diverged by t = {err.t:g} s ({names}: the state is not finite); "
            f"lower adaptive.gains.Gamma_W (now {cfg.gains.Gamma_W:g}) or adaptive.dt (now {cfg.dt:g})"
        ) from None


def simulate(cfg: AdaptiveConfig, nets: list[DriftNet], ctx: StageContext, workers: int = 1):
    """The batched loop of ``cfg`` from DNN1 ``nets`` (one per run): the log, the retrainings,
    the network each run ends with, and ``x_d`` on the sample rows. Trainings run in
    ``workers`` processes (in-process for 1)."""
    runs = runs_of(cfg)
    batch = len(runs)
    gains = sim.Gains(
        k=cfg.gains.k,
        k_s=cfg.gains.k_s,
        gamma_w=cfg.gains.Gamma_W,
        gamma_theta=np.asarray(cfg.gains.Gamma_theta, dtype=float),
        theta_min=cfg.theta_min,
    )
    sps = int(round(cfg.sample_dt / cfg.dt))
    steps = int(round(cfg.horizon_s / cfg.sample_dt)) * sps
    xd, xd_dot = sim.desired(np.arange(steps + 1) * cfg.dt, cfg.radius, cfg.omega)
    state = sim.LoopState(
        x=np.tile(np.asarray(cfg.x0, dtype=float), (batch, 1)),
        w_hat=np.stack([output_weights(n) for n in nets]),
        theta_hat=np.tile(np.asarray(cfg.theta_hat0, dtype=float), (batch, 1)),
    )
    theta = np.diag(np.asarray(cfg.g, dtype=float)).copy()
    ctx.log.info(
        "closed loop: %d seeds x %d cases, retraining in %d process(es)",
        len(cfg.seeds),
        len(cfg.cases),
        workers,
    )
    with job_pool(workers, die_with_parent) as pool, _diverged_names(cfg, runs):
        log, done, final = sim.closed_loop(
            nets,
            state,
            lambda x, out: drift(x, cfg.mu, out),
            theta,
            gains,
            xd,
            xd_dot,
            cfg.dt,
            sps,
            policy_of(cfg),
            _retrainer(cfg, runs, pool, ctx.tracking),
            ctx.progress,
        )
    return log, done, final, xd[::sps]


def _pretrain_curve(path: Path, seeds: list[int], out: Path) -> None:
    """Figure 4-3's data: the figure seed's case-A curve and every seed's best validation MSE."""
    file = path / "curve_A.npz"
    if not file.exists():
        return
    d = load_npz(file)
    p = seed_prefix(seeds[0])
    best = [float(d[f"{seed_prefix(s)}curve"][int(d[f"{seed_prefix(s)}best_epoch"]), 1]) for s in seeds]
    np.savez(
        out / "pretrain_curve_A.npz",
        curve=d[f"{p}curve"],
        best_epoch=d[f"{p}best_epoch"],
        seeds=np.array(seeds),
        best_val=np.array(best),
        epochs=np.array([int(d[f"{seed_prefix(s)}epochs"]) for s in seeds]),
    )


def run(cfg: AdaptiveConfig, ctx: StageContext) -> dict[str, float]:
    runs = runs_of(cfg)
    nets = load_nets(ctx.inputs["drift_pretrain"], runs)
    workers = ctx.runtime.workers_for(len(runs)) if ctx.runtime and cfg.retraining.count else 1
    started, cpu = time.perf_counter(), time.process_time()
    log, done, final, xd = simulate(cfg, nets, ctx, workers)
    wall, main_cpu = time.perf_counter() - started, time.process_time() - cpu
    rows = dnn_rows(log, done, runs, cfg.evaluation.settle_s)
    retrain_rows = [
        {
            "case": runs[r.run][1],
            "iteration": r.iteration,
            "start_s": round(r.start_row * cfg.sample_dt, 9),
            "end_s": round(r.deploy_row * cfg.sample_dt, 9),
            "samples": r.samples,
            **r.info,
            "seed": runs[r.run][0],
            "deployed": r.deployed,
            "guard_mse_running": r.guard_mse_running,
            "guard_mse_new": r.guard_mse_new,
            "guard_slope_change": r.guard_slope_change,
        }
        for r in sorted(done, key=lambda r: (r.run, r.iteration))
    ]
    th = theory(log, final, done, runs, lambda x: drift(x, cfg.mu))
    shape = (log.t.size, len(cfg.seeds), len(cfg.cases))
    fig = slice(0, len(cfg.cases))  # the figure seed's runs
    np.savez(
        ctx.out / "loop.npz",
        t=log.t,
        x=log.x[:, fig],
        e=log.e[:, fig],
        u=log.u[:, fig],
        w_hat=log.w_hat[:, fig],
        theta_hat=log.theta_hat[:, fig],
        xd=xd[: log.t.size],
        e_norm=np.linalg.norm(log.e, axis=2).reshape(shape),
        seeds=np.array(cfg.seeds),
        cases=np.array(cfg.cases),
    )
    _pretrain_curve(ctx.inputs["drift_pretrain"], cfg.seeds, ctx.out)
    for name, data in (("rmse", rows), ("retraining", retrain_rows), ("theory", th)):
        (ctx.out / f"{name}.json").write_text(json.dumps(data, indent=2, sort_keys=True))
    train_cpu = sum(r["cpu_s"] for r in retrain_rows)
    # CPU of the whole computation: this process, plus the trainings where they ran in workers
    total_cpu = main_cpu + (train_cpu if workers > 1 else 0.0)
    ctx.log.info(
        "closed loop: %g s x %d runs in %.1f s wall, %.1f s CPU (%.1f s of it LM retraining, %d process(es))",
        cfg.horizon_s,
        len(runs),
        wall,
        total_cpu,
        train_cpu,
        workers,
    )
    return {
        **summary_metrics(rows, retrain_rows, cfg),
        "stage_loop_wall_s": wall,
        "stage_cpu_s": total_cpu,
        "retrain_cpu_s": train_cpu,
        "realtime_factor": cfg.horizon_s * len(runs) / max(wall, 1e-9),
    }
