"""Chapter 4 stages on the smoke preset (2 seeds x 3 cases): end to end, the report, the
retraining targets, bad input, sizes, and the tuning command's choice."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tqdm import tqdm

from pipeline.config import validate
from pipeline.errors import ConfigError, DataError, DwellError
from pipeline.sim.vdp import drift
from pipeline.stage import StageContext
from pipeline.stages import drift_data, drift_pretrain
from pipeline.stages.adaptive import compute, present, tune
from pipeline.stages.adaptive.schema import AdaptiveConfig

CONF = Path(__file__).resolve().parents[2] / "conf"
SCHEMAS = {
    "adaptive": AdaptiveConfig,
    "drift_pretrain": drift_pretrain.DriftPretrainConfig,
    "drift_data": drift_data.DriftDataConfig,
}


def compose_cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose("config", overrides=["experiment=smoke", *overrides])


class Curves:
    """A tracking handle that records step metrics."""

    def __init__(self):
        self.logged = []

    def log_metrics(self, metrics, step=None):
        self.logged.append((step, dict(metrics)))


def ctx(out: Path, tracking=None, **inputs: Path) -> StageContext:
    out.mkdir(parents=True)
    extra = {"tracking": tracking} if tracking is not None else {}
    return StageContext(
        out=out,
        inputs=inputs,
        log=logging.getLogger("test"),
        progress=lambda it=None, **kw: tqdm(it, disable=True, **kw),
        **extra,
    )


def run_all(root: Path, *overrides: str, tracking=None):
    cfg = compose_cfg(*overrides)
    configs = {name: validate(schema, cfg[name], name) for name, schema in SCHEMAS.items()}
    drift_data.run(configs["drift_data"], ctx(root / "data"))
    pre_metrics = drift_pretrain.run(configs["drift_pretrain"], ctx(root / "pre", drift_data=root / "data"))
    metrics = compute.run(configs["adaptive"], ctx(root / "ad", tracking, drift_pretrain=root / "pre"))
    return configs["adaptive"], pre_metrics, metrics, cfg


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("ch4")
    curves = Curves()
    return (root, *run_all(root, tracking=curves), curves)


def test_paper_values_reach_the_stage_configs():
    cfg = compose_cfg("experiment=paper")
    ad = validate(AdaptiveConfig, cfg.adaptive, "adaptive")
    assert (ad.gains.k, ad.gains.k_s, ad.gains.Gamma_W) == (75, 0.05, 500)
    assert ad.gains.Gamma_theta == [0.1, 0.05] and ad.x0 == [-5, 8] and ad.theta_hat0 == [6, 6]
    assert [(r.start, r.end) for r in ad.retraining.reference] == [(25.0, 37.4), (62.4, 68.3)]
    assert ad.horizon_s == 100 and ad.retraining.period_s == 25
    assert len(ad.seeds) >= 10 and ad.seeds == ad.reported_seeds and ad.role == "reported"
    assert not set(ad.reported_seeds) & set(ad.tuning_seeds)
    pre = validate(drift_pretrain.DriftPretrainConfig, cfg.drift_pretrain, "drift_pretrain")
    assert pre.dnn.layers == [10, 5, 8, 2] and pre.lm.split == [0.7, 0.15, 0.15]
    assert pre.seeds == ad.seeds and cfg.drift_data.seeds == ad.seeds  # the seed moves the data and DNN1
    assert ad.retraining.lm == pre.lm  # one trainer and goal for every training (section 4.5)
    tuned = validate(
        AdaptiveConfig,
        compose_cfg("experiment=paper", "adaptive.seeds=${adaptive.tuning_seeds}").adaptive,
        "adaptive",
    )
    assert tuned.role == "tuning" and tuned.seeds == tuned.tuning_seeds


def test_smoke_runs_every_case_and_seed(smoke):
    root, cfg, pre_metrics, metrics, _, _ = smoke
    assert len(cfg.seeds) == 2
    rows = json.loads((root / "ad" / "rmse.json").read_text())
    assert sorted({(r["seed"], r["case"], r["dnn"]) for r in rows}) == sorted(
        (s, c, f"DNN{j}") for s in cfg.seeds for c in "ABC" for j in (1, 2, 3)
    )
    assert all(
        np.isfinite(r["rmse_e"]) and r["rmse_e_settled"] <= r["rmse_e"] + 1e-12
        for r in rows
        if r["dnn"] == "DNN1"
    )
    for case in "ABC":
        assert np.isfinite(metrics[f"{case}_DNN3_rmse_e"]) and 0 <= metrics[f"{case}_failed_seeds"] <= 2
    assert all(pre_metrics[f"A_s{s}_epochs"] >= 1 for s in cfg.seeds) and "C_s0_epochs" not in pre_metrics
    retrain = json.loads((root / "ad" / "retraining.json").read_text())
    assert len(retrain) == 2 * 3 * 2 and all(r["end_s"] > r["start_s"] for r in retrain)
    loop = np.load(root / "ad" / "loop.npz")
    assert loop["e_norm"].shape == (loop["t"].size, 2, 3) and (root / "ad" / "pretrain_curve_A.npz").exists()


def test_seeds_move_data_weights_and_results(smoke):
    root, cfg, _, _, _, _ = smoke
    data = np.load(root / "data" / "data_A.npz")
    assert not np.allclose(data["x"][0], data["x"][1])
    nets = np.load(root / "pre" / "net_C.npz")
    assert not np.allclose(nets["s0_params"], nets["s1_params"])
    rows = json.loads((root / "ad" / "rmse.json").read_text())
    by_seed = {s: [r["rmse_e"] for r in rows if r["seed"] == s] for s in cfg.seeds}
    assert by_seed[0] != by_seed[1]


def test_each_retraining_logs_its_lm_curve(smoke):
    root, cfg, _, _, _, curves = smoke
    names = {k.rsplit("_", 2)[0] for _, m in curves.logged for k in m}
    assert names == {f"retrain_{c}_s{s}_it{i}" for c in "ABC" for s in cfg.seeds for i in (1, 2)}
    steps = [step for step, m in curves.logged if "retrain_A_s0_it1_train_mse" in m]
    assert steps == list(range(len(steps))) and len(steps) >= 2


def test_retraining_targets_are_not_the_true_drift(smoke, monkeypatch, tmp_path):
    """Every retraining the stage runs is fed measured targets, f + Y(x,u) theta_tilde: with
    theta_hat_2(0) = 6 against theta_2 = 3 (adapting slowly, Gamma_theta = 0.05) the second
    component differs from f_2 = x_1/mu by more than f_2 itself. Swapping in the true f fails."""
    root, cfg, _, _, _, _ = smoke
    seen = []
    real = compute.run_job

    def spy(job):
        seen.append((job.x, job.y))
        return real(job)

    monkeypatch.setattr(compute, "run_job", spy)
    compute.run(cfg, ctx(tmp_path / "ad", drift_pretrain=root / "pre"))
    assert len(seen) == 2 * 3 * 2
    for x, y in seen:
        f = drift(x, cfg.mu)
        assert np.abs(y[:, 1] - f[:, 1]).mean() > np.abs(f[:, 1]).mean()


def test_report_builds_table_4_1_and_figures(smoke):
    root, cfg, _, _, full, _ = smoke
    paper = OmegaConf.to_container(full.paper, resolve=True)
    sec = present.report(cfg, root / "ad", paper)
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
    assert {
        "rmse_e_sd",
        "rmse_e_median",
        "rmse_e_first",
        "rmse_e_settled",
        "failed_seeds",
        "seeds",
        "abs_log_ratio",
    } <= set(table.columns)
    assert len(table) == 9 and table["paper_rmse_e"].tolist()[:3] == [0.25, 0.02, 0.01]
    assert (table["seeds"] == 2).all()
    rows = json.loads((root / "ad" / "rmse.json").read_text())
    a1 = [r["rmse_e"] for r in rows if r["case"] == "A" and r["dnn"] == "DNN1"]
    assert np.isclose(table.iloc[0]["rmse_e"], np.mean(a1)) and np.isclose(
        table.iloc[0]["rmse_e_sd"], np.std(a1, ddof=1)
    )
    contract = "case iteration start_s end_s samples final_mse wall_s".split()  # DESIGN.md
    assert {*contract, "seed", "deployed"} <= set(sec.tables["ch4_retraining"].columns)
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
        "fig_4_seeds",
    } == set(sec.figures)
    assert len(sec.figures["fig_4_4"].axes[0].child_axes) == 1  # the initial-transient inset
    assert sec.figures["fig_4_5"].legends  # the event lines are labelled
    audit = sec.audit
    assert audit["by_construction"].notna().all() and set(audit["by_construction"]) == {True, False}
    gain = audit[audit["equation"] == "(4-12)"]
    assert len(gain) == 3 and not gain["holds"].any()  # k_s = 0.05 fails (4-12): reported
    consistency = audit[audit["equation"] == "Table 4-1"].set_index("check")["holds"]
    assert consistency.to_dict() == {f"Table 4-1 ({c}) internal consistency (paper)": c != "C" for c in "ABC"}
    pvo = sec.paper_vs_ours
    assert pvo["quantity"].str.startswith("Table 4-1").sum() == 27
    kinds = pvo.set_index("quantity")["kind"]
    assert kinds["retraining 1 end (s), case A"] == "input" and kinds["Table 4-1 A DNN1 rmse_e"] == "measured"
    assert {"failed_seeds", "dnn_order_holds_seeds", "median_abs_log_ratio"} <= set(sec.summary)


def test_paper_consistency_needs_the_rounding():
    """The audit row recomputes e from e1 and e2 within the table's rounding: a row that is
    exactly consistent passes, C/DNN1 of the paper (0.21, 0.22 -> >= 0.297, printed 0.29) fails."""
    rows = present.paper_consistency(
        {"ch4": {"table_4_1": {"A": {"DNN1": [0.18, 0.18, 0.25]}, "C": {"DNN1": [0.21, 0.22, 0.29]}}}}
    )
    assert [r["holds"] for r in rows] == [True, False] and rows[1]["value"] > 0


def test_same_seed_same_tables(smoke, tmp_path):
    root, cfg, _, metrics, _, _ = smoke
    _, _, again, _ = run_all(tmp_path)
    assert (tmp_path / "ad" / "rmse.json").read_bytes() == (root / "ad" / "rmse.json").read_bytes()
    timing = ("wall", "realtime", "cpu")
    assert {k: v for k, v in again.items() if not any(w in k for w in timing)} == {
        k: v for k, v in metrics.items() if not any(w in k for w in timing)
    }


def test_a_seed_or_case_alone_gives_the_same_numbers(smoke, tmp_path):
    """Runs are independent in the batch: seed 1's case C alone matches the batch."""
    root, cfg, _, _, _, _ = smoke
    compute.run(replace(cfg, seeds=[1], cases=["C"]), ctx(tmp_path / "ad", drift_pretrain=root / "pre"))
    alone = json.loads((tmp_path / "ad" / "rmse.json").read_text())
    batch = [
        r for r in json.loads((root / "ad" / "rmse.json").read_text()) if r["seed"] == 1 and r["case"] == "C"
    ]
    assert alone == batch


def test_a_data_gate_that_leaves_no_sample_is_one_line_naming_its_keys(smoke, tmp_path):
    root, cfg, _, _, _, _ = smoke
    rt = replace(cfg.retraining, max_error=1e-9)
    with pytest.raises(DwellError) as err:
        compute.run(replace(cfg, seeds=[0], cases=["A"], retraining=rt),
                    ctx(tmp_path / "ad", drift_pretrain=root / "pre"))
    assert str(err.value) == (
        "adaptive: case A seed 0 retraining 1: 0 sample(s) pass the data gate, LM needs 2 or more; "
        "raise adaptive.retraining.max_error (now 1e-09) or max_error_rate (now None), or set them to null")


INF, NAN = float("inf"), float("nan")


@pytest.fixture(scope="module")
def smoke_cfg():
    return compose_cfg()


@pytest.fixture(scope="module")
def paper_cfg():
    return compose_cfg("experiment=paper")


@pytest.mark.parametrize(
    "key, value, reported",
    [
        ("adaptive.gains.Gamma_W", 0, None),
        ("adaptive.gains.Gamma_W", INF, None),
        ("adaptive.gains.Gamma_theta", [0.1, -0.05], None),
        ("adaptive.gains.Gamma_theta", [0.1, INF], None),
        ("adaptive.gains.k", 0, None),
        ("adaptive.gains.k_s", -1, None),
        ("adaptive.theta_hat0", [6, 0], None),
        ("adaptive.x0", [NAN, 8], None),
        ("adaptive.g", [[5, 0], [0, INF]], None),
        ("adaptive.g", [[5, 1], [0, 3]], None),
        ("drift_pretrain.dnn.layers", [10, 5, 8, 3], None),
        ("drift_pretrain.dnn.layers", [10, 5, 2], "drift_pretrain.dnn.activations"),
        ("adaptive.retraining.latency", "sometimes", None),
        ("adaptive.retraining.deployment.w_hat", "blend", None),
        ("adaptive.retraining.deployment.guard", "sometimes", None),
        ("adaptive.retraining.count", 1000, None),
        ("adaptive.retraining.max_error", -1, None),
        ("adaptive.retraining.period_s", 0.04, None),
        ("adaptive.retraining.data", "recent", None),
        ("adaptive.sample_dt", 0.003, None),
        ("adaptive.seeds", [-1], None),
        ("adaptive.seeds", [0, 100], None),
        ("adaptive.seeds", [0, 0], None),
        ("adaptive.tuning_seeds", [1, 100], None),
        ("adaptive.horizon_s", 1e9, None),
        ("adaptive.evaluation.fail_error", 0, None),
    ],
)
def test_bad_input_is_one_line_naming_the_key(smoke_cfg, key, value, reported):
    cfg = smoke_cfg.copy()
    OmegaConf.update(cfg, key, value, merge=False)
    stage = key.split(".")[0]
    with pytest.raises(ConfigError) as err:
        validate(SCHEMAS[stage], cfg[stage], stage)
    assert str(err.value).startswith(reported or key) and "\n" not in str(err.value)


def test_footprint_scales_with_seeds_cases_and_steps(paper_cfg):
    cfg = validate(AdaptiveConfig, paper_cfg.adaptive, "adaptive")
    base = dict(cfg.footprint())
    assert set(base) == {"seeds", "dt"}
    big = dict(
        replace(cfg, seeds=list(range(1000)), reported_seeds=list(range(1000)), tuning_seeds=[]).footprint()
    )
    assert np.isclose(big["seeds"], 100 * base["seeds"])
    assert base["seeds"] == pytest.approx(
        10000 * 30 * 2 * (6 + 9) * 8
    )  # rows x runs x states x floats x bytes
    data = validate(drift_data.DriftDataConfig, paper_cfg.drift_data, "drift_data")
    assert dict(data.footprint())["seeds"] > 0


def test_missing_network_or_seed_is_a_data_error(smoke, tmp_path):
    root, cfg, _, _, _, _ = smoke
    (tmp_path / "pre").mkdir()
    with pytest.raises(DataError, match="net_A.npz"):
        compute.run(cfg, ctx(tmp_path / "ad", drift_pretrain=tmp_path / "pre"))
    with pytest.raises(DataError, match="seed 5"):
        compute.run(
            replace(cfg, seeds=[5], reported_seeds=[5]), ctx(tmp_path / "ad2", drift_pretrain=root / "pre")
        )


def test_tuning_prefers_the_paper_unless_a_design_misses_fewer_goals():
    designs = {d.name: d for d in tune.grid()}
    assert len(designs) == 72 and designs["paper"].departures == 0 and designs["paper"].data == "collection"
    paper, other = designs["paper"], tune.grid()[-1]
    ok = {"missed": 1, "failed": 1, "mean_DNN3": 0.02}
    better_rmse = {"missed": 1, "failed": 1, "mean_DNN3": 0.001}
    assert tune.choose([(other, better_rmse), (paper, ok)]) == paper
    assert tune.choose([(other, better_rmse), (paper, {**ok, "missed": 2})]) == other
    # among designs missing as many goals, fewer failures (destabilised runs) come first
    assert tune.choose([(other, {**better_rmse, "failed": 0}), (paper, ok)]) == other
    assert {"drift_pretrain.lm.goal=0.001", "adaptive.retraining.data=collection"} <= set(paper.overrides())


def test_heavy_libraries_stay_out_of_registration():
    code = (
        "import sys, pipeline.stages.adaptive, pipeline.stages.drift_data, pipeline.stages.drift_pretrain;"
        "print(sorted(m for m in ('torch', 'pandas', 'scipy', 'matplotlib', 'mlflow') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_tuning_table_replaces_only_the_marked_lines(tmp_path):
    doc = tmp_path / "ch4.md"
    doc.write_text("intro\n<!-- tune: begin -->\nold\n<!-- tune: end -->\noutro\n")
    tune.write_between(doc, "| new |")
    assert doc.read_text() == "intro\n<!-- tune: begin -->\n| new |\n<!-- tune: end -->\noutro\n"
    (tmp_path / "bare.md").write_text("no markers")
    with pytest.raises(SystemExit, match="markers"):
        tune.write_between(tmp_path / "bare.md", "x")
