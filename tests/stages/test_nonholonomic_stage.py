"""Stage `nonholonomic` on the smoke preset: tables, Monte Carlo, violations, step size."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipeline.config import validate
from pipeline.errors import DataError
from pipeline.stage import AUDIT_COLUMNS, StageContext
from pipeline.stages.nonholonomic import STAGE, compute, params, present
from pipeline.stages.nonholonomic.schema import NonholonomicConfig

ROOT = Path(__file__).resolve().parents[2]
NO_NAN_TABLES = ("ch3_dwell_times", "ch3_error_bounds", "ch3_montecarlo")


def smoke_config(*overrides: str) -> tuple[NonholonomicConfig, dict]:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose("config", overrides=["experiment=smoke", *overrides])
    paper = OmegaConf.to_container(cfg.paper, resolve=True)
    return validate(NonholonomicConfig, cfg.nonholonomic, "nonholonomic"), paper


def run_stage(cfg: NonholonomicConfig, out: Path) -> dict[str, float]:
    ctx = StageContext(out=out, inputs={}, log=logging.getLogger("test"), progress=lambda it, **kw: it)
    return compute.run(cfg, ctx)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    cfg, paper = smoke_config()
    out = tmp_path_factory.mktemp("nonholonomic")
    metrics = run_stage(cfg, out)
    return cfg, out, metrics, present.report(cfg, out, paper)


def test_smoke_tables_and_figures(smoke):
    cfg, out, metrics, sec = smoke
    assert cfg.montecarlo.draws == 20
    dwell, errors = sec.tables["ch3_dwell_times"], sec.tables["ch3_error_bounds"]
    assert {"interval", "equation", "bound_s", "observed_s", "holds"} <= set(dwell.columns)
    assert {"quantity", "equation", "bound", "observed_max", "holds"} <= set(errors.columns)
    for name in NO_NAN_TABLES:
        assert not sec.tables[name].isna().any().any(), name
    assert metrics["visits"] >= 4 and metrics["certifiable_intervals"] >= 9
    eqs = dwell["equation"].tolist()
    assert eqs[0].startswith("(3-78)") and all(a != b for a, b in zip(eqs, eqs[1:]))  # alternating
    assert dwell["status"].iloc[:-1].eq("holds").all() and metrics["dwell_violations"] == 0
    assert errors["holds"].all()
    assert set(sec.figures) == {"fig_3_sim_traj", "fig_3_sim_errors", "fig_3_montecarlo", "fig_3_circle"}
    assert list(sec.audit.columns) == list(AUDIT_COLUMNS) and sec.audit["holds"].all()
    assert {"trace.npz", "events.parquet", "draws.parquet", "circle.npz", "metrics.json"} <= {
        p.name for p in out.iterdir()}


def test_montecarlo_20_draws_stay_under_every_certifiable_bound(smoke):
    mc = smoke[3].tables["ch3_montecarlo"]
    assert (mc["draws"] == 20).all() and (mc["certifiable_draws"] == 20).all()
    assert (mc["violating_draws"] == 0).all()
    assert (mc["ratio_max"].astype(float) <= 1.0 + compute.HOLD_TOL).all()
    assert (mc["ratio_min"].astype(float) > 0).all()
    per_draw = pd.read_parquet(smoke[1] / "draws.parquet")
    assert len(per_draw) == 20 and per_draw["e_3_54"].nunique() == 20  # distinct disturbance draws


def test_circle_mode_tracks_within_tolerance(smoke):
    circle = smoke[3].tables["ch3_circle_tracking"]
    row = circle.iloc[0]
    assert row["value"] < row["tolerance"] and bool(row["holds"])
    assert circle.iloc[2]["value"] > 0.2  # started off the circle


def test_a_config_breaking_the_dwell_conditions_still_runs_and_says_where(tmp_path):
    cfg, paper = smoke_config("nonholonomic.reference.speed=0.25", "nonholonomic.reference.laps=0.45",
                              "nonholonomic.montecarlo.draws=2", "nonholonomic.circle.enabled=false",
                              "nonholonomic.bounds.e_T=0.8")
    metrics = run_stage(cfg, tmp_path)
    sec = present.report(cfg, tmp_path, paper)
    dwell = sec.tables["ch3_dwell_times"]
    loss = dwell[dwell["equation"].str.startswith("(3-72)")]
    assert (loss["status"] == "violated").any() and metrics["dwell_violations"] > 0
    # e_T below the ultimate ball: every (3-78) row is not certifiable, never NaN
    fbk = dwell[dwell["equation"].str.startswith("(3-78)")]
    assert (fbk["bound_s"] == compute.NOT_CERTIFIABLE).all()
    for name in NO_NAN_TABLES:
        assert not sec.tables[name].isna().any().any(), name
    audit = sec.audit.set_index("check")
    assert not audit.loc["loss-of-feedback intervals breaking (3-72)", "holds"]
    assert "loss of feedback 1" in audit.loc["loss-of-feedback intervals breaking (3-72)", "note"]
    assert not audit.loc["e_T > sqrt(3)(sqrt(beta_1) + beta_3)", "holds"]
    assert "fig_3_circle" not in sec.figures


def test_halving_dt_changes_the_tables_little(smoke):
    """Switch times move by at most one step; bounds and maxima by < 3 % (stated tolerance)."""
    cfg = smoke[0]
    tables = []
    for dt in (cfg.dt, cfg.dt / 2):
        ref, res, _ = compute.simulate(dataclasses.replace(cfg, dt=dt), draws=1)
        ev = pd.DataFrame(res.events)
        tr = {**res.trace, "q_d": ref.q_d[::2]}
        tables.append((compute.dwell_table(ev, float(res.t[-1])),
                       present.error_rows(tr, tr["q_d"], res.t, ev, params.bound_params(cfg))))
    (d1, e1), (d2, e2) = tables
    assert d1["interval"].tolist() == d2["interval"].tolist()
    np.testing.assert_allclose(d1["observed_s"], d2["observed_s"], atol=2 * cfg.dt)
    np.testing.assert_allclose(d1["bound_s"].astype(float), d2["bound_s"].astype(float), rtol=0.03)
    np.testing.assert_allclose(e1["observed_max"], e2["observed_max"], rtol=0.03)
    np.testing.assert_allclose(e1["worst_ratio"], e2["worst_ratio"], rtol=0.03)


def test_draw_zero_does_not_depend_on_the_batch_size():
    cfg, _ = smoke_config()
    a = compute.disturbances(cfg, 1)
    b = compute.disturbances(cfg, 5)
    np.testing.assert_array_equal(a(np.array([0.3, 7.0]))[0], b(np.array([0.3, 7.0]))[0])


def test_same_config_and_seed_give_identical_artifacts(tmp_path):
    overrides = ("nonholonomic.reference.laps=0.3", "nonholonomic.montecarlo.draws=3",
                 "nonholonomic.circle.enabled=false")
    cfg, _ = smoke_config(*overrides)
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        out.mkdir()
        run_stage(cfg, out)
    for name in ("events.parquet", "draws.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(outs[0] / name), pd.read_parquet(outs[1] / name))
    other, _ = smoke_config(*overrides, "seed=1")
    run_stage(other, tmp_path)
    assert not pd.read_parquet(tmp_path / "draws.parquet").equals(pd.read_parquet(outs[0] / "draws.parquet"))


def test_zero_disturbance_tables_have_no_nan(tmp_path):
    cfg, paper = smoke_config("nonholonomic.disturbance.fill=0.0", "nonholonomic.montecarlo.draws=2",
                              "nonholonomic.reference.laps=0.3", "nonholonomic.circle.enabled=false")
    run_stage(cfg, tmp_path)
    sec = present.report(cfg, tmp_path, paper)
    errors = sec.tables["ch3_error_bounds"].set_index("equation")
    assert errors.loc["(3-76)", "observed_max"] == 0.0 and bool(errors.loc["(3-76)", "holds"])
    for name in NO_NAN_TABLES:
        assert not sec.tables[name].isna().any().any(), name


@pytest.mark.parametrize("overrides, key", [
    (["nonholonomic.dt=inf"], "nonholonomic.dt"),
    (["nonholonomic.dt=2.5"], "nonholonomic.dt"),  # no RK4 step inside the shortest region pass
    (["nonholonomic.projection.lo=[nan,-2.0,-6.3]"], "nonholonomic.projection.lo"),
    (["world.landmarks=[[0.0,0.0],[3.0,0.0],[6.0,0.0]]", "nonholonomic.reference.order=[0,1,2]"],
     "nonholonomic.reference.order"),  # the closed tour reverses at landmark 3
    (["nonholonomic.circle.settle_s=40.0"], "nonholonomic.circle.settle_s"),
    (["world.region_radius=1.6"], "nonholonomic.region_radius"),  # regions overlap (Assumption 3.4)
    (["nonholonomic.reference.pass_offset_m=0.9"], "nonholonomic.reference.pass_offset_m"),
    (["nonholonomic.reference.source=plan"], "nonholonomic.reference.source"),
])
def test_bad_configs_are_one_line_errors_naming_the_key(overrides, key, one_line_config_error):
    one_line_config_error(lambda: smoke_config(*overrides), key)


def test_footprint_names_the_draws_that_cannot_fit():
    cfg, _ = smoke_config()
    big = dataclasses.replace(cfg, montecarlo=dataclasses.replace(cfg.montecarlo, draws=10**8))
    assert dict(big.footprint())["montecarlo.draws"] > 1e12 > dict(cfg.footprint())["montecarlo.draws"]


def test_a_planned_reference_drives_the_loop(tmp_path):
    """source = planned reads the planner's plan.npz; a plan equal to the tour gives the tour's run."""
    cfg, _ = smoke_config("nonholonomic.reference.laps=0.3", "nonholonomic.montecarlo.draws=2",
                          "nonholonomic.circle.enabled=false")
    ref = compute.desired_reference(cfg)
    plan_dir = tmp_path / "planner"
    plan_dir.mkdir()
    np.savez(plan_dir / compute.PLAN, t=ref.t, q_d=ref.q_d, v_d=ref.v_d, dv_d=ref.dv_d, h=ref.h)
    planned = dataclasses.replace(cfg, reference=dataclasses.replace(cfg.reference, source="planned"))
    assert STAGE.inputs(planned) == ("planner",) and STAGE.inputs(cfg) == ()
    out = tmp_path / "out"
    out.mkdir()
    ctx = StageContext(out=out, inputs={"planner": plan_dir}, log=logging.getLogger("test"),
                       progress=lambda it, **kw: it)
    compute.run(planned, ctx)
    _, res, _ = compute.simulate(cfg, 2, reference=ref)
    np.testing.assert_array_equal(pd.read_parquet(out / "events.parquet")["t"], res.events["t"])
    np.savez(plan_dir / compute.PLAN, t=ref.t, q_d=ref.q_d, v_d=ref.v_d, dv_d=ref.dv_d, h=2 * ref.h)
    with pytest.raises(DataError, match="plan.npz: step h"):
        compute.desired_reference(planned, plan=plan_dir / compute.PLAN)
