"""Stage `relay_explorer` on the smoke preset: runner + report section, determinism, config rules."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipeline import runner
from pipeline.config import validate
from pipeline.errors import ConfigError
from pipeline.stage import AUDIT_COLUMNS, StageContext
from pipeline.stages import relay_explorer as stage
from pipeline.stages.report import paper_vs_ours

ROOT = Path(__file__).resolve().parents[2]
COLUMNS = {"table_2_1": ["parameter", "symbol", "paper_value", "value", "unit", "source"],
           "ch2_dwell_times": ["agent", "equation", "bound_s", "observed_max_s", "holds"],
           "ch2_events": ["event", "index", "t_paper_s", "t_s"],
           "ch2_error_bounds": ["agent", "quantity", "equation", "bound", "observed_max", "holds"]}


def compose_cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose("config", overrides=["experiment=smoke", *overrides])


def stage_config(*overrides: str) -> stage.RelayExplorerConfig:
    return validate(stage.RelayExplorerConfig, compose_cfg(*overrides).relay_explorer, "relay_explorer")


@pytest.fixture(scope="module")
def report_run(tmp_path_factory):
    """The stage through the runner (store, manifest), then its report section (figures unsaved)."""
    tmp = tmp_path_factory.mktemp("ch2")
    cfg = compose_cfg("target=relay_explorer", "tracking=none", f"paths.data={tmp / 'data'}",
                      f"paths.outputs={tmp / 'outputs'}")
    results = runner.run(cfg, "smoke")
    paper = OmegaConf.to_container(cfg.paper, resolve=True)
    used = validate(stage.RelayExplorerConfig, cfg.relay_explorer, "relay_explorer")
    return results, stage.report(used, results["relay_explorer"].path, paper)


def test_smoke_run_through_the_runner_gives_the_ch2_tables(report_run):
    results, sec = report_run
    for name, cols in COLUMNS.items():
        assert list(sec.tables[name].columns[:len(cols)]) == cols, name
    events = sec.tables["ch2_events"]
    first = events[(events["event"] == "service") & (events["index"] == 0)].iloc[0]
    assert abs(first["t_s"] - 8.0) < 1.0  # the first service lands near the paper's 8 s
    mc = sec.tables["ch2_montecarlo"]
    assert (mc["draws"] == 20).all()
    pinned = mc[mc["equation"] == "(2-50) re-derived"].iloc[0]
    assert pinned["violations"] == 0 and 0 < pinned["ratio_max"] <= 1
    audit = sec.audit.set_index("check")
    assert list(sec.audit.columns) == list(AUDIT_COLUMNS)
    assert not audit.loc["e_tilde_M_e > e_tilde_m_e", "holds"]
    assert audit.loc["e_tilde_M_r + e_tilde_M_e <= R_com", "holds"]
    pvo = paper_vs_ours([sec.paper_vs_ours])
    assert (pvo["quantity"].str.startswith("Table 2-1")).sum() >= 14
    assert (pvo["quantity"].str.startswith("ch2 service")).sum() == 4
    assert {f"fig_2_{i}" for i in range(1, 8)} | {"fig_2_montecarlo"} <= set(sec.figures)
    metrics = results["relay_explorer"].manifest["metrics"]
    assert metrics["dwell_bound_relay_s"] == pytest.approx(math.log(0.09 / 1e-6 + 1))
    assert metrics["dwell_observed_relay_s"] > metrics["dwell_bound_relay_s"]  # reported, never patched


def test_same_config_and_seed_give_identical_artifacts(report_run, tmp_path):
    results, _ = report_run
    ctx = StageContext(out=tmp_path, inputs={}, log=logging.getLogger("test"), progress=lambda it, **kw: it)
    stage.run(stage_config(), ctx)
    first = results["relay_explorer"].path
    assert (tmp_path / "result.json").read_bytes() == (first / "result.json").read_bytes()
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "montecarlo.parquet"),
                                  pd.read_parquet(first / "montecarlo.parquet"))


def test_sweep_keys_drive_the_relay_dwell_bound():
    cfg = stage_config("relay_explorer.k_r_hat=0.3", "relay_explorer.e_M_r=1.2")
    assert cfg.k_r_hat == 0.3 and cfg.e_M_r == 1.2
    assert stage.theory(cfg).dwell_bounds()["relay_printed"] == 0.0  # e_M,r = e^_M,r: no admissible loss
    cfg = stage_config("relay_explorer.k_r_hat=0.3")
    assert stage.theory(cfg).dwell_bounds()["relay_printed"] == pytest.approx(math.log(90001) / 0.6)


def test_table_2_1_interpolates_the_paper_values():
    cfg = compose_cfg("relay_explorer.k_r=0.4")
    paper = OmegaConf.to_container(cfg.paper, resolve=True)
    used = validate(stage.RelayExplorerConfig, cfg.relay_explorer, "relay_explorer")
    t21 = stage.table_2_1(used, paper["ch2"])
    row = t21.set_index("parameter").loc["k_r"]
    assert row["paper_value"] == 0.3 and row["value"] == 0.4


@pytest.mark.parametrize("override, key", [
    ("relay_explorer.plant_drift=quadratic", "relay_explorer.plant_drift"),
    ("relay_explorer.turn_radius=2.0", "relay_explorer.turn_radius"),
    ("relay_explorer.k_r=-1", "relay_explorer.k_r"),
    ("relay_explorer.dt=0", "relay_explorer.dt"),
])
def test_invalid_configs_name_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        stage_config(override)
