"""Stage `localizer` on a tiny fake landmark dataset: training, artifacts, baselines, tables,
report, runtime independence, tracking, and bad configs."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir

from models.localizer import load_localizer, predict_with_confidence
from pipeline.config import validate
from pipeline.errors import ConfigError
from pipeline.runtime import Runtime
from pipeline.stage import NoTracking, StageContext
from pipeline.stages.localizer import compute, present
from pipeline.stages.localizer.schema import LocalizerConfig
from pipeline.vision.dataset import write_dataset

CONF = Path(__file__).resolve().parents[2] / "conf"
LANDMARKS = np.array([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0], [4.5, 2.6], [1.5, 2.6]])
INTRINSICS = {"width": 32, "height": 32, "fov_deg": 60.0, "fx": 27.7, "fy": 27.7, "cx": 16.0, "cy": 16.0,
              "near": 0.05, "far": 20.0, "mount_height": 0.3, "mount_yaw": math.pi / 2}
PAPER = {"ch3": {"table_3_1": {"AtLoc": {"median_position_m": 0.21, "median_orientation_deg": 7.56},
                               "dissertation": {"median_position_m": 0.15, "median_orientation_deg": 10.41}}}}
NO_TRACKING = NoTracking()
SPLITS = (("train", "train", 0.0), ("train", "train", 0.05), ("val", "val", 0.2), ("test", "iid", 0.1),
          ("test", "tour", 0.3))


def _frames(landmark: int, phase: np.ndarray) -> np.ndarray:
    """32x32 frames whose pattern moves with the circle phase, tinted per landmark."""
    u = np.linspace(0.0, 2.0 * np.pi, 32)
    wave = 0.5 + 0.5 * np.sin(u[None, None, :] + phase[:, None, None]) * np.cos(u[None, :, None] * 0.5)
    tint = np.array([[1, 0.3, 0.3], [0.3, 1, 0.3], [0.3, 0.3, 1], [1, 1, 0.3], [0.3, 1, 1]])[landmark]
    return (255 * wave[..., None] * tint).astype(np.uint8)


def make_dataset(root: Path, per_sequence: int = 16) -> None:
    """Five landmarks, each with train, val and test (iid, tour) sequences on a 0.8 m circle;
    the last frame of every sequence is out of view."""
    images, rows, seq = [], [], 0
    for j, (cx, cy) in enumerate(LANDMARKS):
        for split, condition, offset in SPLITS:
            phase = offset + np.linspace(0, 2 * np.pi, per_sequence, endpoint=False)
            images.append(_frames(j, phase))
            heading = np.arctan2(np.sin(phase + np.pi / 2), np.cos(phase + np.pi / 2))
            rows.append(pd.DataFrame({
                "split": split, "condition": condition, "set": condition, "family": "circle", "landmark": j,
                "sequence": seq, "t": np.arange(per_sequence) * 0.5, "x": cx + 0.8 * np.cos(phase),
                "y": cy + 0.8 * np.sin(phase), "theta": heading, "decor": 0, "visible": 0.2,
                "in_view": np.arange(per_sequence) < per_sequence - 1}))
            seq += 1
    index = pd.concat(rows, ignore_index=True)
    index.insert(0, "frame", np.arange(len(index)))
    write_dataset(root, np.concatenate(images), index, INTRINSICS, LANDMARKS)


def config(**over) -> LocalizerConfig:
    node = {"seeds": [0, 1], "model": {"widths": [8, 16], "feat_dim": 32, "dropout": 0.1, "stem": "stride4",
                                         "anchors": True},
            "batch_size": 16, "max_epochs": 3, "patience": 3, "learning_rate": 3e-3, "lr_schedule": "cosine",
            "augment": {"brightness": 0.1, "shift_px": 1, "noise_std": 2.0},
            "data": {"width": 32, "height": 32, "landmarks": LANDMARKS.tolist(),
                     "sets": {"t": {"split": "train", "sequences": 2, "frames": 16}}}, **over}
    return validate(LocalizerConfig, node, "localizer")


def run(out: Path, data: Path, cfg: LocalizerConfig, workers: int = 1, tracking=NO_TRACKING) -> dict:
    out.mkdir(parents=True)
    ctx = StageContext(out=out, inputs={"landmarks": data}, log=logging.getLogger("test"),
                       progress=lambda it=None, **kw: __import__("tqdm").tqdm(it, disable=True, **kw),
                       runtime=Runtime(workers=workers, threads=1, device="cpu", inference_batch=7),
                       tracking=tracking)
    return compute.run(cfg, ctx)


@pytest.fixture(scope="module")
def artifact(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("loc")
    make_dataset(root / "landmarks")
    metrics = run(root / "out", root / "landmarks", config())
    assert {"iid/atloc/median_position_m", "tour/pixel_knn/median_orientation_deg"} <= set(metrics)
    return root / "out"


def test_checkpoints_and_curves(artifact: Path) -> None:
    book = json.loads((artifact / "checkpoints.json").read_text())
    assert book["landmarks_key"] == "landmarks" and book["image"] == {"width": 32, "height": 32}
    assert np.allclose(book["landmarks"], LANDMARKS) and book["intrinsics"]["fx"] == 27.7
    entries = {(e["variant"], e["seed"]): e for e in book["checkpoints"]}
    assert set(entries) == {("atloc", 0), ("atloc", 1), ("posenet", 0), ("posenet", 1)}
    for (v, s), e in entries.items():
        assert (artifact / e["file"]).is_file() and e["val_median_position_m"] >= 0
        curves = pd.read_csv(artifact / f"curves_{v}_seed{s}.csv")
        assert len(curves) == 3 and curves["train_loss"].iloc[-1] < curves["train_loss"].iloc[0]
        assert curves["gamma"].iloc[0] != -2.0   # the loss weights are trained too
    assert (artifact / "lightning_logs" / "atloc_seed0" / "metrics.csv").is_file()


def test_saved_models_reproduce_the_predictions_of_in_view_test_frames(artifact: Path) -> None:
    pred = pd.read_parquet(artifact / "predictions.parquet")
    assert set(pred["condition"]) == {"iid", "tour"}
    assert set(pred["method"]) == {"atloc", "posenet", "pixel_knn", "mean_pose", "pose_oracle"}
    cnn = pred[(pred["method"] == "atloc") & (pred["seed"] == 1)]
    assert len(cnn) == 5 * 2 * 15   # two test sequences per landmark, in-view frames only
    images = np.load(artifact.parent / "landmarks" / "images.npy")[cnn["frame"].to_numpy()]
    book = json.loads((artifact / "checkpoints.json").read_text())
    entry = next(e for e in book["checkpoints"] if (e["variant"], e["seed"]) == ("atloc", 1))
    model = load_localizer(artifact / entry["file"])
    again, confidence = predict_with_confidence(model, images)
    np.testing.assert_allclose(again, cnn[["pred_x", "pred_y", "pred_theta"]].to_numpy(), atol=1e-6)
    np.testing.assert_allclose(confidence, cnn["confidence"].to_numpy(), atol=1e-6)
    assert pred.loc[pred["method"] == "pixel_knn", "seed"].isna().all()
    assert pred.loc[pred["method"] == "pixel_knn", "confidence"].isna().all()
    idx = pd.read_parquet(artifact.parent / "landmarks" / "index.parquet")
    val = idx.loc[(idx["split"] == "val") & idx["in_view"], "frame"].to_numpy()
    val_conf = predict_with_confidence(model, np.load(artifact.parent / "landmarks" / "images.npy")[val])[1]
    assert entry["confidence_threshold"] == pytest.approx(np.quantile(val_conf, 0.01), abs=1e-6)
    assert 0.2 <= entry["confidence_threshold"] < 1.0   # five landmarks: weights at least 1/5


def test_the_oracle_is_the_nearest_training_pose_and_sets_the_novelty(artifact: Path) -> None:
    pred = pd.read_parquet(artifact / "predictions.parquet")
    oracle = pred[pred["method"] == "pose_oracle"]
    idx = pd.read_parquet(artifact.parent / "landmarks" / "index.parquet")
    train = idx[(idx["split"] == "train") & idx["in_view"]][["x", "y"]].to_numpy()
    gap = oracle[["pred_x", "pred_y"]].to_numpy()[:, None] - train[None]
    assert (np.hypot(gap[..., 0], gap[..., 1]).min(axis=1) < 1e-12).all()
    assert (oracle["position_m"] <= oracle["novelty_m"] + 1e-12).all()
    np.testing.assert_allclose(pred.groupby("frame")["novelty_m"].nunique(), 1)


def test_tables_match_the_predictions(artifact: Path) -> None:
    pred = pd.read_parquet(artifact / "predictions.parquet")
    per_seed = pd.read_csv(artifact / "generalisation_seeds.csv")
    gen = pd.read_csv(artifact / "generalisation.csv").set_index(["condition", "method"])
    rows = pred[(pred["condition"] == "tour") & (pred["method"] == "posenet")]
    medians = rows.groupby("seed")["position_m"].median()
    assert gen.loc[("tour", "posenet"), "median_position_m"] == pytest.approx(medians.mean())
    assert gen.loc[("tour", "posenet"), "median_position_m_sd"] == pytest.approx(medians.std(ddof=1))
    assert gen.loc[("tour", "posenet"), "seeds"] == 2 and gen.loc[("tour", "pixel_knn"), "seeds"] == 1
    assert len(per_seed) == 2 * (2 * 2 + 3)
    d = np.angle(np.exp(1j * (rows["pred_theta"] - rows["theta"])))
    np.testing.assert_allclose(rows["orientation_deg"], np.degrees(np.abs(d)))


def test_report_rows_verdicts_and_figures(artifact: Path) -> None:
    sec = present.report(config(), artifact, PAPER)
    t = sec.tables["table_3_1"]
    assert list(t.columns[:4]) == ["method", "source", "median_position_m", "median_orientation_deg"]
    assert {"condition", "seeds", "median_position_m_sd", "median_orientation_deg_sd"} <= set(t.columns)
    assert list(t["source"]) == ["paper", "paper"] + ["ours"] * 5
    assert list(t["kind"]) == ["input", "input"] + ["measured"] * 5
    assert t.iloc[0]["median_position_m"] == 0.21 and t.iloc[1]["median_orientation_deg"] == 10.41
    assert (t.iloc[2:]["condition"] == "iid").all() and list(t.iloc[2:4]["seeds"]) == [2, 2]
    gen = sec.tables["localizer_generalisation"]
    assert set(gen["method"]) == {"atloc", "posenet", "pixel_knn", "mean_pose", "pose_oracle"}
    assert len(gen) == 10
    ver = sec.tables["localizer_verdicts"].set_index(["condition", "method"])
    assert ver.loc[("tour", "atloc"), "attention"] in ("helps", "hurts", "within the seed spread")
    assert "pixel lookup" in sec.markdown or ver["beats_pixel_knn"].all()
    assert set(sec.figures) == {"fig_3_2a", "fig_3_2b", "fig_3_3a", "fig_3_3b", "fig_3_4a", "fig_3_4b",
                                "fig_3_train", "fig_3_attention", "fig_3_generalisation",
                                "fig_3_error_vs_novelty"}
    assert sec.paper_vs_ours["paper"].tolist() == [0.15, 10.41]
    assert (sec.paper_vs_ours["kind"] == "measured").all()
    confident = sec.tables["localizer_confident"].set_index(["condition", "method"])
    assert set(confident.index) == {(c, m) for c in ("iid", "tour") for m in ("atloc", "posenet")}
    pred = pd.read_parquet(artifact / "predictions.parquet")
    book = json.loads((artifact / "checkpoints.json").read_text())
    kept = []
    for e in (e for e in book["checkpoints"] if e["variant"] == "atloc"):
        mine = pred[(pred["condition"] == "tour") & (pred["method"] == "atloc") & (pred["seed"] == e["seed"])]
        kept.append((mine["confidence"] >= e["confidence_threshold"]).mean())
    assert confident.loc[("tour", "atloc"), "kept_fraction"] == pytest.approx(np.mean(kept))
    assert confident.loc[("tour", "atloc"), "kept_fraction_sd"] == pytest.approx(np.std(kept, ddof=1))


def test_spawned_workers_give_identical_bytes_and_log_into_the_stages_mlflow_run(
        artifact: Path, tmp_path: Path, monkeypatch) -> None:
    import mlflow

    monkeypatch.setattr(compute, "SPAWN_MIN_IMAGES", 0)   # spawn even for this tiny training
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    experiment = client.create_experiment("t", artifact_location=(tmp_path / "artifacts").as_uri())
    run_id = client.create_run(experiment).info.run_id
    tracking = type("Tracking", (), {"uri": uri, "run_id": run_id, "log_metrics": lambda *a, **k: None})()
    cfg = config(seeds=[0], max_epochs=2)
    run(tmp_path / "w1", artifact.parent / "landmarks", cfg, workers=1)
    run(tmp_path / "w2", artifact.parent / "landmarks", cfg, workers=2, tracking=tracking)
    for name in ("predictions.parquet", "generalisation.csv", "curves_posenet_seed0.csv", "atloc_seed0.npz",
                 "checkpoints.json"):
        assert (tmp_path / "w1" / name).read_bytes() == (tmp_path / "w2" / name).read_bytes(), name
    keys = set(client.get_run(run_id).data.metrics)
    for name in ("atloc_seed0", "posenet_seed0"):   # both spawned trainings logged into the one run
        history = client.get_metric_history(run_id, f"{name}-val_loss")
        assert len(history) == 2 and len({m.step for m in history}) == 2
        assert {f"{name}-train_loss", f"{name}-beta", f"{name}-gamma"} <= keys
        assert any(k.startswith(f"{name}-lr") for k in keys)
        assert client.list_artifacts(run_id, f"checkpoints/{name}")
    assert client.get_run(run_id).info.status == "RUNNING"   # the stage's tracker ends its own run


NO_ANCHORS = {"widths": [8, 16], "anchors": False}


@pytest.mark.parametrize("over, key", [({"variants": ["atloc", "vit"]}, "localizer.variants"),
                                       ({"variants": []}, "localizer.variants"),
                                       ({"seeds": [0, 100]}, "localizer.seeds"),
                                       ({"learning_rate": 0.0}, "localizer.learning_rate"),
                                       ({"lr_schedule": "step"}, "localizer.lr_schedule"),
                                       ({"model": {"stem": "vit"}}, "localizer.model.stem"),
                                       ({"model": {"widths": [4] * 5}}, "localizer.model.widths"),
                                       ({"batch_size": 200}, "localizer.batch_size"),
                                       ({"learning_rate": 1e10}, "localizer.learning_rate"),
                                       ({"max_epochs": 10**6}, "localizer.max_epochs"),
                                       ({"model": {"dropout": 1.0}}, "localizer.model.dropout"),
                                       ({"landmark_weight": -1.0}, "localizer.landmark_weight"),
                                       ({"landmark_weight": float("nan")}, "localizer.landmark_weight"),
                                       ({"landmark_weight": 1.0, "model": NO_ANCHORS},
                                        "localizer.landmark_weight")])
def test_bad_config_names_the_key(over, key) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        config(**over)


@pytest.mark.parametrize("preset", ["smoke", "paper"])
def test_presets_validate_and_fit_the_encoder(preset) -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("config", overrides=[f"experiment={preset}"])
    loc = validate(LocalizerConfig, cfg.localizer, "localizer")
    assert loc.data.width == cfg.landmarks.camera.width and loc.batch_size <= loc.data.train_frames()
    assert not set(loc.seeds) & set(loc.tuning_seeds)
    assert (preset == "paper") == (len(loc.seeds) >= 3)
