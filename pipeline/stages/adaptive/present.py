"""Stage ``adaptive``, presentation: chapter 4's report section.

Table 4-1 over the seeds (mean, sd, median, the first seed's value, failed seeds, the
closeness |log(ours/paper)|), the retraining table, the audit rows (each says whether
it can fail), paper-vs-ours with the kind of every number, and Figures 4-3 to 4-9 (the
first seed) plus ``fig_4_seeds`` (the spread over seeds).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline import plotting
from pipeline.artifacts import load_npz, read_json
from pipeline.stage import Section
from pipeline.stages.adaptive.evaluate import failed, ordered
from pipeline.stages.adaptive.schema import AdaptiveConfig

# ch4_retraining.csv (DESIGN.md columns first, then the LM run's details, seed and guard)
RETRAIN_COLUMNS = [
    "case",
    "iteration",
    "start_s",
    "end_s",
    "samples",
    "final_mse",
    "wall_s",
    "cpu_s",
    "epochs",
    "stop",
    "val_mse",
    "test_mse",
    "seed",
    "deployed",
    "guard_mse_running",
    "guard_mse_new",
    "guard_slope_change",
]
METRICS = ("rmse_e1", "rmse_e2", "rmse_e")
CASE_TITLES = {
    "A": "pre-trained on mu = 10 data",
    "B": "transfer: pre-trained on mu = 1 data",
    "C": "random initial inner weights",
}
ROUNDING = 0.005  # Table 4-1 prints two decimals


def paper_table(paper: dict[str, Any]) -> dict[tuple[str, str], list[float]]:
    table = paper.get("ch4", {}).get("table_4_1", {})
    return {(case, dnn): [float(v) for v in vals] for case, row in table.items() for dnn, vals in row.items()}


def _sd(values: pd.Series) -> float:
    return float(values.std(ddof=1)) if len(values) > 1 else 0.0


def abs_log_ratio(ours: float, paper: float) -> float:
    """``|log(ours / paper)|``: 0 is a match, log 2 = 0.69 a factor of two either way."""
    return abs(math.log(ours / paper)) if ours > 0 and paper > 0 else math.nan


def table_4_1(rows: pd.DataFrame, paper: dict[str, Any], fail_error: float) -> pd.DataFrame:
    """Per case and DNN over the seeds: the contract columns (means over seeds) and the
    paper's values first, then sd, median, the first seed's values, the RMSE after the
    initial transient, failed seeds and the closeness to the paper."""
    ref = paper_table(paper)
    first = int(rows["seed"].iloc[0])
    out = []
    for (case, dnn), g in rows.groupby(["case", "dnn"], sort=True):
        p = ref.get((case, dnn), [math.nan] * 3)
        f = g[g["seed"] == first].iloc[0]
        bad = ~np.isfinite(g["rmse_e"]) | (g["max_e_settled"] > fail_error)
        out.append(
            {
                "case": case,
                "dnn": dnn,
                **{m: g[m].mean() for m in METRICS},
                **{f"paper_{m}": v for m, v in zip(METRICS, p)},
                **{f"{m}_sd": _sd(g[m]) for m in METRICS},
                "rmse_e_median": g["rmse_e"].median(),
                "first_seed": first,
                **{f"{m}_first": f[m] for m in METRICS},
                "rmse_e_settled": g["rmse_e_settled"].mean(),
                "rmse_e_settled_sd": _sd(g["rmse_e_settled"]),
                "rmse_e_settled_first": f["rmse_e_settled"],
                "seeds": len(g),
                "failed_seeds": int(bad.sum()),
                "deployed_seeds": int(g["deployed"].sum()),
                "seeds_at_or_below_paper": int((g["rmse_e"] <= p[2]).sum()),
                "abs_log_ratio": abs_log_ratio(g["rmse_e"].mean(), p[2]),
                "t_from_s": f["t_from_s"],
                "t_to_s": f["t_to_s"],
            }
        )
    return pd.DataFrame(out)


def per_seed(rows: pd.DataFrame, paper: dict[str, Any], fail_error: float) -> pd.DataFrame:
    """Per seed and case: failed, DNN ordering holds, rows at or below the paper (of 3)."""
    ref = paper_table(paper)
    out = []
    for (seed, case), g in rows.groupby(["seed", "case"], sort=True):
        recs = g.to_dict("records")
        out.append(
            {
                "seed": seed,
                "case": case,
                "failed": failed(recs, fail_error),
                "ordered": ordered(recs),
                "at_or_below": sum(r["rmse_e"] <= ref.get((case, r["dnn"]), [math.nan] * 3)[2] for r in recs),
            }
        )
    return pd.DataFrame(out)


def paper_consistency(paper: dict[str, Any]) -> list[dict[str, Any]]:
    """Per case of the paper's Table 4-1: each printed ``RMSE e`` must be reachable as
    ``sqrt(RMSE e1^2 + RMSE e2^2)`` (exact over one interval) from values that round to the
    printed ones (+- 0.005)."""
    out = []
    ref = paper_table(paper)
    for case in sorted({c for c, _ in ref}):
        misses, worst = [], 0.0
        for dnn in sorted(d for c, d in ref if c == case):
            e1, e2, e = ref[(case, dnn)]
            lo = math.hypot(max(e1 - ROUNDING, 0.0), max(e2 - ROUNDING, 0.0))
            hi = math.hypot(e1 + ROUNDING, e2 + ROUNDING)
            gap = max(lo - (e + ROUNDING), (e - ROUNDING) - hi, 0.0)
            worst = max(worst, gap)
            if gap > 0:
                misses.append(f"{dnn}: {e:g} printed, {e1:g} and {e2:g} imply [{lo:.4f}, {hi:.4f}]")
        out.append(
            {
                "check": f"Table 4-1 ({case}) internal consistency (paper)",
                "equation": "Table 4-1",
                "value": worst,
                "requirement": "RMSE e within rounding of sqrt(RMSE e1^2 + RMSE e2^2) for every DNN",
                "holds": not misses,
                "by_construction": False,
                "note": "; ".join(misses) or "every DNN consistent (value: largest gap beyond rounding)",
            }
        )
    return out


def audit(cfg: AdaptiveConfig, theory: pd.DataFrame, paper: dict[str, Any]) -> pd.DataFrame:
    rows = []
    for case, th in theory.groupby("case", sort=False):
        need = 2 * th["sigma_bar"] * th["W_bar"] + th["eps_bar"]
        worst = th.loc[need.idxmax()]
        rows.append(
            {
                "check": f"ch4 gain condition, case {case}",
                "equation": "(4-12)",
                "value": cfg.gains.k_s,
                "requirement": f"k_s > 2 sigma_bar W_bar* + eps_bar = 2*{worst['sigma_bar']:.3g}*"
                f"{worst['W_bar']:.4g} + {worst['eps_bar']:.4g} = {need.max():.4g} "
                f"(worst of {len(th)} seeds)",
                "holds": bool(cfg.gains.k_s > need.max()),
                "by_construction": False,
                "note": "sigma_bar = sqrt(L); W_bar* = max ||W_hat||_F along the run; eps_bar = max "
                "||f - W_hat^T sigma|| over the last DNN's interval (estimates from the run; smallest "
                f"over seeds {need.min():.4g})",
            }
        )
        rows.append(
            {
                "check": f"ch4 g_hat full row rank, case {case}",
                "equation": "Assumption 4.3",
                "value": float(th["theta_hat_min"].min()),
                "requirement": "min_t min_i theta_hat_i(t) > 0",
                "holds": bool(th["theta_hat_min"].min() > 0),
                "by_construction": True,
                "note": f"holds by the projection theta_hat_i >= theta_min = {cfg.theta_min} (ours)",
            }
        )
        rows.append(
            {
                "check": f"ch4 (4-10) unmodified (projection never active), case {case}",
                "equation": "(4-10)",
                "value": int(th["projected_steps"].sum()),
                "requirement": "0 steps with theta_hat held at theta_min",
                "holds": bool(th["projected_steps"].sum() == 0),
                "by_construction": False,
                "note": f"summed over {len(th)} seeds",
            }
        )
    rows.append(
        {
            "check": "ch4 gains positive definite",
            "equation": "(4-9), (4-10)",
            "value": min(cfg.gains.Gamma_W, *cfg.gains.Gamma_theta),
            "requirement": "Gamma_W, Gamma_theta > 0",
            "holds": bool(min(cfg.gains.Gamma_W, *cfg.gains.Gamma_theta) > 0),
            "by_construction": True,
            "note": "diagonal gains; positivity is enforced by the config schema",
        }
    )
    rows += paper_consistency(paper)
    return pd.DataFrame(rows)


def paper_vs_ours(
    cfg: AdaptiveConfig,
    table: pd.DataFrame,
    retrain: pd.DataFrame,
    pre: dict[str, Any] | None,
    paper: dict[str, Any],
) -> pd.DataFrame:
    """Table 4-1 (means over seeds), the retraining times of case A and Figure 4-3's numbers.
    Retraining starts follow from the 25 s period, and under latency=paper the ends are the
    paper's durations: inputs echoed back."""
    rows = [
        {
            "quantity": f"Table 4-1 {r['case']} {r['dnn']} {m}",
            "paper": r[f"paper_{m}"],
            "ours": r[m],
            "kind": "measured",
        }
        for _, r in table.iterrows()
        for m in METRICS
    ]
    ref = paper.get("ch4", {}).get("retraining", [])
    timed = "input" if cfg.retraining.latency == "paper" else "measured"
    a = retrain[retrain["case"] == "A"]
    for it, g in a.groupby("iteration"):
        if it > len(ref):
            continue
        p = ref[it - 1]
        start_kind = "input" if it == 1 else timed
        rows += [
            {
                "quantity": f"retraining {it} start (s), case A",
                "paper": p["start"],
                "ours": g["start_s"].mean(),
                "kind": start_kind,
            },
            {
                "quantity": f"retraining {it} end (s), case A",
                "paper": p["end"],
                "ours": g["end_s"].mean(),
                "kind": timed,
            },
            {
                "quantity": f"retraining {it} training time (s), case A, mean of {len(g)} seeds",
                "paper": p["end"] - p["start"],
                "ours": g["wall_s"].mean(),
                "kind": "measured",
            },
        ]
    fig = paper.get("ch4", {}).get("pretraining", {})
    if pre and fig:
        n = len(pre["seeds"])
        rows += [
            {
                "quantity": f"Figure 4-3 best validation MSE, mean of {n} seeds",
                "paper": fig["best_validation_mse"],
                "ours": float(np.mean(pre["best_val_all"])),
                "kind": "measured",
            },
            {
                "quantity": f"Figure 4-3 epochs, mean of {n} seeds",
                "paper": fig["epochs"],
                "ours": float(np.mean(pre["epochs_all"])),
                "kind": "measured",
            },
        ]
    return pd.DataFrame(rows, columns=["quantity", "paper", "ours", "kind"])


def _pretrain_curve(artifact: Path) -> dict[str, Any] | None:
    file = artifact / "pretrain_curve_A.npz"
    if not file.exists():
        return None
    d = load_npz(file)
    best = int(d["best_epoch"])
    return {
        "curve": d["curve"],
        "best_epoch": best,
        "best_val": float(d["curve"][best, 1]),
        "epochs": d["curve"].shape[0] - 1,
        "seeds": d["seeds"],
        "best_val_all": d["best_val"],
        "epochs_all": d["epochs"],
    }


# ----------------------------------------------------------------------------- figures


def _event_legend(fig, ax, ncol: int = 4) -> None:
    """Every labelled artist of ``ax`` in one legend below the axes (never over the data)."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=ncol, fontsize=7, frameon=False)


def _fig_curve(pre: dict[str, Any], seed: int):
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
    ax.set(xlabel="epoch", ylabel="MSE (scaled targets)", title=f"DNN1 pre-training (case A, seed {seed})")
    ax.legend()
    return fig


def _events(retrain: pd.DataFrame, case: str, seed: int) -> tuple[list[float], list[float]]:
    rows = retrain[(retrain["case"] == case) & (retrain["seed"] == seed)]
    return list(rows["start_s"]), list(rows["end_s"])


def _fig_error(t, e, starts, ends, title, settle_s):
    """Tracking error at the scale of the steady state, the initial transient in an inset."""
    fig, ax = plotting.figure(size=(6.4, 4.4))
    ax.plot(t, e[:, 0], lw=0.8, label="$e_1$")
    ax.plot(t, e[:, 1], lw=0.8, label="$e_2$")
    plotting.event_lines(ax, starts, color="r", label="retraining starts")
    plotting.event_lines(ax, ends, color="k", label="retraining ends (deployed)")
    late = t >= max(settle_s, t[1])
    lim = 3.0 * max(float(np.abs(e[late]).max()), 1e-3) if late.any() else 1.0
    ax.set_ylim(-lim, lim)  # data within lim / 3: the top band is free for the inset
    ax.set(xlabel="time (s)", ylabel="tracking error", title=title)
    # the inset sits above the data (y > lim / 3) and right of the last event (68.3 s of 100 s)
    inset = ax.inset_axes([0.72, 0.7, 0.26, 0.27])
    early = t <= 2.0 * max(settle_s, 0.5)
    inset.plot(t[early], e[early, 0], lw=0.8)
    inset.plot(t[early], e[early, 1], lw=0.8)
    inset.text(0.96, 0.92, "initial transient", transform=inset.transAxes, ha="right", va="top", fontsize=6)
    inset.set_xlabel("time (s)", fontsize=6, labelpad=1)
    inset.tick_params(labelsize=6)
    _event_legend(fig, ax)
    return fig


def _fig_series(t, y, starts, ends, ylabel, title, labels=None):
    fig, ax = plotting.figure(size=(6.4, 4.4))
    lines = ax.plot(t, y, lw=0.8)
    if labels is not None:
        for line, label in zip(lines, labels):
            line.set_label(label)
    plotting.event_lines(ax, starts, color="r", label="retraining starts")
    plotting.event_lines(ax, ends, color="k", label="retraining ends (deployed)")
    ax.set(xlabel="time (s)", ylabel=ylabel, title=title)
    _event_legend(fig, ax)
    return fig


def _fig_phase(x, xd, bounds, title):
    fig, ax = plotting.figure(size=(5.0, 5.4))
    ax.plot(xd[:, 0], xd[:, 1], "k--", lw=1.0, label="desired $x_d$")
    for j in range(len(bounds) - 1):
        seg = x[bounds[j] : bounds[j + 1]]
        ax.plot(seg[:, 0], seg[:, 1], lw=0.8, label=f"DNN{j + 1}")
    ax.set(xlabel="$x_1$", ylabel="$x_2$", title=title, aspect="equal")
    _event_legend(fig, ax)
    return fig


def _fig_seeds(rows: pd.DataFrame, loop: dict[str, Any], paper: dict[str, Any], fail_error: float):
    """Top: RMSE e per DNN for every seed (first seed ringed), the paper's value; bottom:
    ||e||(t) over the seeds (median and pointwise max) with the failure threshold."""
    ref = paper_table(paper)
    cases = [str(c) for c in loop["cases"]]
    fig, axes = plotting.figure(2, len(cases), size=(3.2 * len(cases), 6.0), squeeze=False)
    first = int(rows["seed"].iloc[0])
    rng = np.random.default_rng(0)  # jitter only
    for c, case in enumerate(cases):
        ax = axes[0, c]
        g = rows[rows["case"] == case]
        dnns = sorted(g["dnn"].unique())
        for j, dnn in enumerate(dnns):
            v = g[g["dnn"] == dnn]
            at = j + rng.uniform(-0.15, 0.15, len(v))
            ax.scatter(at, v["rmse_e"], s=12, color="C0", alpha=0.7, label="seeds" if j == 0 else None)
            mine = (v["seed"] == first).to_numpy()
            ax.scatter(
                at[mine],
                v["rmse_e"][mine],
                s=60,
                facecolors="none",
                edgecolors="k",
                label=f"seed {first}" if j == 0 else None,
            )
            if (case, dnn) in ref:
                ax.scatter(
                    [j], [ref[(case, dnn)][2]], marker="x", s=50, color="r", label="paper" if j == 0 else None
                )
        ax.set_yscale("log")
        ax.set_xticks(range(len(dnns)), dnns)
        ax.set(title=f"case {case}", ylabel="RMSE e" if c == 0 else None)
        ax2 = axes[1, c]
        en = loop["e_norm"][:, :, c]
        ax2.semilogy(loop["t"], np.median(en, axis=1), lw=0.8, color="C0", label="median over seeds")
        ax2.semilogy(loop["t"], en.max(axis=1), lw=0.6, color="C3", label="max over seeds")
        ax2.axhline(fail_error, color="k", ls=":", lw=0.8, label="failure threshold")
        ax2.set(xlabel="time (s)", ylabel="||e||" if c == 0 else None)
    handles = {lab: h for ax in axes.ravel() for h, lab in zip(*ax.get_legend_handles_labels())}
    fig.legend(
        list(handles.values()),
        list(handles.keys()),
        loc="outside lower center",
        ncol=6,
        fontsize=7,
        frameon=False,
    )
    return fig


# ----------------------------------------------------------------------------- section


def _narrative(cfg: AdaptiveConfig, seeds, table, retrain, fails, order, kept, by_seed, closeness) -> str:
    """The section's prose: the run, the design and how it was chosen, the seed statistics."""
    rt, n, rows = cfg.retraining, len(seeds), len(table)
    gate = (
        "none"
        if rt.max_error is None and rt.max_error_rate is None
        else f"||e|| <= {rt.max_error}, ||de/dt|| <= {rt.max_error_rate}"
    )
    guard = f"`{rt.deployment.guard}`"
    if rt.deployment.guard != "none":
        guard += f" (kept the running DNN in {sum(kept.values())} of {len(retrain)} retrainings)"
    settled = ", ".join(
        f"{r.case} {r.rmse_e_settled:.3g}" for r in table[table["dnn"] == "DNN1"].itertuples()
    )
    at_or_below = int((table["rmse_e"] <= table["paper_rmse_e"]).sum())
    g = cfg.gains
    seed_list, tuning = ", ".join(str(s) for s in seeds), ", ".join(str(s) for s in cfg.tuning_seeds)
    parts = [
        f"Cases A, B, C x {n} {cfg.role} seeds ({seed_list}) in one batched loop with the paper's",
        f"gains (k = {g.k:g}, k_s = {g.k_s:g}, Gamma_W = {g.Gamma_W:g} I, Gamma_theta =",
        f"diag{tuple(g.Gamma_theta)}), {cfg.horizon_s:g} s, step {cfg.dt:g} s, retraining",
        f"latency `{rt.latency}`. Retraining design, chosen on the tuning seeds ({tuning}),",
        f"never on these (docs/deviations/ch4.md): LM goal {rt.lm.goal:g}, data gate {gate},",
        f"W_hat at deployment `{rt.deployment.w_hat}`, guard {guard}, retraining data `{rt.data}`.",
        "Retraining targets are",
        "measured (finite-difference state rate minus Y(x,u) theta_hat), never the true f.\n\n"
        f"Failed seeds (max ||e|| after {cfg.evaluation.settle_s:g} s above",
        f"{cfg.evaluation.fail_error:g}): " + ", ".join(f"{c} {v} of {n}" for c, v in fails.items()) + ".",
        "RMSE e decreases DNN1 > DNN2 > DNN3 in: "
        + ", ".join(f"{c} {v} of {n} seeds" for c, v in order.items())
        + ".",
        f"Against the paper: the mean over seeds is at or below the paper's RMSE e in {at_or_below}",
        f"of {rows} rows; per seed {int(by_seed.min())} to {int(by_seed.max())} of {rows} (at least",
        f"8 of 9 in {int((by_seed >= 8).sum())} of {n} seeds). Closeness: median |log(ours/paper)|",
        f"over the {rows} rows {closeness:.2f} (a factor {math.exp(closeness):.1f}). DNN1's RMSE",
        f"is mostly its initial transient from e(0) = [-10, 8]: after {cfg.evaluation.settle_s:g} s",
        f"it is {settled} (column `rmse_e_settled`).",
    ]
    return " ".join(parts)


def report(cfg: AdaptiveConfig, artifact: Path, paper: dict[str, Any]) -> Section:
    loop = load_npz(artifact / "loop.npz")
    rows = pd.DataFrame(read_json(artifact / "rmse.json"))
    retrain = pd.DataFrame(read_json(artifact / "retraining.json"))
    if retrain.empty:
        retrain = pd.DataFrame(columns=RETRAIN_COLUMNS)
    theory = pd.DataFrame(read_json(artifact / "theory.json"))
    fail = cfg.evaluation.fail_error
    table = table_4_1(rows, paper, fail)
    seeds = per_seed(rows, paper, fail)
    pre = _pretrain_curve(artifact)
    cases = [str(c) for c in loop["cases"]]
    first = int(loop["seeds"][0])
    t = loop["t"]
    figures, captions = {}, {}
    if pre is not None:
        figures["fig_4_3"] = _fig_curve(pre, first)
        captions["fig_4_3"] = (
            f"Figure 4-3: DNN1 pre-training MSE per LM epoch (case A, seed {first}); best "
            f"validation MSE {pre['best_val']:.3g} at epoch {pre['best_epoch']} (paper: "
            "0.00093357, 535 epochs)."
        )
    names = {"A": ("fig_4_4", "fig_4_7"), "B": ("fig_4_8a", "fig_4_9a"), "C": ("fig_4_8b", "fig_4_9b")}
    for c, case in enumerate(cases):
        starts, ends = _events(retrain, case, first)
        bounds = [0, *[int(round(s / cfg.sample_dt)) for s in ends if s < t[-1]], t.size]
        err_name, phase_name = names[case]
        figures[err_name] = _fig_error(
            t,
            loop["e"][:, c],
            starts,
            ends,
            f"Tracking error, case {case}, seed {first}",
            cfg.evaluation.settle_s,
        )
        captions[err_name] = (
            f"Tracking error, case {case} ({CASE_TITLES[case]}), seed {first}; red dashed: "
            "retraining starts, black dashed: new DNN ready (deployed unless the guard kept the "
            "running one); inset: the initial transient at full scale."
        )
        if case == "A":
            w = loop["w_hat"][:, c].reshape(t.size, -1)
            figures["fig_4_5"] = _fig_series(
                t,
                w,
                starts,
                ends,
                "output-layer weight estimate",
                f"Output-layer weights $\\hat W$, case A, seed {first}",
            )
            captions["fig_4_5"] = (
                f"Figure 4-5: the entries of W_hat (4-9); at a deployment W_hat is "
                f"`{cfg.retraining.deployment.w_hat}` (keep: continuous; reset: the new "
                "network's output layer; model: that, and theta_hat set back to the estimate "
                "its targets were formed with)."
            )
            figures["fig_4_6"] = _fig_series(
                t,
                loop["u"][:, c],
                starts,
                ends,
                "control input u",
                f"Control input (4-8), case A, seed {first}",
                labels=["$u_1$", "$u_2$"],
            )
            captions["fig_4_6"] = "Figure 4-6: the control input (4-8), case A."
        figures[phase_name] = _fig_phase(
            loop["x"][:, c], loop["xd"], bounds, f"Phase plot, case {case}, seed {first}"
        )
        captions[phase_name] = f"Phase plot, case {case}: one trace per DNN interval, desired circle dashed."
    figures["fig_4_seeds"] = _fig_seeds(rows, loop, paper, fail)
    captions["fig_4_seeds"] = (
        f"Table 4-1 over {len(loop['seeds'])} seeds: RMSE e per DNN (dots; seed {first} "
        "ringed; red x: the paper), and ||e|| over time (median and pointwise max over the "
        f"seeds) against the failure threshold {fail:g}."
    )
    retrain_table = retrain.reindex(columns=RETRAIN_COLUMNS)
    n_seeds = len(loop["seeds"])
    at_or_below = int((table["rmse_e"] <= table["paper_rmse_e"]).sum())
    by_seed = seeds.groupby("seed")["at_or_below"].sum()
    closeness = float(table["abs_log_ratio"].median())
    fails = {case: int(g["failed"].sum()) for case, g in seeds.groupby("case")}
    order = {case: int(g["ordered"].sum()) for case, g in seeds.groupby("case")}
    kept = {case: int((~retrain[retrain["case"] == case]["deployed"].astype(bool)).sum()) for case in cases}
    summary = {
        "seeds": n_seeds,
        "role": cfg.role,
        "table_4_1": {f"{r.case}_{r.dnn}_rmse_e": r.rmse_e for r in table.itertuples()},
        "table_4_1_sd": {f"{r.case}_{r.dnn}_rmse_e": r.rmse_e_sd for r in table.itertuples()},
        "failed_seeds": fails,
        "dnn_order_holds_seeds": order,
        "rows_at_or_below_paper": at_or_below,
        "rows_at_or_below_paper_by_seed": by_seed.astype(int).to_dict(),
        "median_abs_log_ratio": closeness,
        "guard_kept_running": kept,
        "retraining_wall_s_mean": float(retrain["wall_s"].mean()) if len(retrain) else 0.0,
    }
    md = _narrative(cfg, loop["seeds"], table, retrain, fails, order, kept, by_seed, closeness)
    captions.update(
        {
            "table_4_1": (
                f"Table 4-1: RMSE of the tracking error over the interval each DNN was in use; rmse_* are "
                f"means over {n_seeds} seeds (sd, median, the first seed's values, the settled RMSE after "
                f"{cfg.evaluation.settle_s:g} s, failed seeds and |log(mean/paper)| beside them)."
            ),
            "ch4_retraining": "Retrainings per seed: start, deployment decision (end), samples, final "
            "training MSE, measured single-core LM wall time, and whether the new DNN was deployed.",
        }
    )
    return Section(
        chapter=4,
        title="Multi-timescale DNN adaptive control",
        markdown=md,
        tables={"table_4_1": table, "ch4_retraining": retrain_table},
        figures=figures,
        captions=captions,
        audit=audit(cfg, theory, paper),
        paper_vs_ours=paper_vs_ours(cfg, table, retrain, pre, paper),
        summary=summary,
        deviations=("ch4.md",),
    )
