"""Stage `localizer` on a tiny fake landmark dataset: training, artifacts, report rows."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from models.localizer import load_localizer, predict_poses
from pipeline.config import validate
from pipeline.errors import ConfigError
from pipeline.stage import StageContext
from pipeline.stages import localizer as stage
from pipeline.vision.dataset import write_dataset

LANDMARKS = np.array([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0], [4.5, 2.6], [1.5, 2.6]])
INTRINSICS = {"width": 32, "height": 32, "fov_deg": 60.0, "fx": 27.7, "fy": 27.7, "cx": 16.0, "cy": 16.0,
              "near": 0.05, "far": 20.0, "mount_height": 0.3, "mount_yaw": math.pi / 2}
PAPER = {"ch3": {"table_3_1": {"AtLoc": {"median_position_m": 0.21, "median_orientation_deg": 7.56},
                               "dissertation": {"median_position_m": 0.15, "median_orientation_deg": 10.41}}}}


def _frames(landmark: int, phase: np.ndarray) -> np.ndarray:
    """32x32 frames whose pattern moves with the circle phase, tinted per landmark."""
    u = np.linspace(0.0, 2.0 * np.pi, 32)
    wave = 0.5 + 0.5 * np.sin(u[None, None, :] + phase[:, None, None]) * np.cos(u[None, :, None] * 0.5)
    tint = np.array([[1, 0.3, 0.3], [0.3, 1, 0.3], [0.3, 0.3, 1], [1, 1, 0.3], [0.3, 1, 1]])[landmark]
    return (255 * wave[..., None] * tint).astype(np.uint8)


def make_dataset(root: Path, per_sequence: int = 16) -> None:
    """Five landmarks, one train/val/test sequence each, the robot on a 0.8 m circle."""
    images, rows, seq = [], [], 0
    for j, (cx, cy) in enumerate(LANDMARKS):
        for split, offset in (("train", 0.0), ("val", 0.2), ("test", 0.1)):
            phase = offset + np.linspace(0, 2 * np.pi, per_sequence, endpoint=False)
            images.append(_frames(j, phase))
            heading = np.arctan2(np.sin(phase + np.pi / 2), np.cos(phase + np.pi / 2))
            rows.append(pd.DataFrame({"split": split, "landmark": j, "sequence": seq,
                                      "t": np.arange(per_sequence) * 0.5,
                                      "x": cx + 0.8 * np.cos(phase), "y": cy + 0.8 * np.sin(phase),
                                      "theta": heading}))
            seq += 1
    index = pd.concat(rows, ignore_index=True)
    index.insert(0, "frame", np.arange(len(index)))
    write_dataset(root, np.concatenate(images), index, INTRINSICS, LANDMARKS)


def smoke_config(**over) -> stage.LocalizerConfig:
    node = {"seed": 0, "threads": 1, "model": {"widths": [8, 16], "feat_dim": 32, "dropout": 0.1},
            "batch_size": 16, "max_epochs": 4, "patience": 4, "learning_rate": 3e-3, "lr_schedule": "cosine",
            **over}
    return validate(stage.LocalizerConfig, node, "localizer")


@pytest.fixture(scope="module")
def artifact(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("loc")
    make_dataset(root / "landmarks")
    out = root / "out"
    out.mkdir()
    ctx = StageContext(out=out, inputs={"landmarks": root / "landmarks"}, log=logging.getLogger("test"),
                       progress=lambda it=None, **kw: it)
    metrics = stage.run(smoke_config(), ctx)
    assert set(metrics) >= {"atloc_median_position_m", "posenet_median_orientation_deg"}
    return out


def test_artifacts_and_training_lowers_the_loss(artifact: Path) -> None:
    for v in ("atloc", "posenet"):
        assert (artifact / f"{v}.npz").is_file() and (artifact / f"{v}.json").is_file()
        curves = pd.read_csv(artifact / f"curves_{v}.csv")
        assert len(curves) == 4
        assert curves["train_loss"].iloc[-1] < curves["train_loss"].iloc[0]
        assert curves["gamma"].iloc[0] != -2.0   # the loss weights are trained too
    assert (artifact / "lightning_logs" / "atloc" / "metrics.csv").is_file()


def test_saved_model_reproduces_the_stored_predictions(artifact: Path) -> None:
    pred = pd.read_parquet(artifact / "predictions.parquet")
    assert (pred["split"] == "test").all() and len(pred) == 5 * 16
    images = np.load(artifact.parent / "landmarks" / "images.npy")[pred["frame"].to_numpy()]
    again = predict_poses(load_localizer(artifact / "atloc"), images)
    np.testing.assert_allclose(again, pred[["atloc_x", "atloc_y", "atloc_theta"]].to_numpy(), atol=1e-6)


def test_metrics_match_predictions(artifact: Path) -> None:
    pred = pd.read_parquet(artifact / "predictions.parquet")
    table = pd.read_csv(artifact / "metrics.csv", dtype={"landmark": str})
    assert sorted(table["landmark"].unique()) == ["1", "2", "3", "4", "5", "all"]
    pos = np.hypot(pred["posenet_x"] - pred["x"], pred["posenet_y"] - pred["y"])
    d = np.angle(np.exp(1j * (pred["posenet_theta"] - pred["theta"])))
    row = table[(table["variant"] == "posenet") & (table["landmark"] == "all")].iloc[0]
    assert row["median_position_m"] == pytest.approx(np.median(pos))
    assert row["mean_orientation_deg"] == pytest.approx(np.degrees(np.abs(d)).mean())


def test_report_rows_and_figures(artifact: Path) -> None:
    sec = stage.report(smoke_config(), artifact, PAPER)
    t = sec.tables["table_3_1"]
    assert list(t.columns[:4]) == ["method", "source", "median_position_m", "median_orientation_deg"]
    assert list(t["source"]) == ["paper", "paper", "ours", "ours"]
    assert t.iloc[0]["median_position_m"] == 0.21 and t.iloc[1]["median_orientation_deg"] == 10.41
    assert t.iloc[2:]["median_position_m"].notna().all()
    assert len(sec.tables["localizer_per_landmark"]) == 2 * 6
    assert len(sec.paper_vs_ours) == 2 and sec.paper_vs_ours["paper"].tolist() == [0.15, 10.41]
    assert set(sec.figures) == {"fig_3_2a", "fig_3_2b", "fig_3_3a", "fig_3_3b", "fig_3_4a", "fig_3_4b",
                                "fig_3_train", "fig_3_attention"}
    assert isinstance(sec.summary["attention_beats_baseline_position"], bool)


def test_parallel_workers_give_the_same_models(artifact: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    ctx = StageContext(out=out, inputs={"landmarks": artifact.parent / "landmarks"},
                       log=logging.getLogger("test"), progress=lambda it=None, **kw: it)
    stage.run(smoke_config(workers=2), ctx)
    a, b = (pd.read_parquet(d / "predictions.parquet") for d in (artifact, out))
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    tables = [pd.read_csv(d / "metrics.csv") for d in (artifact, out)]
    pd.testing.assert_frame_equal(*tables, check_exact=True)


@pytest.mark.parametrize("over, key", [({"variants": ["atloc", "vit"]}, "localizer.variants"),
                                       ({"variants": []}, "localizer.variants"),
                                       ({"learning_rate": 0.0}, "localizer.learning_rate"),
                                       ({"lr_schedule": "step"}, "localizer.lr_schedule"),
                                       ({"model": {"dropout": 1.0}}, "localizer.model.dropout")])
def test_bad_config_names_the_key(over, key) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        smoke_config(**over)
