"""Per-frame appearance randomisation: seeded draws and what each post-render step does."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.vision.appearance import (
    AppearanceModel,
    apply_appearance,
    box_blur_rows,
    draw_appearance,
    sensor_noise,
)

FRAME = np.random.default_rng(0).integers(40, 200, (24, 32, 3), dtype=np.uint8)


def test_the_reference_model_leaves_frames_untouched():
    d = draw_appearance(AppearanceModel(), 1, 5)
    assert all(apply_appearance(FRAME, d, i) is FRAME for i in range(5))
    np.testing.assert_array_equal(d.ambient, 0.6)
    np.testing.assert_array_equal(d.decor, 0)


def test_draws_are_seeded_and_within_their_ranges():
    m = AppearanceModel(ambient=(0.3, 0.5), exposure=(0.7, 0.8), colour_shift=(0.1, 0.2), noise_std=(1, 2),
                        blur_prob=0.5, blur_px=(2, 4), occluder_prob=0.5, decor_seeds=(3, 4))
    a, b = draw_appearance(m, 7, 400), draw_appearance(m, 7, 400)
    for name in ("ambient", "gains", "noise_seed", "blur_px", "occluder", "decor"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.ambient.min() >= 0.3 and a.ambient.max() <= 0.5
    shift = np.log(a.gains[:, 0] / a.gains[:, 2]) / 2   # red e^c, blue e^-c
    assert np.abs(shift).min() >= 0.1 - 1e-6 and np.abs(shift).max() <= 0.2 + 1e-6 and (shift < 0).any()
    np.testing.assert_allclose(a.gains[:, 1], np.sqrt(a.gains[:, 0] * a.gains[:, 2]), rtol=1e-5)  # exposure
    assert set(np.unique(a.blur_px)) <= {1, 2, 3, 4} and 0.4 < (a.blur_px > 1).mean() < 0.6
    assert set(np.unique(a.decor)) == {3, 4}
    assert np.all(a.occluder[:, 0] + a.occluder[:, 2] <= 1) and 0.4 < (a.occluder[:, 2] > 0).mean() < 0.6
    part = a.take(slice(10, 20))
    assert len(part) == 10 and np.array_equal(part.gains, a.gains[10:20])


def test_gain_occluder_and_blur_do_what_they_say():
    m = AppearanceModel(exposure=(0.5, 0.5))
    out = apply_appearance(FRAME, draw_appearance(m, 0, 1), 0)
    np.testing.assert_array_equal(out, np.rint(FRAME * np.float32(0.5)).astype(np.uint8))
    occluded = AppearanceModel(occluder_prob=1.0, occluder_size=(0.25, 0.25))
    d = draw_appearance(occluded, 0, 1)
    out = apply_appearance(FRAME, d, 0)
    changed = np.argwhere((out != FRAME).any(axis=2))
    assert (out[tuple(changed.T)] == d.occluder_rgb[0]).all()
    assert np.ptp(changed[:, 0]) + 1 == 6 and np.ptp(changed[:, 1]) + 1 == 8   # a quarter of each side
    row = np.zeros((1, 9, 1), np.float32)
    row[0, 4] = 9.0
    np.testing.assert_allclose(box_blur_rows(row, 3)[0, :, 0], [0, 0, 0, 3, 3, 3, 0, 0, 0])
    np.testing.assert_allclose(box_blur_rows(FRAME, 4).mean(), FRAME.mean(), rtol=0.02)


def test_sensor_noise_is_seeded_zero_mean_with_the_requested_spread():
    a, b = sensor_noise(5, (200, 96, 3), 3.0), sensor_noise(5, (200, 96, 3), 3.0)
    np.testing.assert_array_equal(a, b)
    assert abs(a.mean()) < 0.05 and a.std() == pytest.approx(3.0, rel=0.02)
    assert not np.array_equal(a, sensor_noise(6, (200, 96, 3), 3.0))


def test_model_json_round_trip():
    m = AppearanceModel(ambient=(0.3, 0.5), decor_seeds=(3, 4))
    assert AppearanceModel.from_json(m.to_json()) == m
