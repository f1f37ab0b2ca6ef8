"""Trajectory families of the landmark dataset: geometry of each, seeded and independent."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.vision import trajectories as tr

CENTRE = np.array([3.0, 0.0])


def bearing_off_axis(q: np.ndarray, centre: np.ndarray, mount_yaw: float) -> np.ndarray:
    """Angle (rad) between the camera's optical axis and the direction to ``centre``."""
    to_centre = np.arctan2(centre[1] - q[:, 1], centre[0] - q[:, 0])
    return np.angle(np.exp(1j * (to_centre - q[:, 2] - mount_yaw)))


def spec(frames: int = 60) -> tr.CircleSpec:
    return tr.CircleSpec(f=0.05, k1=0.5, k2=3.0, dt=0.05, frame_every=2, frames=frames,
                         disturbance_bound=(0.03, 0.03, 0.05), initial_error=(0.03, 0.03, 0.05))


def test_closed_loop_circles_track_their_own_radius_and_do_not_depend_on_the_batch():
    centres, radii, phases = np.array([CENTRE, CENTRE, [0.0, 0.0]]), np.array([0.4, 1.0, 0.7]), np.zeros(3)
    t, q = tr.simulate_circles(centres, radii, phases, [1, 2, 3], spec())
    assert q.shape == (3, 60, 3) and t[1] == pytest.approx(0.1)
    driven = np.hypot(q[..., 0] - centres[:, None, 0], q[..., 1] - centres[:, None, 1])
    np.testing.assert_allclose(driven.mean(axis=1), radii, atol=0.05)
    _, alone = tr.simulate_circles(centres[1:2], radii[1:2], phases[1:2], [2], spec())
    np.testing.assert_array_equal(alone[0], q[1])  # a sequence depends on its own seed only
    t_ref, ref = tr.reference_circles(centres, radii, phases, [1, 2, 3], spec())
    np.testing.assert_array_equal(t_ref, t)
    np.testing.assert_allclose(np.hypot(ref[..., 0] - centres[:, None, 0], ref[..., 1] - centres[:, None, 1]),
                               np.broadcast_to(radii[:, None], (3, 60)))
    assert np.abs(q - ref)[..., :2].max() < 0.15   # (3-80) keeps the robot near its reference


def test_free_poses_fill_the_annulus_with_the_landmark_within_the_bearing():
    q = tr.free_poses(np.random.default_rng(0), CENTRE, 2000, (0.4, 0.9), np.radians(25), np.pi / 2)
    r = np.hypot(q[:, 0] - CENTRE[0], q[:, 1] - CENTRE[1])
    assert r.min() >= 0.4 and r.max() <= 0.9 and np.median(r) > 0.65  # uniform by area, not by radius
    off = bearing_off_axis(q, CENTRE, np.pi / 2)
    assert np.abs(off).max() <= np.radians(25) + 1e-9 and np.abs(off).max() > np.radians(24)
    assert np.all(np.abs(q[:, 2]) <= np.pi)


@pytest.mark.parametrize("curvature", [0.0, 0.4, -0.4])
def test_a_pass_sees_the_landmark_on_axis_at_its_closest_point(curvature):
    q, s = tr.pass_poses(CENTRE[None], [0.5], [1.0], [curvature], 0.9, 41, np.pi / 2)
    q, s = q[0], s[0]
    d = np.hypot(q[:, 0] - CENTRE[0], q[:, 1] - CENTRE[1])
    assert d.max() <= 0.9 + 1e-2 and d[[0, -1]].min() > 0.85   # it spans the reach
    assert s[20] == pytest.approx(0.0, abs=1e-2) and d.min() == pytest.approx(0.5, abs=1e-3)
    assert abs(bearing_off_axis(q[20:21], CENTRE, np.pi / 2)[0]) < 1e-2
    step = np.hypot(*np.diff(q[:, :2], axis=0).T)
    np.testing.assert_allclose(step, step[0], rtol=1e-3)       # evenly spaced along the path
    heading_rate = np.diff(np.unwrap(q[:, 2])) / np.diff(s)
    np.testing.assert_allclose(heading_rate, curvature, atol=1e-9)  # a unicycle with constant inputs
    approach, s_in = tr.pass_poses(np.stack([CENTRE, -CENTRE]), [0.5, 0.6], [1.0, 2.0], [curvature, 0.0], 1.3,
                                   11, np.pi / 2, entering_only=True)
    assert approach.shape == (2, 11, 3) and (s_in[:, -1] == 0.0).all()
    assert np.hypot(*(approach[0, 0, :2] - CENTRE)) == pytest.approx(1.3, abs=1e-2)
    np.testing.assert_allclose(approach[0], tr.pass_poses(CENTRE[None], [0.5], [1.0], [curvature], 1.3, 11,
                                                          np.pi / 2, entering_only=True)[0][0])  # batch-free


def test_arc_is_continuous_in_the_curvature():
    s = np.linspace(-1, 1, 9)
    np.testing.assert_allclose(tr.arc(CENTRE, 0.3, 1e-9, s), tr.arc(CENTRE, 0.3, 0.0, s), atol=1e-9)


def test_jitter_and_nearest_landmark():
    q = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.2, 0.0, 0.0]])
    moved = tr.jitter(np.random.default_rng(0), np.zeros((500, 3)), (0.05, 0.05, 0.1))
    assert np.abs(moved).max(axis=0) == pytest.approx([0.05, 0.05, 0.1], rel=0.02)
    j, d = tr.nearest_landmark(q, np.array([[0.0, 0.0], [3.0, 0.0]]))
    np.testing.assert_array_equal(j, [0, 0, 1])
    np.testing.assert_allclose(d, [0.0, 1.0, 0.2])
