"""Chapter 4 stages on the smoke preset: the three cases end to end, the report, bad input."""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from tqdm import tqdm

from pipeline.config import validate
from pipeline.errors import ConfigError, DataError
from pipeline.stage import StageContext
from pipeline.stages import adaptive, drift_data, drift_pretrain

CONF = Path(__file__).resolve().parents[2] / "conf"


def compose_cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose("config", overrides=["experiment=smoke", *overrides])


def ctx(out: Path, **inputs: Path) -> StageContext:
    out.mkdir(parents=True)
    return StageContext(
        out=out,
        inputs=inputs,
        log=logging.getLogger("test"),
        progress=lambda it=None, **kw: tqdm(it, disable=True, **kw),
    )


def run_all(root: Path, *overrides: str):
    cfg = compose_cfg(*overrides)
    data_cfg = validate(drift_data.DriftDataConfig, cfg.drift_data, "drift_data")
    pre_cfg = validate(drift_pretrain.DriftPretrainConfig, cfg.drift_pretrain, "drift_pretrain")
    ad_cfg = validate(adaptive.AdaptiveConfig, cfg.adaptive, "adaptive")
    drift_data.run(data_cfg, ctx(root / "data"))
    pre_metrics = drift_pretrain.run(pre_cfg, ctx(root / "pre", drift_data=root / "data"))
    metrics = adaptive.run(ad_cfg, ctx(root / "ad", drift_pretrain=root / "pre"))
    return ad_cfg, pre_metrics, metrics, cfg


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("ch4")
    return (root, *run_all(root))


def test_paper_values_reach_the_stage_configs():
    cfg = compose_cfg("experiment=paper")
    ad = validate(adaptive.AdaptiveConfig, cfg.adaptive, "adaptive")
    assert (ad.gains.k, ad.gains.k_s, ad.gains.Gamma_W) == (75, 0.05, 500)
    assert ad.gains.Gamma_theta == [0.1, 0.05] and ad.x0 == [-5, 8] and ad.theta_hat0 == [6, 6]
    assert [(r.start, r.end) for r in ad.retraining.reference] == [(25.0, 37.4), (62.4, 68.3)]
    assert ad.horizon_s == 100 and ad.retraining.period_s == 25
    pre = validate(drift_pretrain.DriftPretrainConfig, cfg.drift_pretrain, "drift_pretrain")
    assert pre.dnn.layers == [10, 5, 8, 2] and pre.lm.split == [0.7, 0.15, 0.15]


def test_smoke_runs_all_three_cases(smoke):
    root, cfg, pre_metrics, metrics, _ = smoke
    for case in "ABC":
        for dnn in ("DNN1", "DNN2", "DNN3"):
            assert np.isfinite(metrics[f"{case}_{dnn}_rmse_e"])
    assert pre_metrics["A_epochs"] >= 1 and "C_epochs" not in pre_metrics
    rows = json.loads((root / "ad" / "retraining.json").read_text())
    assert len(rows) == 6 and {r["case"] for r in rows} == set("ABC")
    assert all(r["end_s"] > r["start_s"] for r in rows)
    assert (root / "ad" / "pretrain_curve_A.npz").exists()


def test_report_builds_table_4_1_and_figures(smoke):
    root, cfg, _, _, full = smoke
    from omegaconf import OmegaConf

    paper = OmegaConf.to_container(full.paper, resolve=True)
    sec = adaptive.report(cfg, root / "ad", paper)
    table = sec.tables["table_4_1"]
    assert list(table.columns[:8]) == [
        "case",
        "dnn",
        "rmse_e1",
        "rmse_e2",
        "rmse_e",
        "paper_rmse_e1",
        "paper_rmse_e2",
        "paper_rmse_e",
    ]
    assert len(table) == 9 and table["paper_rmse_e"].tolist()[:3] == [0.25, 0.02, 0.01]
    assert {"case", "iteration", "start_s", "end_s", "samples", "final_mse", "wall_s"} <= set(
        sec.tables["ch4_retraining"].columns
    )
    assert {
        "fig_4_3",
        "fig_4_4",
        "fig_4_5",
        "fig_4_6",
        "fig_4_7",
        "fig_4_8a",
        "fig_4_8b",
        "fig_4_9a",
        "fig_4_9b",
    } == set(sec.figures)
    gain = sec.audit[sec.audit["equation"] == "(4-12)"]
    assert len(gain) == 3 and not gain["holds"].any()  # k_s = 0.05 fails (4-12): reported
    pvo = sec.paper_vs_ours
    assert pvo["quantity"].str.startswith("Table 4-1").sum() == 27
    assert "Figure 4-3 best validation MSE" in set(pvo["quantity"])


def test_same_seed_same_tables(smoke, tmp_path):
    root, cfg, _, metrics, _ = smoke
    _, _, again, _ = run_all(tmp_path)
    assert (tmp_path / "ad" / "rmse.json").read_bytes() == (root / "ad" / "rmse.json").read_bytes()
    assert {k: v for k, v in again.items() if "wall" not in k and "realtime" not in k} == {
        k: v for k, v in metrics.items() if "wall" not in k and "realtime" not in k
    }


@pytest.mark.parametrize(
    "override, key",
    [
        ("adaptive.gains.Gamma_W=0", "adaptive.gains.Gamma_W"),
        ("adaptive.gains.Gamma_theta=[0.1,-0.05]", "adaptive.gains.Gamma_theta"),
        ("adaptive.gains.k=0", "adaptive.gains.k"),
        ("adaptive.gains.k_s=-1", "adaptive.gains.k_s"),
        ("adaptive.theta_hat0=[6,0]", "adaptive.theta_hat0"),
        ("drift_pretrain.dnn.layers=[10,5,8,3]", "drift_pretrain.dnn.layers"),
        ("drift_pretrain.dnn.layers=[10,5,2]", "drift_pretrain.dnn.activations"),
        ("adaptive.retraining.latency=sometimes", "adaptive.retraining.latency"),
        ("adaptive.sample_dt=0.003", "adaptive.sample_dt"),
    ],
)
def test_bad_input_is_one_line_naming_the_key(override, key):
    cfg = compose_cfg(override)
    stage, schema = (
        key.split(".")[0],
        {"adaptive": adaptive.AdaptiveConfig, "drift_pretrain": drift_pretrain.DriftPretrainConfig},
    )
    with pytest.raises(ConfigError) as err:
        validate(schema[stage], cfg[stage], stage)
    assert str(err.value).startswith(key) and "\n" not in str(err.value)


def test_missing_network_file_is_a_data_error(smoke, tmp_path):
    root, cfg, _, _, _ = smoke
    (tmp_path / "pre").mkdir()
    with pytest.raises(DataError, match="net_A.npz"):
        adaptive.run(cfg, ctx(tmp_path / "ad", drift_pretrain=tmp_path / "pre"))


def test_a_case_alone_gives_the_same_numbers(smoke, tmp_path):
    """Cases are independent in the batch (the README sweep runs case A alone)."""
    root, cfg, _, metrics, _ = smoke
    alone = adaptive.run(replace(cfg, cases=["C"]), ctx(tmp_path / "ad", drift_pretrain=root / "pre"))
    for dnn in ("DNN1", "DNN2", "DNN3"):
        assert alone[f"C_{dnn}_rmse_e"] == metrics[f"C_{dnn}_rmse_e"]
