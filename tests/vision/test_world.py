"""The landmark world: decor vs map, in-view labels, the World file, parallel rendering."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import DataError
from pipeline.vision import render as r
from pipeline.vision import world as lw
from pipeline.vision.appearance import AppearanceModel, draw_appearance

LANDMARKS = ((0.0, 0.0), (3.0, 0.0))
SPEC = lw.WorldSpec(landmarks=LANDMARKS, clutter=4, seed=3)
CAM = r.Camera(48, 48, 60.0, 0.05, 15.0)
MOUNT = lw.Mount()
TRAIN = AppearanceModel(ambient=(0.4, 0.7), exposure=(0.8, 1.2), noise_std=(1, 3), decor_seeds=(0, 1))
WORLD = lw.World(spec=SPEC, camera=CAM, mount=MOUNT,
                 appearances={"reference": AppearanceModel(), "train": TRAIN}, conditions={"tour": "train"},
                 in_view_fraction=0.02, region_radius=0.8)
# on a counter-clockwise circle about landmark 0 (looking at it), then facing away from it
POSES = np.array([[0.0, -0.7, 0.0], [0.7, 0.0, np.pi / 2], [-0.6, 0.0, -np.pi / 2], [0.0, -0.7, np.pi],
                  [3.0, -0.5, 0.0], [2.5, 0.0, np.pi / 2]])  # the last sees landmark 0, not its nearest


def test_decor_repaints_the_room_but_never_the_landmarks():
    a, b = lw.Renderer(SPEC, CAM, MOUNT, decor=0), lw.Renderer(SPEC, CAM, MOUNT, decor=1)
    try:
        d = draw_appearance(AppearanceModel(), 0, 1)
        eye, yaw = lw.camera_pose(POSES[0], MOUNT)
        target = eye + (np.cos(yaw), np.sin(yaw), 0.0)
        for w in (a, b):
            lw.place_robot(w.cid, w.robot, POSES[0])
        light = d.light_direction[0]
        rgb_a, seg = r.render(a.cid, CAM, eye, target, light_direction=light, segmentation=True)
        rgb_b = r.render(b.cid, CAM, eye, target, light_direction=light)
        landmark = np.isin(seg, a.bodies["landmarks"][0])
        assert landmark.mean() > 0.05
        np.testing.assert_array_equal(rgb_a[landmark], rgb_b[landmark])
        assert (rgb_a[~landmark] != rgb_b[~landmark]).any()
        frame, visible = a.frame(POSES[0], d, 0, landmark=0)
        np.testing.assert_array_equal(frame, rgb_a)   # the reference appearance adds nothing
        assert visible == pytest.approx(landmark.mean())
    finally:
        a.close()
        b.close()


def test_landmark_centre_projection_is_what_the_camera_sees():
    renderer = lw.Renderer(SPEC, r.Camera(96, 96, 60.0, 0.05, 15.0), MOUNT)
    try:
        centres = np.asarray(LANDMARKS)[[0, 0, 0, 1]]
        q = POSES[[0, 1, 2, 4]]
        px = lw.landmark_centre_pixels(q, centres, SPEC, MOUNT, renderer.cam)
        assert lw.in_image(px, renderer.cam).all()
        eye, yaw = lw.camera_pose(q, MOUNT)
        for i, j in enumerate([0, 0, 0, 1]):
            target = eye[i] + np.array([np.cos(yaw[i]), np.sin(yaw[i]), 0.0])
            _, seg = r.render(renderer.cid, renderer.cam, eye[i], target, segmentation=True)
            assert seg[int(px[i, 1]), int(px[i, 0])] in renderer.bodies["landmarks"][j]
        away = lw.landmark_centre_pixels(POSES[3:4], centres[:1], SPEC, MOUNT, renderer.cam)
        assert not lw.in_image(away, renderer.cam).any()
    finally:
        renderer.close()


def test_frame_pool_is_deterministic_for_any_worker_count_and_labels_the_view():
    q = np.repeat(POSES, 3, axis=0)
    draws = WORLD.draw_appearance(11, len(q), "tour")
    with lw.FramePool(WORLD, 1) as pool:
        one, in_view = pool.render(q, draws)
    with lw.FramePool(WORLD, 2) as pool:
        two, in_view_2 = pool.render(q, draws)
        again, _ = pool.render(q[:4], draws.take(slice(0, 4)))   # the pool serves many calls
    assert one.dtype == np.uint8 and one.shape == (18, 48, 48, 3)
    np.testing.assert_array_equal(one, two)
    np.testing.assert_array_equal(again, one[:4])
    np.testing.assert_array_equal(in_view, in_view_2)
    np.testing.assert_array_equal(in_view, np.repeat([True, True, True, False, True, False], 3))
    with pytest.raises(ValueError, match="appearance draws"):
        with lw.FramePool(WORLD, 1) as pool:
            pool.render(q, draws.take(slice(0, 3)))


def test_world_file_round_trip_and_errors(tmp_path):
    lw.save_world(WORLD, tmp_path)
    back = lw.load_world(tmp_path)
    assert back == WORLD
    assert back.condition_appearance("tour") == TRAIN
    assert back.condition_appearance("reference") == AppearanceModel()
    with pytest.raises(KeyError, match="held_out"):
        back.condition_appearance("held_out")
    raw = json.loads((tmp_path / lw.WORLD_FILE).read_text())
    assert raw["camera"]["fx"] == pytest.approx(CAM.focal) and raw["camera"]["mount_yaw"] == MOUNT.yaw
    del raw["spec"]
    (tmp_path / lw.WORLD_FILE).write_text(json.dumps(raw))
    with pytest.raises(DataError, match="world.json: malformed"):
        lw.load_world(tmp_path)
    with pytest.raises(DataError, match="missing"):
        lw.load_world(tmp_path / "nowhere")
