"""Stage `planner` on the smoke preset: tables, figures, the plan artifact (contract with
`nonholonomic`), certification, determinism, and bad input."""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
from itertools import islice
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipeline.artifacts import load_npz
from pipeline.config import validate
from pipeline.errors import ConfigError
from pipeline.planning import dwell as dw
from pipeline.planning.world import covered
from pipeline.sim.tour import region_membership
from pipeline.stage import AUDIT_COLUMNS, StageContext
from pipeline.stages.nonholonomic import compute as loop_compute
from pipeline.stages.planner import build, compute, present
from pipeline.stages.planner.schema import PLANNERS, PlannerConfig

ROOT = Path(__file__).resolve().parents[2]
TRIANGLE = "[[[-0.3,-0.3],[0.3,-0.3],[0.3,0.3]]]"  # an obstacle over landmark 1
METRICS = (
    "coverage_fraction",
    "time_s",
    "path_length_m",
    "excursions",
    "worst_dwell_ratio_3_72",
    "min_dwell_slack_s_3_78",
    "dwell_violations",
    "planning_wall_s",
)


def smoke_config(*overrides: str) -> tuple[PlannerConfig, dict]:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose("config", overrides=["experiment=smoke", *overrides])
    return validate(PlannerConfig, cfg.planner, "planner"), OmegaConf.to_container(cfg.paper, resolve=True)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    cfg, paper = smoke_config()
    out = tmp_path_factory.mktemp("planner")
    ctx = StageContext(out=out, inputs={}, log=logging.getLogger("test"), progress=lambda it, **kw: it)
    metrics = compute.run(cfg, ctx)
    return cfg, out, metrics, present.report(cfg, out, paper)


def test_smoke_tables_figures_and_audit(smoke):
    cfg, out, metrics, sec = smoke
    table = sec.tables["ch3_planner"]
    assert table["planner"].tolist() == list(PLANNERS) and set(METRICS) <= set(table.columns)
    budget = table.set_index("planner").loc["tour", "time_s"]
    assert (table["draws"] == cfg.draws).all() and (table["time_s"] <= budget).all()
    assert set(sec.figures) == {"fig_3_plan", "fig_3_plan_compare", "fig_3_plan_errors"}
    assert list(sec.audit.columns[:6]) == list(AUDIT_COLUMNS)
    assert sec.audit["holds"].all(), sec.audit[~sec.audit["holds"]].to_string()
    intervals = sec.tables["ch3_plan_intervals"]
    assert intervals["equation"].iloc[0] == "(3-78) min" and (intervals["violated"] == 0).all()
    assert {
        "plan.npz",
        "plan.json",
        "references.npz",
        "planners.parquet",
        "intervals.parquet",
        "coverage.parquet",
        "trace.npz",
        "metrics.json",
    } <= {p.name for p in out.iterdir()}


def test_planned_tour_is_certified_and_the_lawnmower_is_not(smoke):
    by = smoke[3].tables["ch3_planner"].set_index("planner")
    assert by.loc["planned", "dwell_violations"] == 0 and by.loc["planned", "not_certifiable_intervals"] == 0
    assert by.loc["planned", "worst_dwell_ratio_3_72"] < 1 and by.loc["planned", "min_dwell_slack_s_3_78"] > 0
    assert by.loc["lawnmower", "dwell_violations"] > 0 and by.loc["lawnmower", "worst_dwell_ratio_3_72"] > 1
    assert by.loc["tour", "dwell_violations"] == 0
    assert ((by["coverage_fraction"] > 0) & (by["coverage_fraction"] < 1)).all()
    metrics = smoke[2]  # the sweep bound holds for every tour, and c's ceiling is above the tour speed's
    assert (by["coverage_fraction"] <= metrics["coverage_ceiling_tour_speed"]).all()
    assert metrics["coverage_ceiling_tour_speed"] < metrics["coverage_ceiling_c"]
    curves = pd.read_parquet(smoke[1] / "coverage.parquet")
    assert all((np.diff(c["fraction"]) >= -1e-12).all() for _, c in curves.groupby("planner"))


def test_camera_plan_covers_twice_the_hand_built_tour_with_no_dwell_violation():
    # the goal with the chapter-3 camera (1.5 m range) in the smoke preset: the paper
    # world, the same time budget, speed and footprint for both tours
    cfg, _ = smoke_config("planner.sensor.model=camera")
    tour = compute.hand_built_tour(cfg.loop)
    plans, refs, _, _ = compute.plan_all(cfg, tour, names=("planned",))
    ref, world, sensor = refs["planned"], build.world(cfg), build.sensor(cfg)
    assert ref.t[-1] <= tour.t[-1] + 1e-9 and ref.v_d[0, 0] == pytest.approx(tour.v_d[0, 0])
    ratio = covered(ref.q_d, sensor, world.denied).area / covered(tour.q_d, sensor, world.denied).area
    assert ratio >= 2.0
    row = compute.summarise("planned", cfg, ref, compute.certify(cfg.loop, cfg.draws, ref), world, 0.0)[0]
    assert row["dwell_violations"] == 0 and row["not_certifiable_intervals"] == 0
    assert row["v1_max_u"] < cfg.loop.bounds.c  # (3-74)'s premise holds on every draw
    assert compute.smoothing_deviation(plans["planned"], ref, cfg) <= cfg.margins.smoothing_m
    pred = compute.predicted_intervals(ref, cfg, build.switch_model(cfg))
    assert (pred.loc[pred["closed"], "slack_s"] >= 0).all()


def test_plan_artifact_is_a_reference_the_loop_can_follow(smoke):
    cfg, out, _, _ = smoke
    assert set(load_npz(out / "plan.npz")) == {"t", "q_d", "v_d", "dv_d", "h"}
    ref = loop_compute.planned_reference(out / "plan.npz", cfg.loop.dt / 2, cfg.loop)  # the loop's own reader
    np.testing.assert_allclose(np.diff(ref.t), ref.h, atol=1e-12)
    assert ref.t[-1] <= compute.hand_built_tour(cfg.loop).t[-1] + 1e-9  # within the tour's time budget
    dq = np.gradient(ref.q_d, ref.h, axis=0)
    s_v = np.column_stack(
        [np.cos(ref.q_d[:, 2]) * ref.v_d[:, 0], np.sin(ref.q_d[:, 2]) * ref.v_d[:, 0], ref.v_d[:, 1]]
    )
    np.testing.assert_allclose(dq[2:-2], s_v[2:-2], atol=2e-3)  # (3-6)
    inside, _ = region_membership(
        ref.q_d[[0, -1], 0],
        ref.q_d[[0, -1], 1],
        np.asarray(cfg.loop.landmarks, float),
        cfg.loop.region_radius,
    )
    assert inside.all()  # starts and ends in a feedback region
    plan = json.loads((out / "plan.json").read_text())
    trips = [s for s in plan["steps"] if s["kind"] == "excursion"]
    assert trips and all(s["duration_s"] < s["max_dwell_s"] for s in trips)


def test_calibration_scales_the_predictions_down_from_tuning_draws():
    cfg, _ = smoke_config("planner.calibration.draws=2")
    base = build.switch_model(cfg)
    model = compute.calibrate(cfg, compute.hand_built_tour(cfg.loop), base)
    assert 0 < model.scale_departure < 1 and 0 < model.scale_arrival < 1
    assert compute.calibrate(smoke_config()[0], compute.hand_built_tour(cfg.loop), base) == base  # 0 draws


def with_dbar(cfg: PlannerConfig, d: tuple[float, float, float]) -> PlannerConfig:
    """``cfg`` with the loop's disturbance bound d-bar = ``d`` (d-bar_4 stays above d_1 + d_2)."""
    loop = cfg.loop
    return dataclasses.replace(
        cfg, loop=dataclasses.replace(loop, disturbance=dataclasses.replace(loop.disturbance, dbar=list(d)))
    )


def test_planned_coverage_never_rises_with_the_disturbance_bound():
    # one greedy plan per d-bar (main before the ladder) covered 23.9 % at 0.008 and 24.1 % at
    # 0.010 on this world, then 22.2 % at 0.012: the ladder makes it non-increasing by construction
    base, _ = smoke_config()
    denied, sensor, tour = build.world(base).denied, build.sensor(base), compute.hand_built_tour(base.loop)
    coverage = []
    for d in (0.008, 0.010, 0.012):
        _, refs, _, _ = compute.plan_all(with_dbar(base, (d, d, d)), tour, names=("planned",))
        coverage.append(covered(refs["planned"].q_d, sensor, denied).area / denied.area)
    assert coverage[0] >= coverage[1] >= coverage[2], coverage
    assert coverage[1] > coverage[2]  # the sweep does fall, not only stay flat


def test_dwell_predictions_loosen_as_dbar_falls_and_a_dominating_level_is_tighter():
    # what the ladder's monotonicity rests on: for the same interval durations, a componentwise
    # smaller d-bar predicts no larger errors, no longer (3-78) minima and no shorter (3-72)
    # maxima; and the level (s, s, s) of build.dominating_level predicts at least as tightly
    base, _ = smoke_config()
    vectors = [(0.004, 0.004, 0.004), (0.006, 0.004, 0.009), (0.01, 0.01, 0.01), (0.012, 0.01, 0.011)]
    models = [build.switch_model(with_dbar(base, d)) for d in vectors]
    levels = [build.level_model(models[0], build.dominating_level(list(d))) for d in vectors]
    for durations in np.random.default_rng(0).uniform(0.3, 4.0, size=(30, 9)):
        for tight, loose in [*zip(models[1:], models[:-1]), *zip(levels, models)]:
            a, b = dw.predict(durations, 0.02, tight), dw.predict(durations, 0.02, loose)
            fb = a.feedback
            assert (a.rho_sq >= b.rho_sq - 1e-15).all()
            assert (a.bound[fb] >= b.bound[fb] - 1e-12).all() and (a.bound[~fb] <= b.bound[~fb] + 1e-12).all()
    # the level of a diagonal d-bar is that loop's own prediction
    assert build.dominating_level([0.01, 0.01, 0.01]) == pytest.approx(0.01)
    assert (levels[2].bp.dbar, levels[2].dbar_xy, levels[2].dbar_th) == pytest.approx(
        (models[2].bp.dbar, models[2].dbar_xy, models[2].dbar_th)
    )


def test_ladder_levels_are_absolute_and_a_smaller_dbar_starts_no_later():
    base, _ = smoke_config()
    base = dataclasses.replace(base, search=dataclasses.replace(base.search, ladder_per_doubling=4))

    def levels(d, n):
        return list(islice(build.ladder(with_dbar(base, d)), n))

    low, high = levels((0.004, 0.004, 0.004), 12), levels((0.009, 0.003, 0.006), 4)
    start = low.index(high[0])  # the same floats, whatever the loop's d-bar
    assert low[start : start + 4] == high and start > 0
    assert high[0] >= build.dominating_level([0.009, 0.003, 0.006]) > low[start - 1]
    assert levels((1e-4, 1e-4, 1e-4), 1) == [0.0025]  # below the floor: from the floor


def test_plans_are_identical_for_one_seed(tmp_path):
    cfg, _ = smoke_config()
    tour = compute.hand_built_tour(cfg.loop)
    outs = []
    for name in ("a", "b"):
        plans, refs, _, _ = compute.plan_all(cfg, tour)
        path = tmp_path / f"{name}.npz"
        arrays = {f"{n}_{f}": getattr(refs[n], f) for n in refs for f in compute.REFERENCE_FIELDS}
        compute.save_npz(path, **arrays)
        outs.append((path.read_bytes(), json.dumps(plans["planned"].steps, sort_keys=True)))
    assert outs[0] == outs[1]


@pytest.mark.parametrize(
    "override, key",
    [
        (
            "planner.area=[[10.,10.],[12.,10.],[12.,12.],[10.,12.]]",
            "planner.area: contains no feedback region",
        ),
        (
            "world.landmarks=[[0.,0.],[1.,0.],[6.,0.],[4.5,2.6],[1.5,2.6]]",
            "planner.loop.region_radius: regions overlap",
        ),
        ("planner.limits.omega_max=0.5", "planner.limits.omega_max: too low for the (3-78) minimum"),
        (f"planner.obstacles={TRIANGLE}", "planner.obstacles.0: covers a landmark"),
        (
            "nonholonomic.disturbance.dbar=[0.2,0.2,0.2]",
            "planner.loop.bounds.e_M: the (3-72) maximum dwell-time",
        ),
        ("planner.limits.speed=0.9", "planner.limits.speed: must be below c"),
        ("planner.area=[[-1.5,-1.5],[9.5,-1.5],[9.5,4.1],[-1.5,4.1]]", "planner.area: must lie inside"),
        ("planner.sensor.model=lidar", "planner.sensor.model: must be one of disc, camera"),
        (
            "planner.sensor.model=camera planner.sensor.range_m=0.4",
            "planner.sensor.range_m: must exceed 0.433 m",
        ),
        ("planner.sensor.radius_m=1e300", "planner.sensor.radius_m: must be <= "),
        (
            "planner.sensor.model=camera planner.sensor.range_m=1e300",
            "planner.sensor.range_m: must be <= ",
        ),
    ],
)
def test_bad_input_is_one_line_naming_the_key(override, key):
    with pytest.raises(ConfigError) as err:
        smoke_config(*override.split())
    message = str(err.value)
    assert message.startswith(key) and "\n" not in message, message


def test_bad_input_from_the_command_line_exits_2_and_writes_nothing(tmp_path):
    args = [
        sys.executable,
        "-m",
        "pipeline",
        "experiment=smoke",
        "target=planner",
        f"paths.data={tmp_path / 'd'}",
        f"paths.outputs={tmp_path / 'o'}",
        f"planner.obstacles={TRIANGLE}",
    ]
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "config error: planner.obstacles.0: covers a landmark (the centre of a feedback region)"
    ]
    assert not (tmp_path / "d").exists() and not (tmp_path / "o").exists()
