"""Stage `landmarks` on the smoke preset: through the runner (runtime outside the key),
splits and conditions, in-view labels, the world file, the report, and bad configs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipeline import runner
from pipeline.config import validate
from pipeline.errors import ConfigError
from pipeline.stages.landmarks import plan, present
from pipeline.stages.landmarks.schema import LandmarksConfig
from pipeline.vision.dataset import IMAGES, INDEX, LandmarkDataset
from pipeline.vision.world import load_world

CONF = Path(__file__).resolve().parents[2] / "conf"


def compose_cfg(*overrides: str, preset: str = "smoke"):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose("config", overrides=[f"experiment={preset}", *overrides])


def preset_config(*overrides: str, preset: str = "smoke") -> LandmarksConfig:
    return validate(LandmarksConfig, compose_cfg(*overrides, preset=preset).landmarks, "landmarks")


def run_through_runner(tmp: Path, workers: int):
    cfg = compose_cfg("target=landmarks", "tracking=none", f"paths.data={tmp / 'data'}",
                      f"paths.outputs={tmp / 'outputs'}", f"runtime.workers={workers}")
    return runner.run(cfg, "smoke")["landmarks"], cfg


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    result, cfg = run_through_runner(tmp_path_factory.mktemp("lm2"), workers=2)
    return preset_config(), result, LandmarkDataset.open(result.path), cfg


def test_runtime_workers_change_neither_the_key_nor_a_byte(smoke, tmp_path):
    _, two, data, _ = smoke
    one, _ = run_through_runner(tmp_path, workers=1)
    assert one.key == two.key
    for name in (IMAGES, INDEX, "world.json", "sequences.parquet"):
        assert (one.path / name).read_bytes() == (two.path / name).read_bytes(), name


def test_every_split_and_condition_is_there_and_shows_its_landmark(smoke):
    cfg, _, data, _ = smoke
    assert data.images().shape[1:] == (32, 32, 3) and len(data.landmarks) == 5
    seen = data.index[data.index["in_view"]]
    assert set(seen["condition"]) == {"train", "val", "shifted_appearance", "iid", "held_out_trajectory",
                                      "held_out_appearance", "tour"}
    assert (seen.groupby("condition")["landmark"].nunique() == 5).all()
    assert data.index.groupby("sequence")["split"].nunique().eq(1).all()  # splits are by sequence
    passes = data.index[data.index["family"] == "pass"]
    assert 0 < passes["in_view"].mean() < 1   # a pass sees its landmark only near the closest point
    np.testing.assert_array_equal(data.index["in_view"], data.index["visible"] >= cfg.in_view_fraction)


def test_held_out_and_shifted_appearance_use_their_own_decors_and_the_rest_the_training_decors(smoke):
    cfg, _, data, _ = smoke
    decor = data.index.groupby("condition")["decor"].unique()
    seeds = {name: set(a.decor_seeds) for name, a in cfg.appearance.items()}
    assert set(decor["held_out_appearance"]) == seeds["held_out"]
    assert set(decor["shifted_appearance"]) == seeds["shifted"]   # validation's own shift
    assert set(decor["train"]) <= seeds["train"]
    assert not (seeds["held_out"] & seeds["train"] or seeds["shifted"] & (seeds["train"] | seeds["held_out"]))


def test_the_world_file_renders_the_dataset_frames_again(smoke):
    from pipeline.stages.landmarks.compute import frame_appearance
    from pipeline.vision.world import FramePool

    cfg, result, data, _ = smoke
    world = load_world(result.path)
    assert world == plan.world(cfg)
    assert world.intrinsics() == data.intrinsics
    frames = plan.plan_frames(cfg)
    draws = frame_appearance(cfg, world, frames)
    rows = np.flatnonzero(data.index["condition"] == "tour")[:5]
    with FramePool(world, 1) as pool:
        images, in_view = pool.render(frames.q[rows], draws.take(rows))
    np.testing.assert_array_equal(images, data.images()[rows])
    np.testing.assert_array_equal(in_view, data.index["in_view"].to_numpy()[rows])


def test_planned_sequences_differ_in_seed_and_adding_a_set_changes_no_other(smoke):
    cfg = smoke[0]
    base = plan.plan_frames(cfg, closed_loop=False)
    more = preset_config("+landmarks.sets.extra={split: train, family: free, frames: 3}")
    grown = plan.plan_frames(more, closed_loop=False)
    n = len(base.t)
    np.testing.assert_array_equal(grown.q[:n], base.q)
    seeds = {plan.sequence_seed(cfg, name, j, k) for name, s in cfg.sets.items() for j in range(5)
             for k in range(s.sequences)}
    assert len(seeds) == sum(5 * s.sequences for s in cfg.sets.values())


def test_report_section(smoke):
    cfg, result, _, full = smoke
    sec = present.report(cfg, result.path, OmegaConf.to_container(full.paper, resolve=True))
    summary = sec.tables["landmarks_summary"]
    assert list(summary["set"]) == list(cfg.sets) and (summary["in_view_frames"] > 0).all()
    assert sec.audit["holds"].all() and {"fig_3_1", "fig_3_1_frames"} == set(sec.figures)
    assert sec.paper_vs_ours.set_index("kind").loc["measured", "ours"] == pytest.approx(0.05, rel=0.2)


@pytest.mark.parametrize("override, key", [
    ("landmarks.sets.pass.family=spiral", "landmarks.sets.pass.family"),
    ("landmarks.sets.iid_free.condition=ood", "landmarks.sets.iid_free.condition"),
    ("+landmarks.sets.train_free.condition=iid", "landmarks.sets.train_free.condition"),
    ("+landmarks.sets.tour.appearance=night", "landmarks.sets.tour.appearance"),
    ("landmarks.sets.appearance_free.appearance=train", "landmarks.sets.appearance_free.appearance"),
    ("landmarks.sets.val_circle.split=test", "landmarks.sets.val_circle.condition"),
    ("+landmarks.sets.val_circle.condition=iid", "landmarks.sets.val_circle.condition"),
    ("landmarks.sets.val_shifted_free.appearance=train", "landmarks.sets.val_shifted_free.appearance"),
    ("landmarks.sets.train_circle.distance_m=[0.4,2.0]", "landmarks.sets.train_circle.distance_m"),
    ("landmarks.sets.approach.reach_m=3.0", "landmarks.sets.approach.reach_m"),
    ("landmarks.sets.train_free.distance_m=[0.1,0.5]", "landmarks.sets.train_free.distance_m"),
    ("landmarks.sets.pass.reach_m=0.5", "landmarks.sets.pass.reach_m"),
    ("landmarks.sets.train_circle.sequences=0", "landmarks.sets.train_circle.sequences"),
    ("landmarks.camera.width=8", "landmarks.camera.width"),
    ("landmarks.camera.mount_yaw_deg=-90", "landmarks.sets.train_circle"),
    ("landmarks.appearance.train.ambient=[0.8,0.2]", "landmarks.appearance.train.ambient"),
    ("landmarks.circle.dt=0.03", "landmarks.circle.dt"),
    ("landmarks.tour.order=[0,9]", "landmarks.tour.order"),
    ("landmarks.appearance.train.decor_seeds=[0,7]", "landmarks.appearance.held_out.decor_seeds"),
    ("landmarks.appearance.shifted.decor_seeds=[1]", "landmarks.appearance.shifted.decor_seeds"),
    ("landmarks.appearance.shifted.decor_seeds=[7]", "landmarks.appearance.held_out.decor_seeds"),
    ("landmarks.appearance.train.decor_seeds=[99999999999999999999]",
     "landmarks.appearance.train.decor_seeds"),
])
def test_bad_config_names_the_key(override, key):
    with pytest.raises(ConfigError, match=rf"^{key.replace('.', r'[.]')}\b"):
        preset_config(override)


def test_an_empty_split_is_rejected():
    with pytest.raises(ConfigError, match="'val' split is empty"):
        preset_config(*(f"~landmarks.sets.{s}" for s in ("val_circle", "val_free", "val_shifted_circle",
                                                          "val_shifted_free")))


def test_footprint_counts_every_frame():
    cfg = preset_config(preset="paper")
    total = sum(b for _, b in cfg.footprint())
    frames = sum(5 * s.sequences * s.frames for s in cfg.sets.values())
    assert frames * 96 * 96 * 3 <= total <= 2 * frames * 96 * 96 * 3


def test_a_frame_is_the_same_whatever_its_client_rendered_before():
    """Frame 26616 of the paper preset (a held-out-trajectory pass in decor 9) is one of the
    rare frames whose TinyRenderer pixels flip with the parity of the client's call count (a
    grey level at one pixel): two cold renders of session 8 and 9 differed there. Rendered
    first, after one other frame, and twice in a row, it must give the same bytes."""
    from pipeline.stages.landmarks.compute import frame_appearance
    from pipeline.vision.world import Renderer

    cfg = preset_config(preset="paper")
    world, frames = plan.world(cfg), plan.plan_frames(cfg)
    draws = frame_appearance(cfg, world, frames)
    f, before = 26616, 26068
    landmark, _ = world.nearest_landmark(frames.q)
    assert int(draws.decor[f]) == int(draws.decor[before]) == 9
    renderer = Renderer(world.spec, world.camera, world.mount, 9)
    try:
        def frame(i: int) -> np.ndarray:
            return renderer.frame(frames.q[i], draws, i, int(landmark[i]))[0]
        first = frame(f)
        frame(before)
        after_one, again = frame(f), frame(f)
    finally:
        renderer.close()
    np.testing.assert_array_equal(after_one, first)
    np.testing.assert_array_equal(again, first)
