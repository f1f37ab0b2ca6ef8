"""Stage ``adaptive``: the multi-timescale DNN adaptive tracking loop of chapter 4.

Runs cases A, B, C (DNN1 from ``drift_pretrain``) in one batched closed loop
(``pipeline.sim.adaptive``) with retraining by Levenberg-Marquardt on the measured
data, and writes ``loop.npz`` (the sampled trajectories), ``retraining.json`` (one row
per retraining), ``rmse.json`` (per case and DNN) and ``theory.json`` (the run's
estimates for the gain condition (4-12)). Its report section carries chapter 4:
Table 4-1, the retraining table, the audit rows and Figures 4-3 to 4-9.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from threadpoolctl import threadpool_limits

from models.drift import DriftNet, features, net_from_arrays, output_weights
from models.lm import train_drift_net
from pipeline import plotting
from pipeline.config import param
from pipeline.errors import DataError
from pipeline.sim import adaptive as sim
from pipeline.sim.vdp import drift
from pipeline.stage import Section, Stage, StageContext, register
from pipeline.stages.drift_pretrain import LMConfig

CASES = ("A", "B", "C")
# ch4_retraining.csv (DESIGN.md columns first, then the LM run's details)
RETRAIN_COLUMNS = ["case", "iteration", "start_s", "end_s", "samples", "final_mse", "wall_s",
                   "epochs", "stop", "val_mse", "test_mse"]
CASE_TITLES = {
    "A": "pre-trained on mu = 10 data",
    "B": "transfer: pre-trained on mu = 1 data",
    "C": "random initial inner weights",
}


@dataclass
class GainsConfig:
    k: float = param(75.0, gt=0, doc="(4-8): k = 75 (section 4.5)")
    k_s: float = param(0.05, ge=0, doc="(4-8): k_s = 0.05; (4-12) asks k_s > 2 sigma W* + eps")
    Gamma_W: float = param(500.0, gt=0, doc="(4-9): Gamma_W = Gamma_W * I_L (paper: 500 I_13)")
    Gamma_theta: list[float] = param([0.1, 0.05], gt=0, doc="(4-10): diag(0.1, 0.05)")


@dataclass
class RetrainTime:
    start: float = 0.0
    end: float = 0.0


@dataclass
class RetrainingConfig:
    period_s: float = param(25.0, gt=0, doc="section 4.5: 25 s of new data between retrainings")
    max_error: float = param(0.2, gt=0, doc="ours: drop data rows where ||e|| exceeds this")
    max_error_rate: float = param(5.0, gt=0, doc="ours: drop data rows where ||e'|| exceeds this (1/s)")
    count: int = param(2, ge=0, doc="section 4.5: two retrainings (DNN2, DNN3)")
    latency: str = "paper"  # paper: the paper's training durations; measured: our wall time
    reference: list[RetrainTime] = field(
        default_factory=lambda: [RetrainTime(25.0, 37.4), RetrainTime(62.4, 68.3)]
    )
    lm: LMConfig = field(default_factory=LMConfig)

    def problems(self):
        if self.latency not in ("paper", "measured"):
            yield "latency", f"must be 'paper' or 'measured' (got {self.latency!r})"
        if self.latency == "paper" and len(self.reference) < self.count:
            yield (
                "reference",
                f"latency=paper needs {self.count} reference durations (got {len(self.reference)})",
            )
        for i, r in enumerate(self.reference):
            if r.end <= r.start:
                yield f"reference.{i}", f"end must be after start (got {r.start} -> {r.end})"


@dataclass
class AdaptiveConfig:
    seed: int = 0
    cases: list[str] = field(default_factory=lambda: list(CASES))
    mu: float = param(10.0, gt=0, doc="(4-18): the simulated system, mu = 10")
    g: list[Any] = field(default_factory=lambda: [[5.0, 0.0], [0.0, 3.0]])  # (4-19), rows
    x0: list[float] = field(default_factory=lambda: [-5.0, 8.0])
    theta_hat0: list[float] = field(default_factory=lambda: [6.0, 6.0])
    theta_min: float = param(0.1, gt=0, doc="ours: projection floor keeping g_hat invertible")
    radius: float = param(5.0, gt=0, doc="x_d = [5 cos t, 5 sin t] (section 4.5)")
    omega: float = param(1.0, gt=0, doc="x_d angular rate, rad/s")
    horizon_s: float = param(100.0, gt=0, doc="Figures 4-4 to 4-9: 100 s")
    dt: float = param(0.002, gt=0, doc="ours: integration step (convergence in tests)")
    sample_dt: float = param(0.01, gt=0, doc="ours: logging / data sampling interval")
    gains: GainsConfig = field(default_factory=GainsConfig)
    retraining: RetrainingConfig = field(default_factory=RetrainingConfig)

    def problems(self):
        for c in self.cases:
            if c not in CASES:
                yield "cases", f"{c!r} is not one of {CASES}"
        if len(set(self.cases)) != len(self.cases) or not self.cases:
            yield "cases", f"must be a non-empty list without repeats (got {self.cases})"
        if len(self.x0) != 2:
            yield "x0", f"must have 2 entries (got {self.x0})"
        if len(self.theta_hat0) != 2:
            yield "theta_hat0", f"must have 2 entries (got {self.theta_hat0})"
        elif any(v == 0 for v in self.theta_hat0):
            yield "theta_hat0", f"a zero entry makes g_hat = diag(theta_hat) singular (got {self.theta_hat0})"
        elif any(v < self.theta_min for v in self.theta_hat0):
            yield "theta_hat0", f"entries must be >= theta_min = {self.theta_min} (got {self.theta_hat0})"
        if len(self.gains.Gamma_theta) != 2:
            yield (
                "gains.Gamma_theta",
                f"needs one positive entry per parameter (q = 2), got {self.gains.Gamma_theta}",
            )
        try:
            gm = np.asarray(self.g, dtype=float)
        except (TypeError, ValueError):
            gm = np.zeros(0)
        if gm.shape != (2, 2) or np.any(gm != np.diag(np.diag(gm))) or np.any(np.diag(gm) == 0):
            yield "g", f"must be an invertible diagonal 2x2 matrix, Y(x,u) = diag(u) (got {self.g})"
        steps = self.sample_dt / self.dt
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 2:
            yield "sample_dt", f"must be an integer multiple >= 2 of dt = {self.dt} (got {self.sample_dt})"
        if self.sample_dt >= self.horizon_s:
            yield "sample_dt", f"must be < horizon_s (got {self.sample_dt})"


# ----------------------------------------------------------------------------- run


def _load_nets(path: Path, cases: list[str]) -> list[DriftNet]:
    nets = []
    for case in cases:
        file = path / f"net_{case}.npz"
        if not file.exists():
            raise DataError(f"{file}: missing (drift_pretrain has no network for case {case})")
        with np.load(file) as arrays:
            nets.append(net_from_arrays(arrays))
    dims = {n.layers[-1] for n in nets}
    if dims != {2}:
        raise DataError(f"{path}: networks must output the 2 drift components (got {sorted(dims)})")
    return nets


def _rmse_rows(log: sim.Log, retrainings: list[sim.Retraining], cases: list[str]) -> list[dict[str, Any]]:
    """RMSE of e1, e2 and e over each interval a DNN was in use (deploy to deploy)."""
    rows = []
    for c, case in enumerate(cases):
        bounds = [
            0,
            *[r.deploy_row for r in retrainings if r.case == c and r.deploy_row < log.t.size],
            log.t.size,
        ]
        for j in range(len(bounds) - 1):
            e2 = log.e2_mean[bounds[j] : bounds[j + 1], c]
            rows.append(
                {
                    "case": case,
                    "dnn": f"DNN{j + 1}",
                    "t_from_s": float(log.t[bounds[j]]),
                    "t_to_s": float(log.t[bounds[j + 1] - 1] + (log.t[1] - log.t[0])),
                    "rmse_e1": float(np.sqrt(e2[:, 0].mean())),
                    "rmse_e2": float(np.sqrt(e2[:, 1].mean())),
                    "rmse_e": float(np.sqrt(e2.sum(axis=1).mean())),
                }
            )
    return rows


def _theory(
    cfg: AdaptiveConfig, log: sim.Log, nets_by_case: list[list[DriftNet]], retrainings: list[sim.Retraining]
) -> dict[str, Any]:
    """Run-based estimates for (4-12) and Assumption 4.3, per case.

    sigma-bar: sup ||sigma|| = sqrt(L) (tanh features and a bias); W-bar*: the largest
    ||W_hat||_F seen (the ideal weights are unknown; the estimates are the proxy);
    eps-bar: the largest ||f(x) - W_hat^T sigma(Phi_i(x))|| over the last DNN's interval.
    """
    out = {}
    for c, case in enumerate(cfg.cases):
        nets = nets_by_case[c]
        last = max(
            [r.deploy_row for r in retrainings if r.case == c and r.deploy_row < log.t.size], default=0
        )
        x, w = log.x[last:, c], log.w_hat[last:, c]
        sig = features(nets[-1], x)
        resid = drift(x, cfg.mu) - np.einsum("tl,tln->tn", sig, w)
        L = nets[-1].feature_dim
        out[case] = {
            "sigma_bar": float(np.sqrt(L)),
            "W_bar": float(np.linalg.norm(log.w_hat[:, c], axis=(1, 2)).max()),
            "eps_bar": float(np.linalg.norm(resid, axis=1).max()),
            "theta_hat_min": float(log.theta_hat[:, c].min()),
            "projected_steps": int(log.projected[c]),
        }
    return out


def run(cfg: AdaptiveConfig, ctx: StageContext) -> dict[str, float]:
    nets = _load_nets(ctx.inputs["drift_pretrain"], cfg.cases)
    theta = np.diag(np.asarray(cfg.g, dtype=float)).copy()
    gains = sim.Gains(
        k=cfg.gains.k,
        k_s=cfg.gains.k_s,
        gamma_w=cfg.gains.Gamma_W,
        gamma_theta=np.asarray(cfg.gains.Gamma_theta, dtype=float),
        theta_min=cfg.theta_min,
    )
    batch = len(cfg.cases)
    sps = int(round(cfg.sample_dt / cfg.dt))
    steps = int(round(cfg.horizon_s / cfg.sample_dt)) * sps
    t = np.arange(steps + 1) * cfg.dt
    xd, xd_dot = sim.desired(t, cfg.radius, cfg.omega)
    state = sim.LoopState(
        x=np.tile(np.asarray(cfg.x0, dtype=float), (batch, 1)),
        w_hat=np.stack([output_weights(n) for n in nets]),
        theta_hat=np.tile(np.asarray(cfg.theta_hat0, dtype=float), (batch, 1)),
    )
    deployed = [[n] for n in nets]
    options, split = cfg.retraining.lm.options(), tuple(cfg.retraining.lm.split)

    def retrain(case: int, iteration: int, net: DriftNet, x: np.ndarray, f: np.ndarray):
        rng = np.random.default_rng([cfg.seed, CASES.index(cfg.cases[case]), iteration])  # per case letter
        start = time.perf_counter()
        with threadpool_limits(1, user_api="blas"):  # one core, as the timing goal asks
            new, res = train_drift_net(net, x, f, rng, options, split)
        wall = time.perf_counter() - start
        deployed[case].append(new)
        best = res.curve[res.best_epoch]
        return new, {
            "wall_s": wall,
            "epochs": res.epochs,
            "stop": res.stop,
            "final_mse": float(best[0]),
            "val_mse": float(best[1]),
            "test_mse": float(best[2]),
        }

    durations = [r.end - r.start for r in cfg.retraining.reference]

    def latency(iteration: int, wall_s: float) -> float:
        return durations[iteration - 1] if cfg.retraining.latency == "paper" else wall_s

    period_rows = int(round(cfg.retraining.period_s / cfg.sample_dt))
    started = time.perf_counter()
    log, done = sim.closed_loop(
        nets,
        state,
        lambda x, out: drift(x, cfg.mu, out),
        theta,
        gains,
        xd,
        xd_dot,
        cfg.dt,
        sps,
        period_rows,
        cfg.retraining.count,
        retrain,
        latency,
        cfg.retraining.max_error,
        cfg.retraining.max_error_rate,
        ctx.progress,
    )
    loop_wall = time.perf_counter() - started
    # a network whose deployment falls past the horizon never ran
    ran = [
        nets_c[: 1 + sum(r.case == c and r.deploy_row < log.t.size for r in done)]
        for c, nets_c in enumerate(deployed)
    ]
    rmse = _rmse_rows(log, done, cfg.cases)
    retrain_rows = [
        {
            "case": cfg.cases[r.case],
            "iteration": r.iteration,
            "start_s": round(r.start_row * cfg.sample_dt, 9),
            "end_s": round(r.deploy_row * cfg.sample_dt, 9),
            "samples": r.samples,
            **r.info,
        }
        for r in done
    ]
    theory = _theory(cfg, log, ran, done)
    np.savez(
        ctx.out / "loop.npz",
        t=log.t,
        x=log.x,
        e=log.e,
        u=log.u,
        w_hat=log.w_hat,
        theta_hat=log.theta_hat,
        e2_mean=log.e2_mean,
        xd=xd[::sps][: log.t.size],
        cases=np.array(cfg.cases),
    )
    curve = ctx.inputs["drift_pretrain"] / "curve_A.npz"
    if curve.exists():  # Figure 4-3 belongs to this chapter's report
        shutil.copyfile(curve, ctx.out / "pretrain_curve_A.npz")
    (ctx.out / "rmse.json").write_text(json.dumps(rmse, indent=2))
    (ctx.out / "retraining.json").write_text(json.dumps(retrain_rows, indent=2))
    (ctx.out / "theory.json").write_text(json.dumps(theory, indent=2, sort_keys=True))
    train_wall = sum(r["wall_s"] for r in retrain_rows)
    ctx.log.info(
        "closed loop: %.1f s simulated x %d cases in %.2f s (%.2f s of it retraining)",
        cfg.horizon_s,
        batch,
        loop_wall,
        train_wall,
    )
    metrics = {f"{r['case']}_{r['dnn']}_{m}": r[m] for r in rmse for m in ("rmse_e1", "rmse_e2", "rmse_e")}
    metrics.update({f"{r['case']}_retrain{r['iteration']}_wall_s": r["wall_s"] for r in retrain_rows})
    metrics.update(
        {
            "loop_wall_s": loop_wall - train_wall,
            "retrain_wall_s": train_wall,
            "realtime_factor": cfg.horizon_s * batch / max(loop_wall - train_wall, 1e-9),
        }
    )
    return metrics


# ----------------------------------------------------------------------------- report


def _paper_table(paper: dict[str, Any]) -> dict[tuple[str, str], list[float]]:
    table = paper.get("ch4", {}).get("table_4_1", {})
    return {(case, dnn): [float(v) for v in vals] for case, row in table.items() for dnn, vals in row.items()}


def _table_4_1(rmse: list[dict], paper: dict[str, Any]) -> pd.DataFrame:
    ref = _paper_table(paper)
    rows = []
    for r in rmse:
        p = ref.get((r["case"], r["dnn"]), [np.nan] * 3)
        rows.append(
            {
                "case": r["case"],
                "dnn": r["dnn"],
                "rmse_e1": r["rmse_e1"],
                "rmse_e2": r["rmse_e2"],
                "rmse_e": r["rmse_e"],
                "paper_rmse_e1": p[0],
                "paper_rmse_e2": p[1],
                "paper_rmse_e": p[2],
                "t_from_s": r["t_from_s"],
                "t_to_s": r["t_to_s"],
            }
        )
    return pd.DataFrame(rows)


def _audit(cfg: AdaptiveConfig, theory: dict[str, Any]) -> pd.DataFrame:
    rows = []
    for case, th in theory.items():
        need = 2 * th["sigma_bar"] * th["W_bar"] + th["eps_bar"]
        rows.append(
            {
                "check": f"ch4 gain condition, case {case}",
                "equation": "(4-12)",
                "value": cfg.gains.k_s,
                "requirement": f"k_s > 2 sigma_bar W_bar* + eps_bar = 2*{th['sigma_bar']:.3g}*"
                f"{th['W_bar']:.4g} + {th['eps_bar']:.4g} = {need:.4g}",
                "holds": bool(cfg.gains.k_s > need),
                "note": "sigma_bar = sqrt(L); W_bar* = max ||W_hat||_F along the run; eps_bar = max "
                "||f - W_hat^T sigma|| over the last DNN's interval (estimates from the run)",
            }
        )
        rows.append(
            {
                "check": f"ch4 g_hat full row rank, case {case}",
                "equation": "Assumption 4.3",
                "value": th["theta_hat_min"],
                "requirement": "min_t min_i theta_hat_i(t) > 0",
                "holds": bool(th["theta_hat_min"] > 0),
                "note": f"projection onto theta_hat_i >= {cfg.theta_min} active for "
                f"{th['projected_steps']} steps",
            }
        )
    rows.append(
        {
            "check": "ch4 gains positive definite",
            "equation": "(4-9), (4-10)",
            "value": min(cfg.gains.Gamma_W, *cfg.gains.Gamma_theta),
            "requirement": "Gamma_W, Gamma_theta > 0",
            "holds": bool(min(cfg.gains.Gamma_W, *cfg.gains.Gamma_theta) > 0),
            "note": "diagonal gains",
        }
    )
    return pd.DataFrame(rows)


def _paper_vs_ours(
    table: pd.DataFrame, retrain: pd.DataFrame, pretrain: dict[str, Any] | None, paper: dict[str, Any]
) -> pd.DataFrame:
    rows = []
    for _, r in table.iterrows():
        for m in ("rmse_e1", "rmse_e2", "rmse_e"):
            rows.append(
                {"quantity": f"Table 4-1 {r['case']} {r['dnn']} {m}", "paper": r[f"paper_{m}"], "ours": r[m]}
            )
    ref = paper.get("ch4", {}).get("retraining", [])
    for _, r in retrain[retrain["case"] == "A"].iterrows():
        if r["iteration"] <= len(ref):
            p = ref[r["iteration"] - 1]
            rows.append(
                {
                    "quantity": f"retraining {r['iteration']} start (s), case A",
                    "paper": p["start"],
                    "ours": r["start_s"],
                }
            )
            rows.append(
                {
                    "quantity": f"retraining {r['iteration']} end (s), case A",
                    "paper": p["end"],
                    "ours": r["end_s"],
                }
            )
            rows.append(
                {
                    "quantity": f"retraining {r['iteration']} training time (s), case A",
                    "paper": p["end"] - p["start"],
                    "ours": r["wall_s"],
                }
            )
    fig = paper.get("ch4", {}).get("pretraining", {})
    if pretrain and fig:
        rows.append(
            {
                "quantity": "Figure 4-3 best validation MSE",
                "paper": fig["best_validation_mse"],
                "ours": pretrain["best_val"],
            }
        )
        rows.append({"quantity": "Figure 4-3 epochs", "paper": fig["epochs"], "ours": pretrain["epochs"]})
    return pd.DataFrame(rows, columns=["quantity", "paper", "ours"])


def _pretrain_curve(artifact: Path) -> dict[str, Any] | None:
    file = artifact / "pretrain_curve_A.npz"
    if not file.exists():
        return None
    with np.load(file) as d:
        curve, best = d["curve"], int(d["best_epoch"])
    return {
        "curve": curve,
        "best_epoch": best,
        "best_val": float(curve[best, 1]),
        "epochs": curve.shape[0] - 1,
    }


def _fig_curve(pre: dict[str, Any]):
    fig, ax = plotting.figure()
    epochs = np.arange(pre["curve"].shape[0])
    for col, (name, color) in enumerate([("train", "b"), ("validation", "g"), ("test", "r")]):
        ax.semilogy(epochs, pre["curve"][:, col], color=color, label=name)
    b = pre["best_epoch"]
    ax.axvline(b, color="g", ls=":", lw=0.8)
    ax.semilogy(
        [b],
        [pre["best_val"]],
        "go",
        mfc="none",
        ms=9,
        label=f"best validation {pre['best_val']:.3g} (epoch {b})",
    )
    ax.set(xlabel="epoch", ylabel="MSE (scaled targets)", title="DNN1 pre-training (case A)")
    ax.legend()
    return fig


def _events(retrain: pd.DataFrame, case: str) -> tuple[list[float], list[float]]:
    rows = retrain[retrain["case"] == case]
    return list(rows["start_s"]), list(rows["end_s"])


def _fig_error(t, e, starts, ends, title):
    fig, ax = plotting.figure()
    ax.plot(t, e[:, 0], label="$e_1$")
    ax.plot(t, e[:, 1], label="$e_2$")
    plotting.event_lines(ax, starts, color="r", label="retraining starts")
    plotting.event_lines(ax, ends, color="k", label="retraining ends (deployed)")
    ax.set(xlabel="time (s)", ylabel="tracking error", title=title)
    lim = max(0.5, 1.5 * float(np.abs(e[t > 1.0]).max()) if (t > 1.0).any() else 0.5)
    ax.set_ylim(-lim, lim)
    ax.legend(fontsize=7, loc="upper right")
    return fig


def _fig_series(t, y, starts, ends, ylabel, title, labels=None):
    fig, ax = plotting.figure()
    ax.plot(t, y, lw=0.8, label=labels)
    plotting.event_lines(ax, starts, color="r", label="retraining starts")
    plotting.event_lines(ax, ends, color="k", label="retraining ends (deployed)")
    ax.set(xlabel="time (s)", ylabel=ylabel, title=title)
    if labels is not None:
        ax.legend(fontsize=6, ncol=2, loc="upper right")
    return fig


def _fig_phase(x, xd, bounds, title):
    fig, ax = plotting.figure(size=(5.0, 5.0))
    ax.plot(xd[:, 0], xd[:, 1], "k--", lw=1.0, label="desired $x_d$")
    for j in range(len(bounds) - 1):
        seg = x[bounds[j] : bounds[j + 1]]
        ax.plot(seg[:, 0], seg[:, 1], lw=0.8, label=f"DNN{j + 1}")
    ax.set(xlabel="$x_1$", ylabel="$x_2$", title=title, aspect="equal")
    ax.legend(fontsize=7)
    return fig


def report(cfg: AdaptiveConfig, artifact: Path, paper: dict[str, Any]) -> Section:
    with np.load(artifact / "loop.npz") as d:
        loop = {k: d[k] for k in d.files}
    rmse = json.loads((artifact / "rmse.json").read_text())
    retrain = pd.DataFrame(json.loads((artifact / "retraining.json").read_text()))
    if retrain.empty:
        retrain = pd.DataFrame(columns=RETRAIN_COLUMNS)
    theory = json.loads((artifact / "theory.json").read_text())
    table = _table_4_1(rmse, paper)
    pre = _pretrain_curve(artifact)
    cases = [str(c) for c in loop["cases"]]
    t = loop["t"]
    figures, captions = {}, {}
    if pre is not None:
        figures["fig_4_3"] = _fig_curve(pre)
        captions["fig_4_3"] = (
            f"Figure 4-3: DNN1 pre-training MSE per LM epoch (case A); best validation MSE "
            f"{pre['best_val']:.3g} at epoch {pre['best_epoch']} (paper: 0.00093357, 535 epochs)."
        )
    names = {"A": ("fig_4_4", "fig_4_7"), "B": ("fig_4_8a", "fig_4_9a"), "C": ("fig_4_8b", "fig_4_9b")}
    for c, case in enumerate(cases):
        starts, ends = _events(retrain, case)
        bounds = [0, *[int(round(s / cfg.sample_dt)) for s in ends if s < t[-1]], t.size]
        err_name, phase_name = names[case]
        figures[err_name] = _fig_error(t, loop["e"][:, c], starts, ends, f"Tracking error, case {case}")
        captions[err_name] = (
            f"Tracking error, case {case} ({CASE_TITLES[case]}); red dashed: retraining "
            "starts, black dashed: new DNN deployed."
        )
        if case == "A":
            w = loop["w_hat"][:, c].reshape(t.size, -1)
            figures["fig_4_5"] = _fig_series(
                t, w, starts, ends, "output-layer weight estimate", "Output-layer weights $\\hat W$, case A"
            )
            captions["fig_4_5"] = "Figure 4-5: the entries of W_hat (4-9); each deployment resets them."
            figures["fig_4_6"] = _fig_series(
                t,
                loop["u"][:, c],
                starts,
                ends,
                "control input u",
                "Control input (4-8), case A",
                labels=["$u_1$", "$u_2$"],
            )
            captions["fig_4_6"] = "Figure 4-6: the control input (4-8), case A."
        figures[phase_name] = _fig_phase(loop["x"][:, c], loop["xd"], bounds, f"Phase plot, case {case}")
        captions[phase_name] = f"Phase plot, case {case}: one trace per DNN in use, desired circle dashed."
    retrain_table = retrain[RETRAIN_COLUMNS]
    ordered = {case: bool((g["rmse_e"].diff().dropna() < 0).all()) for case, g in table.groupby("case")}
    beats = int((table["rmse_e"] <= table["paper_rmse_e"]).sum())
    summary = {
        "table_4_1": {f"{r.case}_{r.dnn}_rmse_e": r.rmse_e for r in table.itertuples()},
        "dnn_order_holds": ordered,
        "rows_at_or_below_paper": beats,
        "retraining_wall_s": {f"{r.case}_{r.iteration}": r.wall_s for r in retrain.itertuples()},
    }
    md = (
        f"Cases A, B, C run with the paper's gains (k = {cfg.gains.k:g}, k_s = {cfg.gains.k_s:g}, "
        f"Gamma_W = {cfg.gains.Gamma_W:g} I, Gamma_theta = diag{tuple(cfg.gains.Gamma_theta)}) for "
        f"{cfg.horizon_s:g} s, step {cfg.dt:g} s, retraining latency `{cfg.retraining.latency}`. "
        f"RMSE e decreases DNN1 > DNN2 > DNN3 in cases: "
        f"{', '.join(k for k, v in ordered.items() if v) or 'none'}; ours is at or below the paper's "
        f"RMSE e in {beats} of {len(table)} rows. Retraining uses measured data (finite-difference state "
        "rate minus Y(x,u) theta_hat), never the true f."
    )
    captions.update(
        {
            "table_4_1": "Table 4-1: RMSE of the tracking error over the interval each DNN was in use.",
            "ch4_retraining": "Retrainings: start, deployment (end), samples, final training MSE, "
            "measured single-core LM wall time.",
        }
    )
    return Section(
        chapter=4,
        title="Multi-timescale DNN adaptive control",
        markdown=md,
        tables={"table_4_1": table, "ch4_retraining": retrain_table},
        figures=figures,
        captions=captions,
        audit=_audit(cfg, theory),
        paper_vs_ours=_paper_vs_ours(table, retrain, pre, paper),
        summary=summary,
        deviations=("ch4.md",),
    )


STAGE = register(
    Stage(
        name="adaptive",
        schema=AdaptiveConfig,
        run=run,
        inputs=("drift_pretrain",),
        version="2",
        report=report,
        description="ch. 4 closed loop, cases A/B/C, with retraining",
    )
)
