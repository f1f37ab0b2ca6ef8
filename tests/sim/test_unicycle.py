"""Unicycle kinematics (3-1), circle reference and the (3-80) tracking controller."""

import numpy as np
import pytest

from pipeline.sim.unicycle import (
    circle_errors,
    circle_reference,
    circle_tracking_control,
    input_matrix,
    simulate_circle_tracking,
    unicycle_rhs,
    wrap_angle,
)


def test_rhs_matches_input_matrix_and_adds_disturbance():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4, 5, 3))
    v = rng.normal(size=(4, 5, 2))
    d = rng.normal(size=(4, 5, 3))
    expected = np.einsum("...ij,...j->...i", input_matrix(q), v)
    np.testing.assert_allclose(unicycle_rhs(q, v), expected)
    np.testing.assert_allclose(unicycle_rhs(q, v, d), expected + d)


def test_wrap_angle_range():
    a = np.array([-np.pi, np.pi, 3 * np.pi, -3.5 * np.pi, 0.1])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(w[:2], [np.pi, np.pi])


def test_circle_reference_is_a_unicycle_trajectory():
    """q_d' = S(q_d) v_r (3-6): finite-difference velocity matches the reference inputs."""
    center, r, f = np.array([3.0, 0.0]), 0.8, 0.05
    t = np.linspace(0, 20, 2001)
    q_d, v_r = circle_reference(t, center, r, f, phase=0.3)
    np.testing.assert_allclose(v_r, [2 * np.pi * f * r, 2 * np.pi * f])
    np.testing.assert_allclose(np.linalg.norm(q_d[:, :2] - center, axis=1), r)
    dt = t[1] - t[0]
    dq = np.diff(q_d, axis=0)
    dq[:, 2] = wrap_angle(dq[:, 2])
    mid = (q_d[1:] + q_d[:-1]) / 2
    mid[:, 2] = q_d[:-1, 2] + dq[:, 2] / 2
    np.testing.assert_allclose(dq / dt, unicycle_rhs(mid, v_r), atol=1e-4)


def test_control_is_feedforward_on_the_reference():
    q_d, v_r = circle_reference(np.array([0.0, 1.0, 7.0]), np.zeros(2), 0.8, 0.05)
    np.testing.assert_allclose(circle_tracking_control(q_d, q_d, v_r, 0.5, 3.0),
                               np.broadcast_to(v_r, (3, 2)), atol=1e-14)


def test_errors_are_body_frame_and_wrapped():
    q = np.array([1.0, 2.0, np.pi / 2])
    q_d = np.array([0.0, 2.0, np.pi / 2 - 2 * np.pi + 0.1])
    e = circle_errors(q, q_d)
    np.testing.assert_allclose(e, [0.0, -1.0, -0.1], atol=1e-12)


def test_tracks_the_circle_from_an_offset_start():
    """(3-80) with k1 = 0.5, k2 = 3 (Section 3.4): steady-state position error < 1 mm."""
    center, r, f = np.array([1.5, 2.6]), 0.8, 0.05
    q0 = np.array([[1.5 + 0.3, 2.6 - 0.4, 2.0], [1.5, 2.6, -1.0]])  # batch of two starts
    t = np.arange(0, 60.0 + 1e-9, 0.02)
    q, q_d, v = simulate_circle_tracking(q0, t, center, r, f, 0.5, 3.0)
    err = circle_errors(q, q_d[:, None, :])
    assert np.abs(err[0, :, :2]).max() > 0.2
    tail = t > 40.0
    assert np.linalg.norm(err[tail, :, :2], axis=-1).max() < 1e-3
    assert np.abs(err[tail, :, 2]).max() < 1e-3
    assert v.shape == (t.size, 2, 2)


def test_disturbed_tracking_stays_bounded():
    center, r, f = np.zeros(2), 0.8, 0.05
    t = np.arange(0, 40.0, 0.02)
    q0 = circle_reference(0.0, center, r, f)[0]

    def dist(tk):
        return 0.02 * np.array([np.sin(tk), np.cos(0.7 * tk), 0.5 * np.sin(0.3 * tk)])

    q, q_d, _ = simulate_circle_tracking(q0, t, center, r, f, 0.5, 3.0, disturbance=dist)
    err = np.linalg.norm(circle_errors(q, q_d)[:, :2], axis=-1)
    assert 1e-4 < err.max() < 0.1


@pytest.mark.parametrize("shape", [(), (7,), (2, 3)])
def test_shapes_broadcast(shape):
    q = np.zeros(shape + (3,))
    v_r = np.array([0.25, 0.3])
    assert circle_tracking_control(q, q, v_r, 0.5, 3.0).shape == shape + (2,)
    assert unicycle_rhs(q, np.zeros(shape + (2,))).shape == shape + (3,)
