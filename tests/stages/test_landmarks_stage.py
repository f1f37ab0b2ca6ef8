"""Stage `landmarks` on the smoke preset: determinism, labels vs the rendered view, splits."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from tqdm import tqdm

from pipeline.config import validate
from pipeline.errors import ConfigError, DataError
from pipeline.stage import StageContext
from pipeline.stages import landmarks as stage
from pipeline.vision import render as r
from pipeline.vision.dataset import IMAGES, LandmarkDataset
from pipeline.vision.world import Renderer, camera_pose, in_image, landmark_centre_pixels, sensor_noise

CONF = Path(__file__).resolve().parents[2] / "conf"


def preset_config(*overrides: str, preset: str = "smoke") -> stage.LandmarksConfig:
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("config", overrides=[f"experiment={preset}", *overrides])
    return validate(stage.LandmarksConfig, cfg.landmarks, "landmarks")


def run_stage(cfg: stage.LandmarksConfig, out: Path) -> tuple[dict, LandmarkDataset]:
    out.mkdir(parents=True)
    ctx = StageContext(out=out, inputs={}, log=logging.getLogger("test"),
                       progress=lambda it=None, **kw: tqdm(it, disable=True, **kw))
    metrics = stage.run(cfg, ctx)
    return metrics, LandmarkDataset.open(out)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    cfg = preset_config()
    metrics, data = run_stage(cfg, tmp_path_factory.mktemp("lm") / "two")
    return cfg, metrics, data


def test_smoke_preset_is_the_paper_world_small(smoke):
    cfg, metrics, data = smoke
    assert cfg.workers == 2 and cfg.trajectory.r == 0.8 and cfg.trajectory.k2 == 3.0
    assert len(data.landmarks) == 5 and data.images().shape[1:] == (32, 32, 3)
    per_split = sum(metrics[f"frames_{s}"] for s in ("train", "val", "test"))
    assert metrics["frames"] == len(data.index) == per_split
    assert data.intrinsics["mount_yaw"] == pytest.approx(np.pi / 2)
    assert data.images()[::10].std() > 20  # structured images, not blank


def test_one_and_two_workers_write_identical_bytes(smoke, tmp_path):
    cfg, _, data = smoke
    cfg.workers, cfg.chunk_frames = 1, 37  # other block boundaries too
    _, single = run_stage(cfg, tmp_path / "one")
    assert (single.root / IMAGES).read_bytes() == (data.root / IMAGES).read_bytes()
    assert single.index.equals(data.index)


def test_landmark_centre_is_in_view_and_is_what_the_camera_sees(smoke):
    cfg, metrics, data = smoke
    assert metrics["centre_in_view_fraction"] == 1.0
    # Check the labels against the rendered view at a resolution where a pixel is small.
    spec, (cam, mount) = stage.world_spec(cfg), stage.camera(cfg)
    fine = r.Camera(96, 96, cam.fov_deg, cam.near, cam.far)
    q = data.index[["x", "y", "theta"]].to_numpy()
    centres = data.landmarks[data.index["landmark"].to_numpy()]
    px = landmark_centre_pixels(q, centres, spec, mount, fine)
    assert in_image(px, fine).all()
    world = Renderer(spec, fine, mount)
    try:
        eye, yaw = camera_pose(q, mount)
        for i in range(0, len(q), 7):
            target = eye[i] + np.array([np.cos(yaw[i]), np.sin(yaw[i]), 0.0])
            _, seg = r.render(world.cid, fine, eye[i], target, segmentation=True)
            seen = seg[int(px[i, 1]), int(px[i, 0])]
            assert seen in world.bodies["landmarks"][data.index["landmark"].iloc[i]], f"frame {i}"
    finally:
        world.close()


def test_splits_are_disjoint_by_sequence(smoke):
    cfg, _, data = smoke
    seqs = stage.sequence_table(cfg)
    by_split = {s: set(data.split(s)["sequence"]) for s in ("train", "val", "test")}
    assert not (by_split["train"] & by_split["val"]) and not (by_split["train"] & by_split["test"])
    assert not (by_split["val"] & by_split["test"])
    assert all(data.index.groupby("sequence")["split"].nunique() == 1)
    assert set(seqs["sequence"]) == set(data.index["sequence"])
    assert (seqs["radius"] <= cfg.region_radius + 1e-12).all()


@pytest.mark.parametrize("preset", ["smoke", "paper"])
def test_test_sequences_differ_from_training_in_radius_phase_and_seed(preset):
    seqs = stage.sequence_table(preset_config(preset=preset))
    train, test = seqs[seqs["split"] == "train"], seqs[seqs["split"] != "train"]
    for key in ("radius", "phase", "seed"):
        assert not set(test[key].round(9)) & set(train[key].round(9)), key
    assert (seqs.groupby("split")["landmark"].nunique() == 5).all()


def test_driven_circles_track_the_nominal_radius_and_frequency(smoke):
    cfg, _, data = smoke
    circles = stage.driven_circles(data.index, stage.sequence_table(cfg), data.landmarks)
    assert len(circles) == data.index["sequence"].nunique()
    np.testing.assert_allclose(circles["radius_mean_m"], circles["radius"], atol=0.05)
    np.testing.assert_allclose(circles["f_hz"], cfg.trajectory.f, rtol=0.3)  # 1-2 s arcs in smoke


def test_augmentation_only_on_train_frames(smoke):
    cfg, _, data = smoke
    seqs = stage.sequence_table(cfg)
    aug = stage.frame_augmentation(cfg, data.index, seqs)
    train = (data.index["split"] == "train").to_numpy()
    assert (aug.noise_std[train] > 0).all() and (aug.noise_std[~train] == 0).all()
    assert (aug.gain[~train] == 1).all() and np.unique(aug.gain[train]).size == train.sum()


def test_sensor_noise_is_seeded_zero_mean_with_the_requested_spread():
    a, b = sensor_noise(5, (200, 96, 3), 3.0), sensor_noise(5, (200, 96, 3), 3.0)
    np.testing.assert_array_equal(a, b)
    assert abs(a.mean()) < 0.05 and a.std() == pytest.approx(3.0, rel=0.02)
    assert not np.array_equal(a, sensor_noise(6, (200, 96, 3), 3.0))


def test_corrupted_stage_output_fails_at_load(smoke, tmp_path):
    _, _, data = smoke
    root = tmp_path / "copy"
    root.mkdir()
    for f in data.root.iterdir():
        (root / f.name).write_bytes(f.read_bytes())
    raw = bytearray((root / IMAGES).read_bytes())
    raw[len(raw) // 2] ^= 1
    (root / IMAGES).write_bytes(bytes(raw))
    with pytest.raises(DataError, match=str(root / IMAGES)):
        LandmarkDataset.open(root)


def test_config_rules_name_the_key():
    with pytest.raises(ConfigError, match=r"landmarks\.trajectory\.dt"):
        preset_config("landmarks.trajectory.dt=0.03")
    with pytest.raises(ConfigError, match=r"landmarks\.camera\.far"):
        preset_config("landmarks.camera.far=0.01")
