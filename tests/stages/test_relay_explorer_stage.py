"""Stage `relay_explorer` on the smoke preset: runner + report section, determinism, config rules,
calibration table and search."""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from pipeline import runner
from pipeline.config import MonteCarloConfig, validate
from pipeline.errors import ConfigError
from pipeline.sim import relay_explorer as rx
from pipeline.stage import AUDIT_COLUMNS, StageContext
from pipeline.stages.relay_explorer import calibrate, compute, present
from pipeline.stages.relay_explorer.schema import PLANT_DRIFTS, RelayExplorerConfig
from pipeline.stages.report import paper_vs_ours

ROOT = Path(__file__).resolve().parents[2]
COLUMNS = {"table_2_1": ["parameter", "symbol", "paper_value", "value", "unit", "source"],
           "ch2_dwell_times": ["agent", "equation", "bound_s", "observed_max_s", "holds"],
           "ch2_events": ["event", "index", "t_paper_s", "t_s"],
           "ch2_error_bounds": ["agent", "quantity", "equation", "bound", "observed_max", "holds"]}


def compose_cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose("config", overrides=["experiment=smoke", *overrides])


@pytest.fixture(scope="module")
def smoke_node() -> dict:
    return OmegaConf.to_container(compose_cfg().relay_explorer, resolve=True)


def stage_config(*overrides: str) -> RelayExplorerConfig:
    return validate(RelayExplorerConfig, compose_cfg(*overrides).relay_explorer, "relay_explorer")


@pytest.fixture(scope="module")
def report_run(tmp_path_factory):
    """The stage through the runner (store, manifest), then its report section (figures unsaved)."""
    tmp = tmp_path_factory.mktemp("ch2")
    cfg = compose_cfg("target=relay_explorer", "tracking=none", f"paths.data={tmp / 'data'}",
                      f"paths.outputs={tmp / 'outputs'}")
    results = runner.run(cfg, "smoke")
    paper = OmegaConf.to_container(cfg.paper, resolve=True)
    used = validate(RelayExplorerConfig, cfg.relay_explorer, "relay_explorer")
    return results, present.report(used, results["relay_explorer"].path, paper)


def test_smoke_run_through_the_runner_gives_the_ch2_tables(report_run):
    results, sec = report_run
    for name, cols in COLUMNS.items():
        assert list(sec.tables[name].columns[:len(cols)]) == cols, name
    events = sec.tables["ch2_events"]
    first = events[(events["event"] == "service") & (events["index"] == 0)].iloc[0]
    assert abs(first["t_s"] - 8.0) < 1.0  # the first service lands near the paper's 8 s
    mc_events = pd.read_parquet(results["relay_explorer"].path / "montecarlo_events.parquet")
    firsts = mc_events[(mc_events["event"] == "service") & (mc_events["index"] == 0)]
    assert len(firsts) == 20 and (firsts["t_s"] - 8.0).abs().max() < 1.0  # in every disturbance draw
    mc = sec.tables["ch2_montecarlo"]
    assert (mc["draws"] == 20).all()
    pinned = mc[mc["equation"] == "(2-50) re-derived"].iloc[0]
    assert pinned["violations"] == 0 and 0 < pinned["ratio_max"] <= 1
    audit = sec.audit.set_index("check")
    assert list(sec.audit.columns) == [*AUDIT_COLUMNS, "by_construction"]
    assert sec.audit["by_construction"].map(type).eq(bool).all()
    assert not audit.loc["e_tilde_M_e > e_tilde_m_e", "holds"]
    assert audit.loc["e_tilde_M_r + e_tilde_M_e <= R_com", "holds"]
    for check in ("c_r > 0", "e_tilde_M_r <= e_tilde_m_e"):
        assert not audit.loc[check, "holds"] and not audit.loc[check, "by_construction"]
    # the loop's relay estimator is (2-6): ||e~_r|| grows at most like d_r_bar t (a real check of the run)
    assert 0 < audit.loc["relay estimator is the observer (2-6)", "value"] <= 1
    assert audit.loc["(2-56) aims within turn_radius of the leader", "value"] == pytest.approx(0.5, abs=0.01)
    pvo = paper_vs_ours([sec.paper_vs_ours])
    assert (pvo["quantity"].str.startswith("Table 2-1")).sum() >= 14
    assert (pvo["quantity"].str.startswith("ch2 service")).sum() == 4
    kinds = pvo.set_index("quantity")["kind"]
    assert set(kinds[kinds.index.str.startswith("ch2 ")]) == {"calibrated"}
    assert set(kinds[kinds.index.str.startswith("Table 2-1")]) == {"input"}
    assert {f"fig_2_{i}" for i in range(1, 8)} | {"fig_2_montecarlo"} <= set(sec.figures)
    metrics = results["relay_explorer"].manifest["metrics"]
    assert metrics["dwell_bound_relay_s"] == pytest.approx(math.log(0.09 / 1e-6 + 1))
    assert metrics["dwell_observed_relay_s"] > metrics["dwell_bound_relay_s"]  # reported, never patched


def test_same_config_and_seed_give_identical_artifacts(report_run, tmp_path):
    results, _ = report_run
    ctx = StageContext(out=tmp_path, inputs={}, log=logging.getLogger("test"), progress=lambda it, **kw: it)
    compute.run(stage_config(), ctx)
    first = results["relay_explorer"].path
    assert (tmp_path / "result.json").read_bytes() == (first / "result.json").read_bytes()
    for name in ("montecarlo.parquet", "montecarlo_events.parquet", "calibration_events.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / name), pd.read_parquet(first / name))


def test_calibration_table_marks_the_fit_and_its_failure_modes(report_run):
    results, sec = report_run
    cal = sec.tables["ch2_calibration"]
    assert list(cal.columns[:4]) == ["parameter", "value", "event_time_mae_s", "services"]
    cfg = stage_config()
    assert len(cal) == cfg.calibration.variants + 1 and (cal["draws"].iloc[:-1] == 1).all()
    configured = cal[cal["configured"]]
    # the configured point, its repeats in each one-at-a-time block, and the Monte Carlo row
    assert len(configured) == 5 and configured["event_time_mae_s"].iloc[:4].nunique() == 1
    by = cal.set_index(["parameter", "value"])
    for lost in (("k_vrd", "1"), ("turn_radius", "0.4")):  # the relay never comes back
        assert not by.loc[lost, "relay_returns"] and by.loc[lost, "services"] == 1
        assert by.loc[lost, "event_time_mae_s"] > 5 * configured["event_time_mae_s"].iloc[0]
    mc = cal.iloc[-1]
    assert mc["draws"] == 20 and mc["relay_returns"] and mc["event_time_mae_sd_s"] < 0.1
    assert "calibrated" in sec.markdown and "never returns" in sec.markdown
    # the configured variant is the recorded run (same disturbance, same design values)
    assert configured["event_time_mae_s"].iloc[0] == pytest.approx(sec.summary["event_time_mae_s"], abs=1e-9)


def test_sweep_keys_drive_the_relay_dwell_bound():
    cfg = stage_config("relay_explorer.k_r_hat=0.3", "relay_explorer.e_M_r=1.2")
    assert cfg.k_r_hat == 0.3 and cfg.e_M_r == 1.2
    assert compute.theory(cfg).dwell_bounds()["relay_printed"] == 0.0  # e_M,r = e^_M,r: no admissible loss
    cfg = stage_config("relay_explorer.k_r_hat=0.3")
    assert compute.theory(cfg).dwell_bounds()["relay_printed"] == pytest.approx(math.log(90001) / 0.6)


def test_table_2_1_interpolates_the_paper_values():
    cfg = compose_cfg("relay_explorer.k_r=0.4")
    paper = OmegaConf.to_container(cfg.paper, resolve=True)
    used = validate(RelayExplorerConfig, cfg.relay_explorer, "relay_explorer")
    t21 = present.table_2_1(used, paper["ch2"])
    row = t21.set_index("parameter").loc["k_r"]
    assert row["paper_value"] == 0.3 and row["value"] == 0.4


@pytest.mark.parametrize("override, key", [
    ("relay_explorer.plant_drift=quadratic", "relay_explorer.plant_drift"),
    ("relay_explorer.turn_radius=2.0", "relay_explorer.turn_radius"),
    ("relay_explorer.k_r=-1", "relay_explorer.k_r"),
    ("relay_explorer.dt=0", "relay_explorer.dt"),
    ("relay_explorer.horizon_s=1e9", "relay_explorer.horizon_s"),
    ("relay_explorer.horizon_s=inf", "relay_explorer.horizon_s"),
    ("relay_explorer.dt=1e-7", "relay_explorer.dt"),                   # 3e8 steps
    ("relay_explorer.dt=40.0", "relay_explorer.dt"),                   # not < horizon_s
    ("relay_explorer.montecarlo.draws=100000000", "relay_explorer.montecarlo.draws"),
    ("relay_explorer.x_r_init=[nan,-5.3]", "relay_explorer.x_r_init"),
    ("relay_explorer.x_r_init=[5.3,inf]", "relay_explorer.x_r_init"),
    ("relay_explorer.omega=nan", "relay_explorer.omega"),
    ("relay_explorer.omega=0.0", "relay_explorer.omega"),
    ("relay_explorer.region.center=[nan,0.0]", "relay_explorer.region.center"),
    ("relay_explorer.region.center=[1.0,-1.0]", "relay_explorer.region"),  # F overlaps the explored area
    ("relay_explorer.region.radius=7.0", "relay_explorer.region"),
    ("relay_explorer.adjacency=[[0.0,nan],[nan,0.0]]", "relay_explorer.adjacency"),
    ("relay_explorer.calibration.turn_radius=[0.8,2.0]", "relay_explorer.calibration.turn_radius"),
    ("relay_explorer.calibration.x_r_init=[[5.3,-5.3,1.0]]", "relay_explorer.calibration.x_r_init"),
    ("relay_explorer.calibration.k_vrd=[nan]", "relay_explorer.calibration.k_vrd"),
    ("relay_explorer.seed=-1", "relay_explorer.seed"),
])
def test_invalid_configs_name_the_key(smoke_node, override, key):
    """Each override parsed as the CLI parses it (Hydra's grammar: nan, inf, lists), applied to the
    smoke preset's resolved node, then validated."""
    parsed = OverridesParser.create().parse_override(override)
    node = OmegaConf.create(copy.deepcopy(smoke_node))
    OmegaConf.update(node, parsed.key_or_group.removeprefix("relay_explorer."), parsed.value())
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + ":"):
        validate(RelayExplorerConfig, node, "relay_explorer")


def test_footprint_names_the_key_whose_arrays_grow():
    paper = stage_config("experiment=paper")
    base = dict(paper.footprint())
    assert set(base) == {"horizon_s", "montecarlo.draws", "calibration"}
    assert 0 < sum(base.values()) < 1 << 30  # the paper preset fits in well under 1 GiB
    more = dict(dataclasses.replace(paper, montecarlo=MonteCarloConfig(draws=100_000)).footprint())
    assert more["montecarlo.draws"] > 20 * base["montecarlo.draws"] and more["horizon_s"] == base["horizon_s"]
    longer = dict(dataclasses.replace(paper, horizon_s=640.0).footprint())
    assert longer["horizon_s"] == pytest.approx(10 * base["horizon_s"], rel=1e-3)


def test_registration_imports_nothing_heavy():
    code = ("import sys; import pipeline.stages.relay_explorer; "
            "print(sorted(m for m in ('numpy', 'pandas', 'matplotlib', 'pybullet', 'torch', 'scipy') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
    assert PLANT_DRIFTS == rx.PLANT_DRIFTS  # the schema's copy of the simulator's names


def test_steady_keeps_points_whose_grid_neighbours_all_cycle():
    ok = np.ones((3, 4), bool)
    ok[0, 0] = False
    np.testing.assert_array_equal(calibrate.steady(ok), [[0, 0, 1, 1], [0, 1, 1, 1], [1, 1, 1, 1]])


def test_calibration_search_ranks_the_grid_and_is_deterministic():
    """A 2 x 2 x 1 grid on the smoke preset: steady points first, then by MAE; k_vrd = 1 fails."""
    grid = "relay_explorer.calibration."
    cfg = stage_config(f"{grid}k_vrd=[1.0,2.0]", f"{grid}turn_radius=[0.6,0.8]",
                       f"{grid}x_r_init=[[5.3,-5.3]]", f"{grid}search_draws=1")
    paper = present.paper_events({"events": {"feedback_region_entries_s": [0, 19], "services_s": [8, 25]}})
    table = calibrate.search(cfg, paper)
    assert len(table) == 4 and table.equals(calibrate.search(cfg, paper))
    assert not table.loc[table["k_vrd"] == 1.0, "cycles"].any()
    assert table["steady"].is_monotonic_decreasing
    steady = table[table["steady"]]
    assert steady["event_time_mae_s"].is_monotonic_increasing
