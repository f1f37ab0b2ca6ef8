"""Stage ``vision_loop``, presentation side: "Chapter 3: vision in the loop"."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import plotting
from pipeline.artifacts import load_npz, read_json, read_parquet
from pipeline.stage import Section
from pipeline.stages.nonholonomic.compute import HOLD_TOL, draw_ratios
from pipeline.stages.nonholonomic.params import bound_params
from pipeline.stages.nonholonomic.present import draw_regions
from pipeline.stages.vision_loop.measure import Combo
from pipeline.stages.vision_loop.schema import VisionLoopConfig
from pipeline.stages.vision_loop.tables import BOUNDS, MEAN_ROW, in_loop_errors, interval_ordinals, lost

STYLE = {"truth": "tab:green", "atloc": "tab:red", "posenet": "tab:blue", "noisy_truth": "tab:purple"}


def shown(combos: list[Combo]) -> list[int]:
    """The combinations the per-draw figures show: with several checkpoints (seeds) of a
    camera variant, only its first (lowest seed; not chosen by any result), so each
    panel is one variant x estimator. The tables and the Monte Carlo figure keep them all."""
    first: dict[str, str] = {}
    for c in combos:
        first.setdefault(c.variant, c.checkpoint)
    return [i for i, c in enumerate(combos) if c.checkpoint == first[c.variant]]


def budget_with_errors(budget: pd.DataFrame, ev: pd.DataFrame, meas: pd.DataFrame, combos: list[Combo],
                       draws: int, every: int) -> pd.DataFrame:
    """ch3_vision_budget: eps* per interval with each combination's in-loop p90 error there."""
    errs = in_loop_errors(ev, meas, every)
    out = budget[["interval", "equation", "region", "t_start_s", "duration_s", "etilde_budget", "eps_star",
                  "draws"]].copy()
    keys = list(zip(budget["kind"], budget["ordinal"]))
    for c, combo in enumerate(combos):
        mine = errs[errs["draw"].between(c * draws, (c + 1) * draws - 1)]
        p90 = mine.groupby(["kind", "ordinal"])["error"].quantile(0.9)
        out[f"{combo.name} p90"] = [float(p90.get(k, np.nan)) for k in keys]
    overall = {"interval": "overall (min over intervals)", "equation": "(3-72), (3-78) with e~",
               "eps_star": float(budget["eps_star"].min()),
               "etilde_budget": float(budget["etilde_budget"].min()),
               "draws": int(budget["draws"].min())}
    for c, combo in enumerate(combos):
        used = meas[meas["row"].between(c * draws, (c + 1) * draws - 1) & meas["used"]]
        overall[f"{combo.name} p90"] = float(np.percentile(used["post"], 90)) if len(used) else np.nan
    return pd.concat([out, pd.DataFrame([overall])], ignore_index=True)


def _pose_arrow(ax, q, color, label):
    ax.annotate("", xy=(q[0] + 0.25 * np.cos(q[2]), q[1] + 0.25 * np.sin(q[2])), xytext=(q[0], q[1]),
                arrowprops=dict(arrowstyle="->", color=color, lw=1.2))
    ax.plot(q[0], q[1], "o", color=color, ms=3, label=label)


def fig_traj(cfg: VisionLoopConfig, tr: dict, combos: list[Combo], meas: pd.DataFrame, draws: int,
             every: int):
    est = list(dict.fromkeys(c.estimator for c in combos))
    var = list(dict.fromkeys(c.variant for c in combos))
    fig, axes = plotting.figure(len(est), len(var), size=(3.4 * len(var), 2.0 * len(est) + 0.6),
                                squeeze=False, sharex=True, sharey=True)
    for c in shown(combos):
        combo = combos[c]
        ax = axes[est.index(combo.estimator), var.index(combo.variant)]
        draw_regions(ax, cfg.loop)
        q, qh = tr["q"][:, c], tr["q_hat"][:, c]
        ax.plot(tr["q_d"][:, 0], tr["q_d"][:, 1], "k--", lw=0.8, label="desired $q_d$")
        ax.plot(q[:, 0], q[:, 1], color=STYLE[combo.variant], lw=1.1, label="actual $q$")
        ax.plot(qh[:, 0], qh[:, 1], color="0.3", lw=0.7, ls=":", label="estimate $\\hat q$")
        m = meas[(meas["row"] == c * draws) & meas["used"]]
        k = m["instant"].to_numpy() * every
        ax.plot(q[k, 0], q[k, 1], "k.", ms=2.5, label="measurement used")
        ax.set_aspect("equal")
        ax.set_title(combo.name, fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("x (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=6, fontsize=7)
    return fig


def fig_errors(tr: dict, combos: list[Combo], events: pd.DataFrame, draws: int):
    rows = shown(combos)
    fig, axes = plotting.figure(len(rows), 2, size=(10.0, 1.7 * len(rows) + 0.8), sharex=True,
                                squeeze=False)
    t = tr["t"]
    for i, c in enumerate(rows):
        combo = combos[c]
        q, qh, qd = tr["q"][:, c], tr["q_hat"][:, c], tr["q_d"]
        b_a, b_h, b_t = tr["bound_e"][:, c], tr["bound_ehat"][:, c], tr["bound_etilde"][:, c]
        sw = events[(events["draw"] == c * draws) & (events["t"] > 0)]["t"].to_numpy()
        left, right = axes[i]
        left.plot(t, np.linalg.norm(q - qd, axis=1), color=STYLE[combo.variant], lw=1.0, label="$\\|e\\|$")
        left.plot(t, b_a, "k", lw=0.8, label="(3-54), $\\phi = a$")
        left.plot(t, b_h + b_t, "0.45", lw=0.8, ls="--", label="(3-63) + (3-76), $\\phi = u$")
        right.plot(t, np.linalg.norm(q - qh, axis=1), color=STYLE[combo.variant], lw=1.0,
                   label="$\\|\\tilde e\\|$")
        right.plot(t, b_t, "0.45", lw=0.8, ls="--", label="(3-76) from $\\tilde e(t_i^u)$")
        for ax in (left, right):
            plotting.event_lines(ax, sw, color="0.6", lw=0.5, label="switch")
            ax.set_yscale("log")
        left.set_ylabel(f"{combo.name}\n(m, rad)", fontsize=7)
    for ax in axes[0]:
        ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].set_title("tracking error and its bounds (draw 0)", fontsize=9)
    axes[0, 1].set_title("estimation error and (3-76) from the measured $\\tilde e(t_i^u)$", fontsize=9)
    return fig


def fig_frames(frames: dict, combos: list[Combo], draws: int, centres: np.ndarray):
    keep = np.isin(np.asarray(frames["row"], int) // draws, shown(combos))
    frames = {k: np.asarray(v)[keep] for k, v in frames.items()}
    rows = sorted({int(r) for r in frames["row"]})
    regions = sorted({int(r) for r in frames["region"]})
    fig, axes = plotting.figure(max(len(rows), 1), max(len(regions), 1),
                                size=(2.1 * max(len(regions), 1), 2.3 * max(len(rows), 1)), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for i, (row, region) in enumerate(zip(frames["row"], frames["region"])):
        ax = axes[rows.index(int(row)), regions.index(int(region))]
        ax.imshow(frames["images"][i])
        q, y = frames["q"][i], frames["y"][i]
        d_xy = float(np.hypot(*(y[:2] - q[:2])))
        d_th = float(np.degrees(np.angle(np.exp(1j * (y[2] - q[2])))))
        ax.set_title(f"{combos[int(row) // draws].name}, region {int(region) + 1}\n"
                     f"error {d_xy:.2f} m, {d_th:+.0f} deg", fontsize=6)
        inset = ax.inset_axes([0.62, 0.0, 0.38, 0.38])
        c = centres[int(region)]
        inset.plot(*c, "ks", ms=4)
        _pose_arrow(inset, q, "tab:green", "true")
        _pose_arrow(inset, y, "tab:red", "measured")
        inset.set_xlim(c[0] - 1.0, c[0] + 1.0)
        inset.set_ylim(c[1] - 1.0, c[1] + 1.0)
        inset.set_aspect("equal")
        inset.set_xticks([])
        inset.set_yticks([])
    return fig


def fig_montecarlo(ratios: dict, combos: list[Combo], draws: int):
    fig, axes = plotting.figure(2, 3, size=(12.0, 5.5), squeeze=False)
    for ax, (name, eq) in zip(axes.ravel(), BOUNDS.items()):
        r, ok = ratios[name]
        data = [r[c * draws:(c + 1) * draws][ok[c * draws:(c + 1) * draws]] for c in range(len(combos))]
        ax.boxplot([d if d.size else [np.nan] for d in data], vert=False, widths=0.6)
        ax.set_yticks(range(1, len(combos) + 1), [c.name for c in combos], fontsize=6)
        ax.axvline(1.0, color="tab:red", ls="--", lw=1.0, label="bound")
        label = {"dwell_3_72": "observed/maximum time", "dwell_3_78": "minimum/observed time"}
        ax.set_xlabel(label.get(name, "per-draw worst observed/bound"), fontsize=7)
        ax.set_title(eq, fontsize=8)
    axes[0, 0].legend(fontsize=7)
    return fig


def audit_rows(cfg: VisionLoopConfig, table: pd.DataFrame, per_row: pd.DataFrame, metrics: dict
               ) -> pd.DataFrame:
    bp = bound_params(cfg.loop)
    rendered = metrics["frames_rendered"]
    shown = metrics["frames_in_view_by_mask"] / rendered if rendered else 1.0
    kept = ~lost(per_row, bp.e_M)
    v1 = float(per_row["v1_max_u"].to_numpy()[kept].max(initial=0.0))
    rows = [{"check": "max |v_1| while phi = u (all combinations, draws that kept the tour)",
             "equation": "Assumption 3.6, (3-74)", "value": v1, "requirement": f"<= c = {bp.c:g}",
             "holds": bool(v1 <= bp.c),
             "note": f"c enters (3-76) from e~(t_i^u); {int((~kept).sum())} lost draws left out",
             "by_construction": False},
            {"check": "measurement rate <= camera frame rate", "equation": "Section 3.4",
             "value": cfg.measurement_rate_hz, "requirement": f"<= {cfg.camera_rate_hz:g} Hz", "holds": True,
             "note": "validated with the config", "by_construction": True},
            {"check": "rendered frames whose segmentation mask also shows the landmark in view",
             "equation": "Section 3.4 (FOV)", "value": shown, "requirement": ">= 0.99",
             "holds": bool(shown >= 0.99), "by_construction": False,
             "note": f"the schedule's geometric fraction vs the mask, {int(rendered)} frames"}]
    for r in table.to_dict("records"):
        rows.append({"check": f"{r['checkpoints'] or r['variant']}/{r['estimator']}: post-reset ||e~|| p90 "
                              "within the error budget",
                     "equation": "(3-72), (3-78) with e~ (ours)", "value": r["post_reset_etilde_p90"],
                     "requirement": f"<= eps* = {r['eps_star']:.3g}", "holds": bool(r["within_budget"]),
                     "note": f"{r['measurements_used']:.0f} corrections per draw", "by_construction": False})
    return pd.DataFrame(rows)


def verdict(table: pd.DataFrame) -> str:
    """The plain statement the issue asks for: does the learned (atloc) feedback keep the
    dwell-time guarantees, with the numbers. With several checkpoints (seeds) the estimator
    is the one with the lower mean RMSE over them, every number is given per checkpoint,
    and the guarantees are kept only if every checkpoint keeps them: no lucky seed speaks
    for the others."""
    atloc = table[(table["variant"] == "atloc") & (table["checkpoints"] != MEAN_ROW)]
    if atloc.empty:
        return "No atloc variant was run."
    est = atloc.groupby("estimator", sort=False)["rmse_e"].mean().idxmin()
    rows = atloc[atloc["estimator"] == est]
    counts = ("violations_(3-72)", "not_certifiable_(3-72)", "violations_(3-78)", "lost_draws")

    def each(col: str, fmt: str = "{:d}") -> str:
        return " / ".join(fmt.format(int(v) if fmt == "{:d}" else v) for v in rows[col])

    keeps = all((sum(int(r[k]) for k in counts) == 0 and r["rmse_vs_truth"] <= 1.5 and r["within_budget"])
                for r in rows.to_dict("records"))
    over = (f"the checkpoints {', '.join(rows['checkpoints'])} (numbers in that order)" if len(rows) > 1
            else f"{int(rows['draws'].iloc[0])} draws")
    return (f"With atloc feedback and its better estimator ({est}) over {over}: (3-72) broken in "
            f"{each(counts[0])} draws and not certifiable in {each(counts[1])}, (3-78) broken in "
            f"{each(counts[2])}, {each(counts[3])} draws lost, tracking RMSE {each('rmse_e', '{:.3g}')} "
            f"({each('rmse_vs_truth', '{:.2f}')}x truth), in-loop post-reset error p90 "
            f"{each('post_reset_etilde_p90', '{:.3g}')} against the budget eps* = "
            f"{float(rows['eps_star'].iloc[0]):.3g}. **The learned feedback "
            f"{'keeps' if keeps else 'does not keep'} the chapter-3 dwell-time guarantees** (goal, for every "
            "checkpoint: 0 violations, RMSE within 1.5x of truth, p90 below eps*).")


def report(cfg: VisionLoopConfig, artifact_dir: Path, paper: dict) -> Section:
    D = cfg.montecarlo.draws
    combos = [Combo(**c) for c in read_json(artifact_dir / "combos.json")]
    tr = load_npz(artifact_dir / "trace.npz")
    events = read_parquet(artifact_dir / "events.parquet")
    per_row = read_parquet(artifact_dir / "rows.parquet")
    meas = read_parquet(artifact_dir / "measurements.parquet")
    table = read_parquet(artifact_dir / "loop.parquet")
    budget = read_parquet(artifact_dir / "budget.parquet")
    frames = load_npz(artifact_dir / "frames.npz")
    t_end = float(tr["t"][-1])
    every = cfg.measure_every
    ev = interval_ordinals(events, t_end)
    ratios = draw_ratios(events, per_row, len(per_row), t_end, bound_params(cfg.loop))
    sec = Section(chapter=3, order=3, title="vision in the loop", deviations=("ch3.md",))
    sec.tables = {"ch3_vision_loop": table,
                  "ch3_vision_budget": budget_with_errors(budget, ev, meas, combos, D, every)}
    sec.figures = {"fig_3_vision_traj": fig_traj(cfg, tr, combos, meas, D, every),
                   "fig_3_vision_errors": fig_errors(tr, combos, events, D),
                   "fig_3_vision_frames": fig_frames(frames, combos, D,
                                                     np.asarray(cfg.loop.landmarks, float)),
                   "fig_3_vision_montecarlo": fig_montecarlo(ratios, combos, D)}
    sec.audit = audit_rows(cfg, table, per_row, read_json(artifact_dir / "metrics.json"))
    ch3 = paper.get("ch3", {}).get("table_3_1", {}).get("dissertation", {})
    atloc = table[(table["variant"] == "atloc") & (table["checkpoints"] != MEAN_ROW)]
    if len(atloc) and ch3:
        sec.paper_vs_ours = pd.DataFrame([
            {"quantity": "localizer median position error (m): paper's test frames vs our in-loop frames",
             "paper": ch3["median_position_m"], "ours": float(atloc["median_position_m"].median())},
            {"quantity": "localizer median orientation error (deg): paper's test frames vs our in-loop "
                         "frames",
             "paper": ch3["median_orientation_deg"],
             "ours": float(atloc["median_orientation_deg"].median())}])
    sec.summary = {f"{r['checkpoints'] or r['variant']}/{r['estimator']}": {
        k: r[k] for k in ("rmse_e", "max_e", "post_reset_etilde_p90", "worst_ratio", "violations_(3-72)",
                          "violations_(3-78)", "lost_draws")} for r in table.to_dict("records")}
    sec.summary["eps_star"] = float(budget["eps_star"].min()) if len(budget) else 0.0
    sec.captions = {
        "ch3_vision_loop": f"{D} disturbance draws per combination, the same for all; violations count draws "
                           f"breaking a bound (observed/bound > 1 + {HOLD_TOL:g}); not certifiable: draws "
                           "with an interval whose dwell bound does not exist (from the measured e~).",
        "ch3_vision_budget": "eps*: the largest measurement error for which each interval's dwell condition "
                             "still holds over its observed duration (min over the truth/reset draws); "
                             "beside it, each combination's in-loop p90 of ||e~|| left by its corrections "
                             "(feedback) or at the departure (loss).",
        "fig_3_vision_traj": "Draw 0 of each combination (a camera variant's first checkpoint): desired, "
                             "actual and estimated paths; dots: used measurements.",
        "fig_3_vision_errors": "Draw 0 (a camera variant's first checkpoint): ||e|| and ||e~|| with the "
                               "chapter-3 bounds ((3-76) from the measured e~(t_i^u)); grey lines are "
                               "switches.",
        "fig_3_vision_frames": "Camera frames at the first view of each region (draw 0, a camera variant's "
                               "first checkpoint), with the true (green) and measured (red) pose.",
        "fig_3_vision_montecarlo": "Per-draw worst observed/bound of each bound, per combination.",
    }
    sec.markdown = (
        "The dissertation's future work: the localizer's output as the state feedback of the chapter-3 "
        "switched controller. The unicycle drives the exploration tour past the five landmarks (each passed "
        f"at {cfg.loop.reference.pass_offset_m:g} m on the camera side); at {cfg.measurement_rate_hz:g} Hz, "
        "wherever it is in a feedback region with the landmark in view, the onboard camera frame is rendered "
        "at the true pose and the measured pose resets (psi) or corrects (gated filter) the predictor "
        "(3-11). "
        + ("A camera frame whose landmark confidence is below the threshold the localizer calibrated on its "
           "val frames gives no measurement (confidence gate; counted as rejected). " if cfg.confidence_gate
           else "Every camera frame in view is a measurement (no confidence gate). ")
        + "The chapter's bounds assume an exact reset; here they start from the measured post-reset error, "
        "and the error budget eps* says how large that error may be for the dwell-time conditions to stay "
        "certifiable on this tour. " + verdict(table))
    return sec
