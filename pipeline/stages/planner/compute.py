"""Stage ``planner``, compute: plan the tours, smooth them into references, certify each one
with the nonholonomic stage's Monte Carlo, and measure their coverage.

Artifacts: ``plan.npz`` (the planned tour as a :class:`~pipeline.sim.tour.Reference`,
the contract with ``nonholonomic.reference.source = planned``), ``plan.json`` (its visits,
excursions and predicted dwell bounds), ``references.npz`` (every planner's q_d),
``planners.parquet`` (one row of metrics per planner), ``intervals.parquet`` (every dwell
interval of every draw of every planner against its bound), ``coverage.parquet`` (covered
fraction over time), ``trace.npz`` (draw 0 on the planned tour), ``metrics.json``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.planning import dwell as dw
from pipeline.planning import tours
from pipeline.planning.dubins import DubinsPlanner
from pipeline.planning.reference import timeline, to_reference
from pipeline.planning.world import Raster, World, coverage_curve, covered
from pipeline.sim import nonholonomic as nh
from pipeline.sim.tour import Reference
from pipeline.stage import StageContext
from pipeline.stages.nonholonomic import compute as loop_stage
from pipeline.stages.nonholonomic.schema import NonholonomicConfig
from pipeline.stages.planner import build
from pipeline.stages.planner.schema import PLANNERS, PlannerConfig

POLICY = {"planned": "coverage", "frontier": "frontier"}
MARGIN_ROUNDS = 3
MARGIN_STEP_S = 0.02  # s, extra margin added with each deficit
REFERENCE_FIELDS = ("t", "q_d", "v_d", "dv_d")
SHIFT_STEP_M = 0.01  # m, resampling of the planned path for the smoothing shift
SHIFT_WINDOW_M = 0.5  # m of arc length either side searched for the nearest planned point


def save_npz(path: Path, **arrays: np.ndarray) -> None:
    """``np.savez`` with fixed zip timestamps, so equal arrays give equal bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, value in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(value), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buf.getvalue())


def calibrate(cfg: PlannerConfig, tour: Reference, model: dw.SwitchModel) -> dw.SwitchModel:
    """The switch model with factors fitted on tuning draws of the hand-built tour
    (``calibration.seed``, disjoint from the reported ``loop.seed``); unchanged for 0 draws."""
    c = cfg.calibration
    if not c.draws:
        return model
    res = loop_stage.simulate(
        dataclasses.replace(cfg.loop, seed=c.seed), c.draws, record=None, reference=tour
    )[1]
    draw, t, rho = res.events["draw"], res.events["t"], res.events["rho_sq"]
    per = [rho[draw == d] for d in range(c.draws)]
    n = min(len(p) for p in per)
    durations = np.diff(np.append(t[draw == 0], res.t[-1]))[:n]
    rho0 = dw.initial_rho_sq(np.asarray(cfg.loop.initial_error), float(tour.q_d[0, 2]), model)
    dep, arr = dw.calibration(durations, np.array([p[:n] for p in per]), rho0, model, c.safety)
    return dataclasses.replace(model, scale_departure=dep, scale_arrival=arr)


def plan_all(
    cfg: PlannerConfig, tour: Reference, log=None, names: tuple[str, ...] = PLANNERS[1:]
) -> tuple[dict, dict, dict, dw.SwitchModel]:
    """Plan every tour of ``names`` (default: all but the hand-built one) over the hand-built
    tour's time budget: plans, references, planning wall times (calibration included) and the
    calibrated switch model. OMPL is seeded once, and the planners run in :data:`PLANNERS` order."""
    horizon, h = float(tour.t[-1]), tour.h
    t0 = time.perf_counter()
    model = calibrate(cfg, tour, build.switch_model(cfg))
    calibration_s = time.perf_counter() - t0
    w, sp = build.world(cfg), build.spec(cfg, horizon)
    free = Raster.of(w.free(sp.margin), w.area.bounds, cfg.ompl.resolution_m)
    plans, refs, wall, stations, shared_s = {}, {}, {}, None, calibration_s
    o = cfg.ompl
    with (DubinsPlanner(sp.rho, free, cfg.seed, o.resolution_m, o.rrt_iterations) as inside,
          DubinsPlanner(sp.rho_u, free, None, o.resolution_m, o.rrt_iterations) as outside):
        for name in (n for n in PLANNERS[1:] if n in names):
            if log:
                log.info("planning %s", name)
            t0 = time.perf_counter()
            if name == "lawnmower":
                plans[name] = tours.plan_lawnmower(w, sp, outside)
                refs[name] = to_reference(
                    plans[name].poses, plans[name].s, sp.speed, h, horizon, cfg.limits.smoothing_s
                )
            else:
                if stations is None:  # shared by the dwell-aware planners, and charged to each;
                    # their reach is the ladder floor's, whatever the loop's d-bar (see plan_ladder)
                    floor = build.level_model(model, cfg.search.ladder_floor)
                    stations = tours.Stations(w, sp, inside, outside, floor)
                    shared_s += time.perf_counter() - t0
                    t0 = time.perf_counter()
                if name == "planned":
                    plans[name], refs[name] = plan_ladder(cfg, stations, model, h)
                else:
                    plans[name], refs[name] = plan_smoothed(cfg, stations, model, POLICY[name], h)
            wall[name] = time.perf_counter() - t0 + (shared_s if name in POLICY else 0.0)
    return plans, refs, wall, model


def plan_smoothed(
    cfg: PlannerConfig, stations: tours.Stations, model: dw.SwitchModel, policy: str, h: float
) -> tuple[tours.Plan, Reference]:
    """A dwell-aware plan and its smoothed reference. Smoothing cuts corners, which moves the
    region crossings a little; where that ate more than the time margin, plan again with the
    margin raised by the deficit (at most ``MARGIN_ROUNDS`` plans; the one with the most
    slack is kept, and the audit reports it)."""
    best, sp = None, stations.spec
    for round_ in range(MARGIN_ROUNDS):
        try:
            plan = tours.plan_dwell_aware(stations, model, policy, margin_s=sp.margin_s)
        except tours.PlanningError:
            if round_ == 0:
                raise
            break  # a larger margin left no feasible tour: keep the best so far
        horizon = min(sp.horizon, plan.duration(sp.speed, h))  # a tour may end early (see tours._linger)
        ref = to_reference(plan.poses, plan.s, sp.speed, h, horizon, cfg.limits.smoothing_s)
        slack = least_slack(ref, cfg, model)
        plan.steps.append({"kind": "margin", "margin_s": sp.margin_s, "least_slack_s": finite(slack)})
        if best is None or slack > best[2]:
            best = (plan, ref, slack)
        if slack >= 0:
            break
        sp = dataclasses.replace(sp, margin_s=sp.margin_s - slack + MARGIN_STEP_S)
    return best[0], best[1]


def plan_ladder(
    cfg: PlannerConfig, stations: tours.Stations, model: dw.SwitchModel, h: float
) -> tuple[tours.Plan, Reference]:
    """The coverage planner's tour: a greedy plan (:func:`plan_smoothed`) at every level of the
    disturbance ladder from the first that dominates the loop's d-bar (:func:`build.ladder`),
    each checked against the loop's own predictions; the one that covers most among those with
    no negative predicted slack (the one with the most slack if there is none). A plan at a
    level above dominates the loop's d-bar, so its own check implies this one.

    Why: the greedy's first choices flip with the dwell budget, so one greedy plan per d-bar is
    not monotone in it. The levels are absolute and a smaller d-bar starts no later on them, and
    (3-72), (3-78) and the predicted errors only loosen as d-bar falls, so every candidate that
    passes at a larger d-bar is a candidate that passes at a smaller one: the coverage is
    non-increasing in d-bar by construction. The ladder stops at the first level whose tour is
    confined to its first region with every candidate of its first step infeasible (a higher
    level only removes candidates there: the (3-72) length is the one thing a level changes in
    that step), or, at the latest, where (3-72) at no departure error, less the time margin, is
    shorter than any excursion: every level above gives the same tour."""
    sensor, denied = build.sensor(cfg), stations.world.denied
    rows, best, error = [], None, None
    for level in build.ladder(cfg):
        at = build.level_model(model, level)
        try:
            plan, ref = plan_smoothed(cfg, stations, at, "coverage", h)
        except tours.PlanningError as e:
            error = e
        else:
            slack = least_slack(ref, cfg, model)
            coverage = covered(ref.q_d, sensor, denied).area / denied.area
            rows.append({"dbar_level": level, "coverage": coverage, "least_slack_s": finite(slack),
                         "excursions": sum(step["kind"] == "excursion" for step in plan.steps)})
            rank = (slack >= 0, coverage if slack >= 0 else slack)
            if best is None or rank > best[0]:
                best = (rank, plan, ref, level)
            if plan.confined:
                break
        if float(dw.max_dwell(0.0, at)) - cfg.margins.time_s < stations.shortest_excursion:
            break
    if best is None:
        raise error
    _, plan, ref, level = best
    plan.steps.append({"kind": "ladder", "dbar_level": level, "levels": rows})
    return plan, ref


def least_slack(ref: Reference, cfg: PlannerConfig, model: dw.SwitchModel) -> float:
    """The least predicted slack of the reference's closed dwell intervals (inf if it has none:
    a tour that never leaves its first region)."""
    pred = predicted_intervals(ref, cfg, model)
    closed = pred.loc[pred["closed"], "slack_s"]
    return float(closed.min()) if len(closed) else float("inf")


def finite(value: float) -> float | None:
    """``value`` for JSON: None where it is not finite."""
    return value if np.isfinite(value) else None


def hand_built_tour(loop: NonholonomicConfig) -> Reference:
    """Today's tour of the nonholonomic stage (whatever its ``reference.source``)."""
    tour = dataclasses.replace(loop, reference=dataclasses.replace(loop.reference, source="tour"))
    return loop_stage.desired_reference(tour)


def certify(loop: NonholonomicConfig, draws: int, ref: Reference, progress=lambda it: it) -> nh.LoopResult:
    """The nonholonomic stage's Monte Carlo (its draws, its start error) on ``ref``."""
    return loop_stage.simulate(loop, draws, progress=progress, reference=ref)[1]


def interval_table(events: pd.DataFrame, t_end: float) -> pd.DataFrame:
    """Every dwell interval of every draw (the nonholonomic stage's per-draw table), with the
    bound as a number (NaN where not certifiable)."""
    parts = [loop_stage.dwell_table(ev, t_end).assign(draw=int(d)) for d, ev in events.groupby("draw")]
    out = pd.concat(parts, ignore_index=True)
    out["bound_s"] = pd.to_numeric(out["bound_s"], errors="coerce")
    return out


def predicted_intervals(ref: Reference, cfg: PlannerConfig, model: dw.SwitchModel) -> pd.DataFrame:
    """The planned reference's intervals inside / outside the shrunk regions with the
    predicted (3-78) / (3-72) bounds chained from the start error."""
    r_in = cfg.loop.region_radius - cfg.margins.tracking_m
    starts, inside = timeline(ref.q_d[:, :2], ref.t, np.asarray(cfg.loop.landmarks, float), r_in)
    if not inside[0]:
        raise ValueError("the planned reference does not start inside a feedback region (Assumption 3.3)")
    ends = np.append(starts[1:], ref.t[-1])
    rho0 = dw.initial_rho_sq(np.asarray(cfg.loop.initial_error), float(ref.q_d[0, 2]), model)
    pred = dw.predict(ends - starts, rho0, model)
    return pd.DataFrame(
        {
            "feedback": pred.feedback,
            "start_s": starts,
            "end_s": ends,
            "duration_s": pred.duration,
            "rho_sq": pred.rho_sq,
            "bound_s": pred.bound,
            "slack_s": pred.slack,
            "closed": np.arange(len(starts)) < len(starts) - 1,
        }
    )


def smoothing_deviation(plan: tours.Plan, ref: Reference, cfg: PlannerConfig) -> float:
    """How much the smoothing changed what the smoothing margin protects: the distance to the
    regions. Each point of the smoothed reference is paired with the nearest point of the planned
    path within ``SHIFT_WINDOW_M`` of arc length (smoothing cuts corners, so equal arc lengths
    drift apart; the timing that changes with it is verified on the reference itself), and the
    change of the distance to the landmark nearest the planned point is taken, except where both
    points are inside that shrunk region (feedback either way). Obstacle clearance is checked on
    the reference directly."""
    s = np.arange(0.0, plan.s[-1], SHIFT_STEP_M)
    path = np.column_stack([np.interp(s, plan.s, plan.poses[:, i]) for i in (0, 1)])
    w = int(round(SHIFT_WINDOW_M / SHIFT_STEP_M))
    at = np.searchsorted(s, ref.v_d[:, 0] * ref.t)
    near = np.clip(at[:, None] + np.arange(-w, w + 1)[None], 0, len(s) - 1)
    d = np.linalg.norm(path[near] - ref.q_d[:, None, :2], axis=-1)
    paired = path[near[np.arange(len(near)), d.argmin(axis=1)]]
    centres = np.asarray(cfg.loop.landmarks, float)
    to_plan = np.linalg.norm(paired[:, None] - centres[None], axis=-1)
    k = to_plan.argmin(axis=1)
    plan_d, ref_d = to_plan[np.arange(len(k)), k], np.linalg.norm(ref.q_d[:, :2] - centres[k], axis=1)
    r_in = cfg.loop.region_radius - cfg.margins.tracking_m
    change = np.abs(ref_d - plan_d)
    change[(plan_d <= r_in) & (ref_d <= r_in)] = 0.0
    return float(change.max())


def summarise(
    name: str, cfg: PlannerConfig, ref: Reference, res: nh.LoopResult, world: World, wall: float
) -> tuple[dict, pd.DataFrame, pd.DataFrame]:
    """One planner's row of ch3_planner.csv, its events and its intervals."""
    events = pd.DataFrame({f: res.events[f] for f in nh.EVENT_FIELDS}).astype(
        {"draw": int, "step": int, "arrival": bool, "region": int, "certifiable": bool}
    )
    t_end = float(res.t[-1])
    iv = interval_table(events, t_end)
    loss = iv[iv["equation"].str.startswith("(3-72)")]
    fbk = iv[iv["equation"].str.startswith("(3-78)") & (iv["status"] != "open at end")]
    denied = world.denied
    row = {
        "planner": name,
        "coverage_fraction": covered(ref.q_d, build.sensor(cfg), denied).area / denied.area,
        "time_s": float(ref.t[-1]),
        "path_length_m": float(ref.v_d[0, 0]) * float(ref.t[-1]),  # v_d1 is constant on every tour
        "excursions": int((loss["draw"] == 0).sum()),
        "worst_dwell_ratio_3_72": float((loss["observed_s"] / loss["bound_s"]).max()) if len(loss) else 0.0,
        "min_dwell_slack_s_3_78": float((fbk["observed_s"] - fbk["bound_s"]).min())
        if len(fbk)
        else float("nan"),
        "dwell_violations": int((iv["status"] == "violated").sum()),
        "violating_draws": int(iv.loc[iv["status"] == "violated", "draw"].nunique()),
        "not_certifiable_intervals": int((iv["status"] == loop_stage.NOT_CERTIFIABLE).sum()),
        "draws": int(cfg.draws),
        "v1_max_u": float(res.stats["v1_max_u"].max()),
        "planning_wall_s": wall,
    }
    return row, events.assign(planner=name), iv.assign(planner=name)


def run(cfg: PlannerConfig, ctx: StageContext) -> dict[str, float]:
    loop = cfg.loop
    tour = hand_built_tour(loop)
    horizon = float(tour.t[-1])
    plans, refs, wall, model = plan_all(cfg, tour, ctx.log)
    refs, wall = {"tour": tour, **refs}, {"tour": 0.0, **wall}
    world = build.world(cfg)
    rows, events, intervals, curves = [], [], [], []
    for name in PLANNERS:
        ctx.log.info("certifying %s: %d draws", name, cfg.draws)
        res = certify(
            loop, cfg.draws, refs[name], progress=lambda it, n=name: ctx.progress(it, desc=f"planner {n}")
        )
        row, ev, iv = summarise(name, cfg, refs[name], res, world, wall[name])
        row["smoothing_deviation_m"] = (
            smoothing_deviation(plans[name], refs[name], cfg) if name in plans else 0.0
        )
        rows.append(row)
        events.append(ev)
        intervals.append(iv)
        t, frac = coverage_curve(
            refs[name].t, refs[name].q_d, build.sensor(cfg), world.denied, cfg.coverage_points
        )
        curves.append(pd.DataFrame({"planner": name, "t": t, "fraction": frac}))
        if name == "planned":
            np.savez(ctx.out / "trace.npz", t=res.t, q_d=refs[name].q_d[::2], **res.trace)
    ref = refs["planned"]
    save_npz(ctx.out / "plan.npz", **{f: getattr(ref, f) for f in REFERENCE_FIELDS}, h=np.float64(ref.h))
    save_npz(
        ctx.out / "references.npz",
        **{f"{n}_{f}": getattr(refs[n], f) for n in PLANNERS for f in REFERENCE_FIELDS},
    )
    pred = predicted_intervals(ref, cfg, model)
    pred.to_parquet(ctx.out / "predicted.parquet", index=False)
    (ctx.out / "plan.json").write_text(
        json.dumps(
            {
                "planner": "planned",
                "policy": POLICY["planned"],
                "seed": cfg.seed,
                "horizon_s": horizon,
                "speed": cfg.limits.speed,
                "calibration": {
                    # (3-72) at the least predicted departure error: the dwell budget of any excursion
                    "max_dwell_budget_s": dw.longest_excursion(model),
                    "scale_departure": model.scale_departure,
                    "scale_arrival": model.scale_arrival,
                },
                "steps": plans["planned"].steps,
                "predicted_intervals": json.loads(pred.to_json(orient="records")),
            },
            indent=1,
            sort_keys=True,
        )
    )
    table = pd.DataFrame(rows)
    table.to_parquet(ctx.out / "planners.parquet", index=False)
    pd.concat(intervals, ignore_index=True).to_parquet(ctx.out / "intervals.parquet", index=False)
    pd.concat(events, ignore_index=True).to_parquet(ctx.out / "events.parquet", index=False)
    pd.concat(curves, ignore_index=True).to_parquet(ctx.out / "coverage.parquet", index=False)
    by = table.set_index("planner")
    area, sensor, budget = world.denied.area, build.sensor(cfg), dw.longest_excursion(model)
    lim = cfg.limits
    ladder = next(step for step in plans["planned"].steps if step["kind"] == "ladder")
    metrics = {
        **{f"coverage_{n}": float(by.loc[n, "coverage_fraction"]) for n in PLANNERS},
        "coverage_ratio_planned_tour": float(
            by.loc["planned", "coverage_fraction"] / by.loc["tour", "coverage_fraction"]
        ),
        **{f"violations_{n}": float(by.loc[n, "dwell_violations"]) for n in PLANNERS},
        "planning_wall_s": float(by.loc["planned", "planning_wall_s"]),
        "predicted_min_slack_s": float(pred.loc[pred["closed"], "slack_s"].min()),
        # the disturbance-ladder level whose plan was kept, and how many levels were planned
        "ladder_level_planned": float(ladder["dbar_level"]),
        "ladder_levels": float(len(ladder["levels"])),
        # (3-72) at the least predicted departure error: the dwell budget of any excursion
        "max_dwell_budget_s": budget,
        "scale_departure": model.scale_departure,
        "scale_arrival": model.scale_arrival,
        # what no planner can exceed over the time budget (sweep bound, turn rates up to omega_max),
        # at the hand-built tour's speed and at c of (3-74), which every speed stays below; and one
        # excursion's share (turn rates up to omega_u)
        "coverage_ceiling_tour_speed": sensor.ceiling(horizon, float(tour.v_d[0, 0]), lim.omega_max, area),
        "coverage_ceiling_c": sensor.ceiling(horizon, loop.bounds.c, lim.omega_max, area),
        "excursion_ceiling_fraction": sensor.ceiling(budget, lim.speed, lim.omega_u, area),
    }
    (ctx.out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics
