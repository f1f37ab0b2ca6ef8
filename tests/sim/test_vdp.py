"""Van der Pol (4-18)/(4-19) and the excitation experiment of drift_data."""

import numpy as np
from scipy.integrate import solve_ivp

from pipeline.sim.vdp import THETA, drift, excitation, excited_run


def test_drift_matches_4_18():
    x = np.array([[2.0, -1.0], [0.5, 3.0]])
    for mu in (10.0, 1.0):
        expect = np.array([[mu * (2 - 8 / 3 + 1), 2 / mu], [mu * (0.5 - 0.125 / 3 - 3), 0.5 / mu]])
        assert np.allclose(drift(x, mu), expect)
        out = np.empty_like(x)
        assert drift(x, mu, out) is out and np.allclose(out, expect)


def test_excitation_bounded_and_covering():
    ref = excitation(np.random.default_rng(0), 8.0, 3, (0.01, 0.1))
    data = excited_run(ref, 10.0, 600.0, 0.05)
    assert data["x"].shape == (12001, 2)
    assert np.abs(data["x"]).max() <= 8.0 + 1e-12
    assert np.abs(data["x"]).max(axis=0).min() > 5.0  # both components beyond the circle radius
    assert np.allclose(data["f"], drift(data["x"], 10.0))


def test_input_makes_x_follow_the_reference_exactly():
    """Integrating (4-18)/(4-19) under u(t) from x(0) = r(0) (DOP853, tight tolerances) stays on r(t)."""
    ref = excitation(np.random.default_rng(1), 8.0, 3, (0.01, 0.1))
    mu, horizon = 10.0, 5.0

    def rhs(t, x):
        tt = np.array([t])
        r, rd = ref.value(tt)[0], ref.rate(tt)[0]
        u = (rd - drift(r, mu)) / THETA
        return drift(x, mu) + THETA * u

    sol = solve_ivp(
        rhs,
        (0.0, horizon),
        ref.value(np.array([0.0]))[0],
        method="DOP853",
        rtol=1e-11,
        atol=1e-11,
        t_eval=np.linspace(0, horizon, 41),
    )
    assert sol.success
    assert np.abs(sol.y.T - ref.value(sol.t)).max() < 1e-6
    assert np.abs(ref.value(sol.t)).max() > 1.0  # a non-trivial stretch of the experiment
