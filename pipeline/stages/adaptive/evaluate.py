"""Scoring one batched run of the chapter-4 loop (numpy; no I/O).

Table 4-1 measures each DNN over the interval it was in use (deployment to deployment);
each (seed, case) run gives one row per DNN with the paper-comparable RMSE over the whole
interval, the RMSE after the initial transient (``settle_s``) and the largest ``||e||``
after it, which defines a failed run (``EvaluationConfig``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from models.drift import DriftNet, features
from pipeline.sim import adaptive as sim


def interval_bounds(retrainings: Sequence[sim.Retraining], run: int, rows: int) -> list[int]:
    """Row bounds of the DNN intervals of ``run``: 0, each decision row inside the horizon, ``rows``."""
    decisions = sorted(r.deploy_row for r in retrainings if r.run == run and r.deploy_row < rows)
    return [0, *decisions, rows]


def dnn_rows(
    log: sim.Log, retrainings: Sequence[sim.Retraining], runs: Sequence[tuple[int, str]], settle_s: float
) -> list[dict[str, Any]]:
    """One row per run and DNN: RMSE of e1, e2, e over the interval (time mean of e^2 by the
    trapezoid rule at step resolution), ``rmse_e_settled`` and ``max_e_settled`` over the rows
    starting at or after ``settle_s`` (NaN where none), and whether the DNN was deployed (the
    guard may keep the previous one running)."""
    rows, sample_dt = log.t.size, float(log.t[1] - log.t[0])
    norm = np.linalg.norm(log.e, axis=2)
    settled = log.t >= settle_s - 1e-9
    out = []
    for run, (seed, case) in enumerate(runs):
        bounds = interval_bounds(retrainings, run, rows)
        decided = {r.deploy_row: r.deployed for r in retrainings if r.run == run}
        for j in range(len(bounds) - 1):
            lo, hi = bounds[j], bounds[j + 1]
            e2 = log.e2_mean[lo:hi, run]
            late = np.flatnonzero(settled[lo:hi]) + lo
            out.append(
                {
                    "seed": int(seed),
                    "case": case,
                    "dnn": f"DNN{j + 1}",
                    "t_from_s": round(lo * sample_dt, 9),
                    "t_to_s": round(hi * sample_dt, 9),
                    "deployed": bool(decided.get(lo, True)),
                    "rmse_e1": float(np.sqrt(e2[:, 0].mean())),
                    "rmse_e2": float(np.sqrt(e2[:, 1].mean())),
                    "rmse_e": float(np.sqrt(e2.sum(axis=1).mean())),
                    "rmse_e_settled": float(np.sqrt(log.e2_mean[late, run].sum(axis=1).mean()))
                    if late.size
                    else np.nan,
                    "max_e_settled": float(norm[late, run].max()) if late.size else np.nan,
                }
            )
    return out


def theory(
    log: sim.Log,
    final: Sequence[DriftNet],
    retrainings: Sequence[sim.Retraining],
    runs: Sequence[tuple[int, str]],
    true_drift,
) -> list[dict[str, Any]]:
    """Run-based estimates for (4-12) and Assumption 4.3, per run.

    sigma-bar: sup ||sigma|| = sqrt(L) (tanh features and a bias); W-bar*: the largest
    ||W_hat||_F seen (the ideal weights are unknown; the estimates are the proxy);
    eps-bar: the largest ||f(x) - W_hat^T sigma(Phi_i(x))|| over the last DNN's interval
    (``final[run]``: the network of that interval; the true f is used here only to score).
    """
    out = []
    for run, (seed, case) in enumerate(runs):
        last = interval_bounds(retrainings, run, log.t.size)[-2]
        x, w = log.x[last:, run], log.w_hat[last:, run]
        net = final[run]
        resid = true_drift(x) - np.einsum("tl,tln->tn", features(net, x), w)
        out.append(
            {
                "seed": int(seed),
                "case": case,
                "sigma_bar": float(np.sqrt(net.feature_dim)),
                "W_bar": float(np.linalg.norm(log.w_hat[:, run], axis=(1, 2)).max()),
                "eps_bar": float(np.linalg.norm(resid, axis=1).max()),
                "theta_hat_min": float(log.theta_hat[:, run].min()),
                "projected_steps": int(log.projected[run]),
            }
        )
    return out


def summary_metrics(rows: list[dict[str, Any]], retrain_rows: list[dict[str, Any]], cfg) -> dict[str, float]:
    """Mean over seeds per case and DNN (``A_DNN1_rmse_e``...), sd, failed runs, the DNN
    ordering count and how often the guard kept the running network, per case."""
    out: dict[str, float] = {}
    for case in cfg.cases:
        mine = [r for r in rows if r["case"] == case]
        for dnn in sorted({r["dnn"] for r in mine}):
            vals = [r for r in mine if r["dnn"] == dnn]
            for m in ("rmse_e1", "rmse_e2", "rmse_e", "rmse_e_settled"):
                out[f"{case}_{dnn}_{m}"] = float(np.mean([r[m] for r in vals]))
            out[f"{case}_{dnn}_rmse_e_sd"] = (
                float(np.std([r["rmse_e"] for r in vals], ddof=1)) if len(vals) > 1 else 0.0
            )
        by_seed = {s: [r for r in mine if r["seed"] == s] for s in cfg.seeds}
        out[f"{case}_failed_seeds"] = float(
            sum(failed(rs, cfg.evaluation.fail_error) for rs in by_seed.values())
        )
        out[f"{case}_ordered_seeds"] = float(sum(ordered(rs) for rs in by_seed.values()))
        out[f"{case}_guard_kept"] = float(sum(not r["deployed"] for r in retrain_rows if r["case"] == case))
    return out


def failed(seed_rows: list[dict[str, Any]], fail_error: float) -> bool:
    """A run fails where ``||e||`` after the settle time exceeds ``fail_error`` or is not finite."""
    return any(not np.isfinite(r["rmse_e"]) or r["max_e_settled"] > fail_error for r in seed_rows)


def ordered(seed_rows: list[dict[str, Any]]) -> bool:
    """RMSE e strictly decreases DNN1 > DNN2 > DNN3 (every DNN of the run)."""
    vals = [r["rmse_e"] for r in sorted(seed_rows, key=lambda r: int(r["dnn"][3:]))]
    return len(vals) > 1 and all(a > b for a, b in zip(vals, vals[1:]))
