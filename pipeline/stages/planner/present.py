"""Stage ``planner``, presentation: ch3_planner / ch3_plan_intervals tables, the plan and
comparison figures, the certification audit and the narrative."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.collections import LineCollection

from pipeline import plotting
from pipeline.artifacts import load_npz, read_json, read_parquet
from pipeline.planning import dwell as dw
from pipeline.planning.world import covered
from pipeline.stage import Section
from pipeline.stages.nonholonomic import present as loop_present
from pipeline.stages.planner import build
from pipeline.stages.planner.schema import PLANNERS, PlannerConfig

LABELS = {
    "tour": "hand-built tour",
    "planned": "planned (coverage, dwell-aware)",
    "frontier": "nearest frontier (dwell-aware)",
    "lawnmower": "lawnmower (ignores dwell)",
}
COLORS = {"tour": "tab:gray", "planned": "tab:blue", "frontier": "tab:orange", "lawnmower": "tab:red"}


def _world(ax, cfg: PlannerConfig, shrunk: bool = True) -> None:
    """Area, obstacles and the feedback regions (drawn as the nonholonomic report does)."""
    w = build.world(cfg)
    ax.plot(*w.area.exterior.xy, color="k", lw=0.8, label="exploration area")
    loop_present.draw_regions(ax, cfg.loop)
    if shrunk:
        th = np.linspace(0, 2 * np.pi, 200)
        r_in = cfg.loop.region_radius - cfg.margins.tracking_m
        for j, (x, y) in enumerate(w.centers):
            ax.plot(x + r_in * np.cos(th), y + r_in * np.sin(th), color="tab:green", lw=0.6, ls=":",
                    label="shrunk by the tracking margin" if j == 0 else None)
    for i, ob in enumerate(w.obstacles):
        ax.fill(*ob.exterior.xy, color="0.35", label="obstacle" if i == 0 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _shade(ax, poly, color: str, label: str | None) -> None:
    """Fill a (multi)polygon with its holes left open (a closed tour's coverage is a ring)."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MPath
    from shapely.geometry.polygon import orient

    geoms = [g for g in getattr(poly, "geoms", [poly]) if g.geom_type == "Polygon" and not g.is_empty]
    for i, g in enumerate(geoms):
        rings = [np.asarray(r.coords) for r in (orient(g).exterior, *orient(g).interiors)]
        codes = [[MPath.MOVETO] + [MPath.LINETO] * (len(r) - 2) + [MPath.CLOSEPOLY] for r in rings]
        path = MPath(np.concatenate(rings), np.concatenate(codes))
        ax.add_patch(PathPatch(path, color=color, alpha=0.18, lw=0, label=label if i == 0 else None))


def predicted_drift(t: np.ndarray, feedback_starts: pd.DataFrame, model: dw.SwitchModel) -> np.ndarray:
    """The predicted bound on ||e~|| along the plan: 0 inside the (shrunk) regions, the drift
    bound of :func:`pipeline.planning.dwell.drift_bound` since the departure outside."""
    out = np.zeros_like(t)
    for _, row in feedback_starts[~feedback_starts["feedback"]].iterrows():
        sel = (t >= row["start_s"]) & (t < row["end_s"])
        p, th = dw.drift_bound(t[sel] - row["start_s"], model)
        out[sel] = np.hypot(p, th)
    return out


def fig_plan(cfg: PlannerConfig, refs: dict, pred: pd.DataFrame):
    fig, ax = plotting.figure(size=(8.0, 5.2))
    _world(ax, cfg)
    q = refs["planned_q_d"]
    _shade(
        ax,
        covered(q, build.sensor(cfg), build.world(cfg).denied),
        "tab:blue",
        "covered (denied space)",
    )
    drift = predicted_drift(refs["planned_t"], pred, build.switch_model(cfg))
    seg = np.stack([q[:-1, :2], q[1:, :2]], axis=1)
    lc = LineCollection(seg, cmap="viridis", linewidths=1.6)
    lc.set_array(drift[:-1])
    ax.add_collection(lc)
    fig.colorbar(lc, ax=ax, label="predicted bound on $\\|\\tilde e\\|$ (m)", shrink=0.8)
    ax.plot(*q[0, :2], "o", color="k", ms=5, label="start")
    ax.plot(*q[-1, :2], "s", color="k", ms=5, label="end")
    x0, y0, x1, y1 = build.world(cfg).area.bounds
    ax.set_xlim(x0 - 0.2, x1 + 0.2)
    ax.set_ylim(y0 - 0.2, y1 + 1.4)
    ax.legend(fontsize=7, loc="upper center", ncols=4)
    ax.set_title("Planned tour: path coloured by the predicted dead-reckoning error")
    return fig


def fig_compare(cfg: PlannerConfig, refs: dict, curves: pd.DataFrame, table: pd.DataFrame):
    fig, _ = plotting.figure(size=(13.0, 6.4))
    fig.clear()
    axd = fig.subplot_mosaic([["c"] * 4, list(PLANNERS)], height_ratios=[1.0, 1.1])
    by = table.set_index("planner")
    for name in PLANNERS:
        c = curves[curves["planner"] == name]
        axd["c"].plot(
            c["t"],
            100 * c["fraction"],
            color=COLORS[name],
            label=f"{LABELS[name]}: {int(by.loc[name, 'dwell_violations'])} dwell violations",
        )
        ax = axd[name]
        _world(ax, cfg, shrunk=False)
        q = refs[f"{name}_q_d"]
        _shade(ax, covered(q, build.sensor(cfg), build.world(cfg).denied), COLORS[name], None)
        ax.plot(q[:, 0], q[:, 1], color=COLORS[name], lw=0.9)
        ax.set_title(f"{name}: {100 * by.loc[name, 'coverage_fraction']:.1f} % covered", fontsize=9)
    axd["c"].set_xlabel("t (s)")
    axd["c"].set_ylabel("covered feedback-denied area (%)")
    axd["c"].legend(fontsize=8, loc="upper left")
    axd["c"].set_title(
        f"Coverage over the same time budget ({cfg.draws} Monte Carlo draws judge the dwell times)"
    )
    return fig


def interval_rows(pred: pd.DataFrame, iv: pd.DataFrame) -> pd.DataFrame:
    """The planned tour's intervals: planned duration and predicted bound beside the Monte
    Carlo's observed durations and the bounds the loop computed online."""
    mc = iv[iv["planner"] == "planned"].copy()
    mc["position"] = mc.groupby("draw").cumcount()
    agg = mc.groupby("position").agg(
        interval=("interval", "first"),
        observed_min_s=("observed_s", "min"),
        observed_max_s=("observed_s", "max"),
        bound_min_s=("bound_s", "min"),
        bound_max_s=("bound_s", "max"),
        violated=("status", lambda s: int((s == "violated").sum())),
    )
    out = pred.reset_index(drop=True).rename(
        columns={"duration_s": "planned_s", "bound_s": "predicted_bound_s", "slack_s": "predicted_slack_s"}
    )
    out.insert(0, "equation", np.where(out["feedback"], "(3-78) min", "(3-72) max"))
    out = out.join(agg, how="left")
    return out[
        [
            "interval",
            "equation",
            "start_s",
            "planned_s",
            "predicted_bound_s",
            "predicted_slack_s",
            "observed_min_s",
            "observed_max_s",
            "bound_min_s",
            "bound_max_s",
            "violated",
            "closed",
        ]
    ]


def audit_rows(
    cfg: PlannerConfig, refs: dict, pred: pd.DataFrame, table: pd.DataFrame, events: pd.DataFrame, tr: dict
) -> pd.DataFrame:
    """Preconditions and promises of the planned tour, checked on what was run."""
    w, model = build.world(cfg), build.switch_model(cfg)
    by = table.set_index("planner")
    q, v, dv = refs["planned_q_d"], refs["planned_v_d"], refs["planned_dv_d"]
    dv_limit = 4 * cfg.limits.omega_max / cfg.limits.smoothing_s
    from shapely.geometry import LineString

    path = LineString(q[:, :2])
    clearance = min((path.distance(o) for o in w.obstacles), default=float("inf"))
    obs = events[(events["planner"] == "planned")].copy()
    obs["position"] = obs.groupby("draw").cumcount()
    worst_rho = obs.groupby("position")["rho_sq"].max()
    # the first arrival's ||rho||^2 is computed exactly (ratio 1): judge the predictions after it
    later = worst_rho.index[worst_rho.index > 0]
    rho_ratio = float((worst_rho[later] / pred["rho_sq"].reindex(later)).max()) if len(later) else 0.0
    u = ~tr["phi"]
    dep = pred[~pred["feedback"]]
    since = np.full(len(tr["t"]), np.nan)
    for _, row in dep.iterrows():
        sel = (tr["t"] >= row["start_s"]) & (tr["t"] < row["end_s"])
        since[sel] = tr["t"][sel] - row["start_s"]
    p, th = dw.drift_bound(np.nan_to_num(since), model)
    bound = np.hypot(p, th)
    et = np.linalg.norm(tr["q"] - tr["q_hat"], axis=1)
    on = u & np.isfinite(since) & (bound > 0)
    drift_ratio = float((et[on] / bound[on]).max()) if on.any() else 0.0
    closed = pred[pred["closed"]]
    rows = [
        (
            "planned tour starts and ends inside a feedback region",
            "Assumption 3.3",
            float(pred["feedback"].iloc[-1]),
            "first and last interval phi = a",
            bool(pred["feedback"].iloc[0] and pred["feedback"].iloc[-1]),
            "",
            False,
        ),
        (
            "max |v_d2| of the planned reference",
            "Assumption 3.5",
            float(np.abs(v[:, 1]).max()),
            f"<= omega_max = {cfg.limits.omega_max:g}",
            float(np.abs(v[:, 1]).max()) <= cfg.limits.omega_max + 1e-9,
            "Hann-smoothed Dubins turn rate",
            False,
        ),
        (
            "max |v_d2'| of the planned reference",
            "Assumption 3.5",
            float(np.abs(dv[:, 1]).max()),
            f"<= 4 omega_max / smoothing = {dv_limit:.3g}",
            float(np.abs(dv[:, 1]).max()) <= dv_limit,
            "",
            False,
        ),
        (
            "planned speed below c",
            "Assumption 3.6, (3-74)",
            cfg.limits.speed,
            f"< c = {cfg.loop.bounds.c:g}",
            cfg.limits.speed < cfg.loop.bounds.c,
            "checked before the run",
            True,
        ),
        (
            "max |v_1| while phi = u (all draws, planned tour)",
            "(3-74)",
            float(by.loc["planned", "v1_max_u"]),
            f"<= c = {cfg.loop.bounds.c:g}",
            float(by.loc["planned", "v1_max_u"]) <= cfg.loop.bounds.c,
            "",
            False,
        ),
        (
            "least predicted slack over the planned intervals",
            "(3-72), (3-78)",
            float(closed["slack_s"].min()),
            ">= 0 s",
            float(closed["slack_s"].min()) >= 0.0,
            f"the planner keeps {cfg.margins.time_s:g} s before smoothing",
            False,
        ),
        (
            "observed/predicted ||rho||^2 at the switches (all draws)",
            "(3-59), (3-68), (3-40)",
            rho_ratio,
            "<= 1",
            rho_ratio <= 1.0,
            "the prediction the planner's constraints rest on",
            False,
        ),
        (
            "observed ||e~|| / drift bound while phi = u (draw 0)",
            "(3-1), (3-11)",
            drift_ratio,
            "<= 1",
            drift_ratio <= 1.0,
            "replaces (3-76) in the planner's arrival prediction",
            False,
        ),
        (
            "largest change of the distance to the nearest region by the smoothing",
            "Assumption 3.5",
            float(by.loc["planned", "smoothing_deviation_m"]),
            f"<= {cfg.margins.smoothing_m:g} m (smoothing margin)",
            float(by.loc["planned", "smoothing_deviation_m"]) <= cfg.margins.smoothing_m,
            "the plan keeps tracking + smoothing margin, the reference the tracking margin (left out: "
            "plan and reference inside the same shrunk region)",
            False,
        ),
        (
            "planned path clearance from obstacles",
            "",
            clearance,
            f">= {cfg.margins.tracking_m:g} m (tracking margin)",
            clearance >= cfg.margins.tracking_m,
            "of the smoothed reference",
            False,
        ),
        (
            "dwell violations over the Monte Carlo (planned tour)",
            "(3-72), (3-78)",
            float(by.loc["planned", "dwell_violations"]),
            "= 0",
            int(by.loc["planned", "dwell_violations"]) == 0,
            f"{cfg.draws} draws",
            False,
        ),
    ]
    return pd.DataFrame(
        [
            dict(zip(("check", "equation", "value", "requirement", "holds", "note", "by_construction"), r))
            for r in rows
        ]
    )


def sensor_words(cfg: PlannerConfig) -> str:
    s = cfg.sensor
    if s.model == "disc":
        return f"a sensing disc of radius {s.radius_m:g} m"
    return (
        f"the camera's floor footprint ({s.fov_deg:g} deg field at {s.mount_height:g} m, yawed "
        f"{s.mount_yaw_deg:g} deg from the heading, range {s.range_m:g} m)"
    )


def report(cfg: PlannerConfig, artifact_dir: Path, paper: dict) -> Section:
    table = read_parquet(artifact_dir / "planners.parquet")
    pred = read_parquet(artifact_dir / "predicted.parquet")
    iv = read_parquet(artifact_dir / "intervals.parquet")
    events = read_parquet(artifact_dir / "events.parquet")
    curves = read_parquet(artifact_dir / "coverage.parquet")
    refs = load_npz(artifact_dir / "references.npz")
    tr = load_npz(artifact_dir / "trace.npz")
    metrics = read_json(artifact_dir / "metrics.json")
    by = table.set_index("planner")
    sec = Section(
        chapter=3,
        order=4,
        title="Dwell-time-aware exploration planning (future work of chapter 5)",
        deviations=("ch3_planner.md",),
    )
    sec.tables = {"ch3_planner": table, "ch3_plan_intervals": interval_rows(pred, iv)}
    ev0 = events[(events["planner"] == "planned") & (events["draw"] == 0)]
    sec.figures = {
        "fig_3_plan": fig_plan(cfg, refs, pred),
        "fig_3_plan_compare": fig_compare(cfg, refs, curves, table),
        "fig_3_plan_errors": loop_present.fig_errors(tr, ev0["t"].to_numpy()[1:]),
    }
    sec.audit = audit_rows(cfg, refs, pred, table, events, tr)
    ratio = metrics["coverage_ratio_planned_tour"]
    sec.summary = {"coverage_" + n: float(by.loc[n, "coverage_fraction"]) for n in PLANNERS}
    sec.summary.update({"violations_" + n: int(by.loc[n, "dwell_violations"]) for n in PLANNERS})
    sec.summary["coverage_ratio_planned_tour"] = ratio
    sec.captions = {
        "ch3_planner": f"Every tour over the same area and time budget; dwell times judged on {cfg.draws} "
        "Monte Carlo draws of the nonholonomic loop (its own draws). planning_wall_s is measured "
        "(machine-dependent); every other column is deterministic.",
        "ch3_plan_intervals": "Planned tour: each interval's duration on the shrunk-region timeline and its "
        "predicted bound, beside the Monte Carlo's observed durations and the loop's online bounds.",
        "fig_3_plan": "Planned tour, the denied area its sensor covers, and the predicted bound on the "
        "dead-reckoning error along each excursion.",
        "fig_3_plan_compare": "Covered fraction of the feedback-denied area over time, and each tour's path.",
        "fig_3_plan_errors": "Draw 0 on the planned tour: error norms with the bounds of Theorems 3.1-3.3.",
    }

    def pct(n: str) -> str:
        return f"{100 * by.loc[n, 'coverage_fraction']:.1f} %"

    def viol(n: str) -> int:
        return int(by.loc[n, "dwell_violations"])

    ceiling_ratio = metrics["coverage_ceiling_c"] / by.loc["tour", "coverage_fraction"]
    sec.markdown = (
        "The dissertation leaves the exploration trajectory open (Remark 3.1) and names planning it under "
        "the dwell-time conditions as future work. The planner bounds the composite error at "
        "every switch by chaining (3-59), (3-68) and the re-initialisation (3-40), evaluates the chapter's "
        "(3-72) maximum and (3-78) minimum from it, and builds a tour of visits (passing through an interior "
        "pose, or loitering) and Dubins excursions (OMPL) that keeps both with margin while maximising "
        "the newly covered denied area per second. The greedy's first choices flip with the dwell budget, "
        "so it plans at every level d-bar = (s, s, s) of a fixed ladder from the first that bounds the "
        f"loop's d-bar ({metrics['ladder_levels']:.0f} levels here) and keeps the best that passes the "
        f"loop's own predictions (s = {metrics['ladder_level_planned']:.4g}): every plan that passes at a "
        "larger d-bar passes at a smaller one, so coverage cannot rise with d-bar. "
        f"Over {by.loc['tour', 'time_s']:.1f} s it covers {pct('planned')} of the denied area against "
        f"{pct('tour')} for the hand-built tour ({ratio:.2f}x), with {viol('planned')} dwell violations in "
        f"{cfg.draws} draws; the nearest-frontier planner covers {pct('frontier')}, and the lawnmower sweep "
        f"{pct('lawnmower')} at the price of {viol('lawnmower')} violated intervals. "
        f"Coverage is measured with {sensor_words(cfg)}, the same for every tour. "
        "No tour can exceed the sweep bound of that footprint: its area plus the time budget times "
        "the fastest rate at which its boundary can advance into new ground at the tour's speed and turn "
        "rates up to omega_max (2 r L + pi r^2 for a disc of radius r along a path of length L): "
        f"{100 * metrics['coverage_ceiling_tour_speed']:.1f} % at the hand-built tour's "
        f"speed and {100 * metrics['coverage_ceiling_c']:.1f} % at c = {cfg.loop.bounds.c:g} m/s of (3-74), "
        f"which every planned speed stays below ({ceiling_ratio:.2f}x "
        "the hand-built tour, reached only by a path that never overlaps itself and never senses a region); "
        f"one excursion of the (3-72) budget ({metrics['max_dwell_budget_s']:.2f} s at best) covers at most "
        f"{100 * metrics['excursion_ceiling_fraction']:.1f} %."
    )
    return sec
