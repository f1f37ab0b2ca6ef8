"""Stage `vision_loop` on the smoke preset: the real landmark world, untrained localizers."""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from models.localizer import Localizer, LocalizerSpec, save_localizer
from pipeline import runner
from pipeline.config import validate
from pipeline.errors import DataError
from pipeline.runtime import Runtime
from pipeline.stage import AUDIT_COLUMNS, StageContext
from pipeline.stages.vision_loop import STAGE, compute, measure, present, tables
from pipeline.stages.vision_loop.schema import VisionLoopConfig
from pipeline.vision.world import load_world

ROOT = Path(__file__).resolve().parents[2]


@functools.cache
def _smoke_node():
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose("config", overrides=["experiment=smoke", "tracking=none"])


def compose_smoke(*overrides: str):
    """The smoke preset with ``key=value`` overrides (values in YAML), composed once per module:
    every other config only differs by value overrides."""
    cfg = copy.deepcopy(_smoke_node())
    for item in overrides:
        key, value = item.split("=", 1)
        OmegaConf.update(cfg, key, yaml.safe_load(value), merge=False)
    return cfg


def smoke_config(*overrides: str) -> tuple[VisionLoopConfig, dict]:
    cfg = compose_smoke(*overrides)
    return (validate(VisionLoopConfig, cfg.vision_loop, "vision_loop"),
            OmegaConf.to_container(cfg.paper, resolve=True))


def fake_localizer(root: Path, landmarks_dir: Path) -> None:
    """A localizer artifact (the vision contract's layout) with untrained atloc (seeds 0, 1) and
    posenet (seed 0) checkpoints and fixed tour-condition errors (0.05 m, -0.02 m, 0.03 rad)."""
    root.mkdir(parents=True)
    world = load_world(landmarks_dir)
    torch.manual_seed(0)
    true = pd.DataFrame({"condition": "tour", "landmark": [0, 1, 2, 3], "x": [0.0, 3.0, 6.0, 4.5],
                         "y": [-0.5, -0.5, -0.5, 3.0], "theta": [0.0, 0.0, 0.0, np.pi]})
    parts, entries = [], []
    for k, (v, seed) in enumerate((("atloc", 0), ("posenet", 0), ("atloc", 1))):
        save_localizer(Localizer(LocalizerSpec(attention=v == "atloc", widths=(8, 16), feat_dim=16,
                                               xy_mean=(3.0, 1.0))), root / f"{v}_seed{seed}")
        entries.append({"variant": v, "seed": seed, "file": f"{v}_seed{seed}.npz",
                        "val_median_position_m": 1.0 + k,    # atloc's best: seed 0
                        "confidence_threshold": 0.9})   # direct heads: confidence 1, always confident
        seeds = pd.array([seed] * len(true), dtype="Int64")
        parts.append(true.assign(method=v, seed=seeds, pred_x=true["x"] + 0.05, pred_y=true["y"] - 0.02,
                                 pred_theta=true["theta"] + 0.03))
    pd.concat(parts, ignore_index=True).to_parquet(root / "predictions.parquet", index=False)
    book = {"landmarks_key": landmarks_dir.name, "intrinsics": world.intrinsics(),
            "landmarks": world.landmarks.tolist(), "checkpoints": entries}
    (root / "checkpoints.json").write_text(json.dumps(book))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("vision_inputs")
    results = runner.run(compose_smoke("target=landmarks", f"paths.data={tmp / 'data'}",
                                       f"paths.outputs={tmp / 'out'}"), "smoke")
    fake_localizer(tmp / "localizer", results["landmarks"].path)
    return {"landmarks": results["landmarks"].path, "localizer": tmp / "localizer"}


def run_stage(cfg: VisionLoopConfig, inputs: dict[str, Path], out: Path, workers: int = 1) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    ctx = StageContext(out=out, inputs=inputs, log=logging.getLogger("test"),
                       progress=lambda it=None, **kw: _Bar(), runtime=Runtime(workers, 1, "cpu", 256))
    return compute.run(cfg, ctx)


class _Bar:
    def update(self, n: int = 1) -> None:
        return None

    def close(self) -> None:
        return None


@pytest.fixture(scope="module")
def smoke(inputs, tmp_path_factory):
    cfg, paper = smoke_config()
    out = tmp_path_factory.mktemp("vision_loop")
    metrics = run_stage(cfg, inputs, out)
    return cfg, out, metrics, present.report(cfg, out, paper)


def test_smoke_tables_figures_and_audit(smoke):
    cfg, out, metrics, sec = smoke
    table = sec.tables["ch3_vision_loop"]
    assert len(table) == 8 and set(table["variant"]) == set(cfg.variants)  # 4 variants x 2 estimators
    truth = table[(table["variant"] == "truth") & (table["estimator"] == "reset")].iloc[0]
    assert truth["post_reset_etilde_max"] == 0.0 and truth["measurements_used"] > 10
    assert truth["violations_(3-72)"] == truth["violations_(3-78)"] == 0 and truth["lost_draws"] == 0
    noisy = table[table["variant"] == "noisy_truth"]
    assert np.allclose(noisy["measurement_error_p50"], np.sqrt(0.05 ** 2 + 0.02 ** 2 + 0.03 ** 2))  # fake's
    budget = sec.tables["ch3_vision_budget"]
    assert budget["interval"].iloc[-1].startswith("overall") and (budget["eps_star"] >= 0).all()
    assert budget["eps_star"].iloc[-1] == metrics["eps_star"] == budget["eps_star"].iloc[:-1].min()
    assert set(sec.figures) == {"fig_3_vision_traj", "fig_3_vision_errors", "fig_3_vision_frames",
                                "fig_3_vision_montecarlo"}
    assert list(sec.audit.columns)[:6] == list(AUDIT_COLUMNS)
    assert "keep" in sec.markdown and "atloc" in sec.markdown
    frames = np.load(out / "frames.npz")
    assert frames["images"].shape[1:] == (32, 32, 3) and len(frames["row"]) >= 2


def test_every_checkpoint_runs_and_reports_with_its_seed_mean(inputs, tmp_path):
    cfg, paper = smoke_config("vision_loop.checkpoints=all", "vision_loop.variants=[truth, atloc]")
    run_stage(cfg, inputs, tmp_path)
    sec = present.report(cfg, tmp_path, paper)
    table = sec.tables["ch3_vision_loop"]
    atloc = table[table["variant"] == "atloc"]
    assert sorted(atloc["checkpoints"]) == ["atloc/seed0"] * 2 + ["atloc/seed1"] * 2 + [tables.MEAN_ROW] * 2
    assert (atloc.loc[atloc["checkpoints"] == tables.MEAN_ROW, "seeds"] == 2).all()
    assert "atloc/seed0, atloc/seed1" in sec.markdown
    assert len(sec.figures["fig_3_vision_errors"].axes) == 2 * 4     # truth and atloc/seed0, two estimators


def test_the_gate_rejects_an_untrained_localizer(smoke):
    table = smoke[3].tables["ch3_vision_loop"].set_index(["variant", "estimator"])
    assert table.loc[("atloc", "filtered"), "measurements_rejected"] > 0
    assert table.loc[("atloc", "reset"), "measurements_rejected"] == 0  # psi uses every measurement


def test_the_confidence_gate_drops_unconfident_camera_frames(inputs, tmp_path):
    book_file = inputs["localizer"] / "checkpoints.json"
    book = json.loads(book_file.read_text())
    shutil.copytree(inputs["localizer"], tmp_path / "localizer")
    cfg, _ = smoke_config("vision_loop.variants=[truth, atloc]", "vision_loop.montecarlo.draws=2")
    local = {**inputs, "localizer": tmp_path / "localizer"}
    book["checkpoints"][0]["confidence_threshold"] = 1.01   # atloc: no frame reaches it
    (local["localizer"] / "checkpoints.json").write_text(json.dumps(book))
    run_stage(cfg, local, tmp_path / "gated")
    meas = pd.read_parquet(tmp_path / "gated" / "measurements.parquet")
    combos = json.loads((tmp_path / "gated" / "combos.json").read_text())
    atloc = [i for i, c in enumerate(combos) if c["variant"] == "atloc"]
    camera = (meas["row"] // 2).isin(atloc)
    assert camera.any() and not meas.loc[camera, "used"].any()        # seen, never used (reset too)
    assert meas.loc[meas["row"] // 2 == 0, "used"].all()              # truth/reset: every one
    del book["checkpoints"][0]["confidence_threshold"]
    (local["localizer"] / "checkpoints.json").write_text(json.dumps(book))
    with pytest.raises(DataError, match="checkpoint atloc/seed0 has no confidence_threshold"):
        run_stage(cfg, local, tmp_path / "missing")
    off, _ = smoke_config("vision_loop.variants=[truth, atloc]", "vision_loop.montecarlo.draws=2",
                          "vision_loop.confidence_gate=false")
    run_stage(off, local, tmp_path / "off")   # without the gate no threshold is needed


def test_combinations_share_disturbances_and_noise(smoke):
    out = smoke[1]
    meas = pd.read_parquet(out / "measurements.parquet")
    D = smoke[0].montecarlo.draws
    first = meas[meas["instant"] == 0].set_index("row")["error"]
    # at t_0 every combination is at the same pose; noisy_truth's two estimators draw the same noise
    np.testing.assert_array_equal(first.loc[[6 * D, 6 * D + 1]].to_numpy(),
                                  first.loc[[7 * D, 7 * D + 1]].to_numpy())


def test_identical_artifacts_for_any_worker_count_and_a_plan_equal_to_the_tour(inputs, tmp_path):
    """Two render workers give one worker's bytes; ``reference.source = planned`` drives the loop
    along the planner's plan.npz (here: the tour itself, so the run is the tour's)."""
    cfg, _ = smoke_config("vision_loop.montecarlo.draws=2", "vision_loop.loop.reference.laps=0.2")
    ref = compute.loop.desired_reference(cfg.loop)
    plan = tmp_path / "planner"
    plan.mkdir()
    np.savez(plan / compute.loop.PLAN, t=ref.t, q_d=ref.q_d, v_d=ref.v_d, dv_d=ref.dv_d, h=ref.h)
    planned = dataclasses.replace(cfg, loop=dataclasses.replace(
        cfg.loop, reference=dataclasses.replace(cfg.loop.reference, source="planned")))
    assert STAGE.inputs(planned) == ("landmarks", "localizer", "planner")
    run_stage(cfg, inputs, tmp_path / "one", workers=1)
    run_stage(planned, {**inputs, "planner": plan}, tmp_path / "two", workers=2)
    for name in ("events.parquet", "measurements.parquet", "rows.parquet", "loop.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "one" / name),
                                      pd.read_parquet(tmp_path / "two" / name), check_exact=True)


@pytest.mark.parametrize("field, value, message", [
    ("landmarks", [[0.5, 0.0], [3.0, 0.0], [6.0, 0.0], [4.5, 2.6], [1.5, 2.6]], "trained for landmarks"),
    ("intrinsics", {"width": 64}, "trained for camera"),
])
def test_a_checkpoint_from_another_world_is_a_one_line_error(inputs, tmp_path, field, value, message):
    cfg, _ = smoke_config("vision_loop.montecarlo.draws=1")
    other = tmp_path / "localizer"
    shutil.copytree(inputs["localizer"], other)
    book = json.loads((other / "checkpoints.json").read_text())
    book[field] = {**book[field], **value} if isinstance(value, dict) else value
    (other / "checkpoints.json").write_text(json.dumps(book))
    with pytest.raises(DataError, match=f"checkpoints.json: {message}") as err:
        run_stage(cfg, {**inputs, "localizer": other}, tmp_path / "out")
    assert "\n" not in str(err.value) and "world.json" in str(err.value)
    assert not (tmp_path / "out" / "loop.parquet").exists()


@pytest.mark.parametrize("overrides, key", [
    (["vision_loop.measurement_rate_hz=20.0"], "vision_loop.measurement_rate_hz"),  # above the camera's 10 Hz
    (["vision_loop.measurement_rate_hz=3.0"], "vision_loop.measurement_rate_hz"),  # not whole steps
    (["vision_loop.filter.gate=0.0"], "vision_loop.filter.gate"),
    (["nonholonomic.reference.pass_offset_m=0.85"], "vision_loop.loop.reference.pass_offset_m"),  # no region
    (["nonholonomic.reference.pass_offset_m=0.2"], "vision_loop.loop.reference.pass_offset_m"),  # pillar
    (["landmarks.landmarks=[[0.0,0.0],[3.0,0.0],[6.0,0.0],[4.5,2.6],[1.5,3.0]]"],
     "vision_loop.world_landmarks"),
    (["vision_loop.variants=[truth,sonar]"], "vision_loop.variants"),
])
def test_bad_configs_are_one_line_errors(overrides, key, one_line_config_error):
    one_line_config_error(lambda: smoke_config(*overrides), key)


def test_footprint_counts_every_combination():
    cfg, _ = smoke_config()
    big = dataclasses.replace(cfg, montecarlo=dataclasses.replace(cfg.montecarlo, draws=10000))
    assert dict(big.footprint())["montecarlo.draws"] == 8 * dict(
        dataclasses.replace(cfg, montecarlo=dataclasses.replace(cfg.montecarlo, draws=1250)).footprint()
    )["montecarlo.draws"]


def test_several_seeds_get_a_mean_row_with_their_spread():
    rows = pd.DataFrame([{"variant": "atloc", "estimator": "reset", "checkpoints": f"atloc/seed{k}",
                          "seeds": 1, "draws": 10, "within_budget": k == 0,
                          **{c: float(k) for c in tables.SPREAD}}
                         for k in range(3)])
    out = tables.seed_means(rows)
    mean = out.iloc[-1]
    assert mean["checkpoints"] == "mean over seeds" and mean["seeds"] == 3 and mean["draws"] == 30
    assert mean["rmse_e"] == 1.0 and mean["rmse_e_sd"] == 1.0 and not mean["within_budget"]
    assert len(tables.seed_means(rows.iloc[:1])) == 1  # one seed: no extra row


def _loop_row(variant: str, estimator: str, checkpoint: str, rmse: float, broken: int) -> dict:
    return {"variant": variant, "estimator": estimator, "checkpoints": checkpoint, "seeds": 1, "draws": 10,
            "rmse_e": rmse, "rmse_vs_truth": rmse, "violations_(3-72)": broken, "violations_(3-78)": 0,
            "not_certifiable_(3-72)": 0, "lost_draws": 0, "post_reset_etilde_p90": 0.01, "eps_star": 0.02,
            "within_budget": True, **{c: rmse for c in tables.SPREAD if c != "rmse_e"}}


def test_the_verdict_speaks_for_every_checkpoint_not_the_luckiest():
    """Seed 0 keeps every guarantee, seed 1 breaks (3-72) in 3 draws: over both the learned
    feedback does not keep them; the estimator is chosen by its mean RMSE over checkpoints."""
    rows = [_loop_row("atloc", "reset", "atloc/seed0", 1.0, 0),
            _loop_row("atloc", "reset", "atloc/seed1", 1.1, 3),
            _loop_row("atloc", "filtered", "atloc/seed0", 0.9, 0),
            _loop_row("atloc", "filtered", "atloc/seed1", 1.4, 5)]
    table = tables.seed_means(pd.DataFrame(rows))
    text = present.verdict(table)
    assert "(reset)" in text and "atloc/seed0, atloc/seed1" in text and "broken in 0 / 3 draws" in text
    assert "does not keep" in text
    assert "**The learned feedback keeps" in present.verdict(table[table["checkpoints"] != "atloc/seed1"])


def test_per_draw_figures_show_one_checkpoint_per_variant():
    combos = [measure.Combo("truth", "reset"), *(measure.Combo("atloc", e, f"atloc/seed{k}")
                                                for e in ("reset", "filtered") for k in (0, 1))]
    assert [combos[i].name for i in present.shown(combos)] == ["truth/reset", "atloc/seed0/reset",
                                                                "atloc/seed0/filtered"]


def test_the_landmark_fraction_is_what_the_segmentation_mask_counts():
    """Along the tour's region passes, within one pixel column of the rendered mask."""
    from pipeline.sim.tour import region_membership
    from pipeline.vision import render as r
    from pipeline.vision import world as lw

    cfg, _ = smoke_config()
    lm = np.asarray(cfg.loop.landmarks, float)
    spec, mount = lw.WorldSpec(landmarks=tuple(map(tuple, lm))), lw.Mount()
    cam = r.Camera(48, 48, 60.0, 0.05, 15.0)
    ref = compute.loop.desired_reference(cfg.loop, dt=0.2)
    inside, region = region_membership(ref.q_d[:, 0], ref.q_d[:, 1], lm, cfg.loop.region_radius)
    q, region = ref.q_d[inside][::3], region[inside][::3]
    shown = measure.landmark_fraction(q, lm[region], spec.pillar_half_width, spec.pillar_height, mount, cam)
    world = lw.Renderer(spec, cam, mount)
    try:
        mask = []
        for qi, j in zip(q, region):
            eye, yaw = lw.camera_pose(qi, mount)
            lw.place_robot(world.cid, world.robot, qi)
            _, seg = r.render(world.cid, cam, eye, eye + np.array([np.cos(yaw), np.sin(yaw), 0.0]),
                              segmentation=True)
            mask.append(np.isin(seg, world.bodies["landmarks"][j]).mean())
    finally:
        world.close()
    assert len(q) > 5 and 0 < shown.max() and shown.min() == 0.0
    np.testing.assert_allclose(shown, mask, atol=1.0 / cam.width + 1e-9)


@pytest.mark.parametrize("anchors, pool_grid", [((), 2), (((0.0, 0.0), (3.0, 0.0), (6.0, 0.0)), 2),
                                                 ((), 4)])  # 4: the 4 x 4 map is not pooled
def test_the_traced_localizer_gives_the_eager_poses_bit_for_bit(anchors, pool_grid):
    """Any batch size, direct and mixture heads, pooled or not: the loop's fast path changes no digit."""
    from models.localizer import predict_with_confidence
    from pipeline.stages.vision_loop.infer import TracedLocalizer

    torch.manual_seed(1)
    model = Localizer(LocalizerSpec(widths=(8, 16), feat_dim=16, anchors=anchors, input_norm="gain",
                                    stem="stride4", pool_grid=pool_grid)).eval()
    with torch.no_grad():  # away from the initial running statistics, so BatchNorm does something
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 2.0)
    traced = TracedLocalizer(model, 32, 32)
    images = np.random.default_rng(0).integers(0, 256, (9, 32, 32, 3), dtype=np.uint8)
    for batch in (images[:1], images[1:2], images[2:9]):
        for ours, eager in zip(traced(batch), predict_with_confidence(model, batch, len(batch))):
            assert ours.dtype == eager.dtype and ours.shape == eager.shape
            np.testing.assert_array_equal(ours, eager)
    with pytest.raises(ValueError, match="traced for"):
        traced(images[:, :16])
