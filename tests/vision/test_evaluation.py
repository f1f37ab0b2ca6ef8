"""Scoring and baselines: errors, wrong landmark, pixel kNN, pose oracle, statistics over seeds."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.vision import evaluation as ev

CENTRES = np.array([[0.0, 0.0], [3.0, 0.0]])


def test_errors_wrap_the_heading_and_flag_the_wrong_landmark():
    pred = np.array([[0.3, 0.4, np.pi - 0.01], [2.0, 0.0, 0.0]])
    true = np.array([[0.0, 0.0, -np.pi + 0.01], [0.5, 0.0, 0.5]])
    pos, rot = ev.pose_errors(pred, true)
    np.testing.assert_allclose(pos, [0.5, 1.5])
    np.testing.assert_allclose(rot, np.degrees([0.02, 0.5]))
    np.testing.assert_array_equal(ev.wrong_landmark(pred, np.array([0, 0]), CENTRES), [False, True])


def test_pixel_features_ignore_brightness_and_knn_finds_the_same_view():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 200, (30, 48, 48, 3), dtype=np.uint8)
    poses = rng.uniform(-1, 1, (30, 3))
    f = ev.pixel_features(images, 24)
    assert f.shape == (30, 24 * 24 * 3) and np.allclose(np.linalg.norm(f, axis=1), 1, atol=1e-5)
    brighter = np.clip(images.astype(int) + 20, 0, 255).astype(np.uint8)
    np.testing.assert_allclose(ev.pixel_features(brighter, 24), f, atol=1e-5)
    np.testing.assert_allclose(ev.pixel_knn(f, poses, f[[4, 9]], k=1), poses[[4, 9]])
    three = ev.pixel_knn(f, poses, f[[4]], k=3)
    assert not np.allclose(three, poses[[4]])   # the mean of three neighbours


def test_mean_pose_is_the_mean_position_and_circular_mean_heading():
    train = np.array([[0.0, 1.0, np.pi - 0.1], [2.0, 3.0, -np.pi + 0.1]])
    out = ev.mean_pose(train, 4)
    assert out.shape == (4, 3)
    np.testing.assert_allclose(out[:, :2], [[1.0, 2.0]] * 4)
    np.testing.assert_allclose(np.abs(out[:, 2]), np.pi)   # across the cut, not 0


def test_pose_oracle_returns_the_nearest_training_pose_and_its_distance():
    train = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, np.pi / 2]])
    query = np.array([[0.1, 0.0, 0.0], [0.0, 0.0, 1.4], [0.9, 0.0, np.pi]])
    nearest, dist = ev.pose_oracle(train, query, heading_length_m=0.8)
    np.testing.assert_array_equal(nearest, train[[0, 2, 2]])
    np.testing.assert_allclose(dist[:2], [0.1, 2 * 0.8 * np.sin((np.pi / 2 - 1.4) / 2)])
    # closer than (1, 0, 0), which is a heading of pi (a chord of 2 L) away
    assert dist[2] == pytest.approx(np.hypot(0.9, 2 * 0.8 * np.sin(np.pi / 4)))


def test_statistics_per_seed_and_over_seeds():
    errors = pd.DataFrame({"condition": "iid", "method": ["cnn"] * 8 + ["knn"] * 4,
                           "seed": pd.array([0] * 4 + [1] * 4 + [None] * 4, dtype="Int64"),
                           "position_m": [1, 2, 3, 4, 2, 4, 6, 8, 1, 1, 1, 1.0],
                           "orientation_deg": np.arange(12.0), "wrong_landmark": [0, 0, 0, 1] * 3})
    stats = ev.error_statistics(errors, ["condition", "method", "seed"])
    assert len(stats) == 3 and stats["seed"].isna().sum() == 1   # the seedless baseline is kept
    np.testing.assert_allclose(stats["median_position_m"], [2.5, 5.0, 1.0])
    np.testing.assert_allclose(stats["wrong_landmark_rate"], 0.25)
    np.testing.assert_allclose(stats["p90_position_m"], [3.7, 7.4, 1.0])
    agg = ev.over_seeds(stats, ["condition", "method"]).set_index("method")
    assert agg.loc["cnn", "median_position_m"] == 3.75 and agg.loc["cnn", "seeds"] == 2
    assert agg.loc["cnn", "median_position_m_sd"] == pytest.approx(np.std([2.5, 5.0], ddof=1))
    assert agg.loc["knn", "seeds"] == 1 and np.isnan(agg.loc["knn", "median_position_m_sd"])
    assert agg.loc["cnn", "frames"] == 4
