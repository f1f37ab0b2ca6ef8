"""Theorem 3.1-3.4 bounds and the dwell-time conditions (3-72), (3-78)."""

import dataclasses

import numpy as np
import pytest

from pipeline.sim import bounds_ch3 as bnd

P = bnd.BoundParams(k_s=1.0, k_n2=20.0, k1_hat=1.0, k2_hat=1.5, alpha0=0.2, eps1=0.05, alpha2=0.2,
                    eps2=0.05, dbar=0.02, c=0.8, e_M=2.0, e_T=1.0)


def test_rates_and_constants():
    assert P.lambda_e == 2.0 and P.lambda_hat == 2.0 and P.lambda_u == pytest.approx(2.6)
    assert P.eps == pytest.approx(2e-4)
    assert P.ultimate_ball == pytest.approx(np.sqrt(3) * (np.sqrt(P.beta1) + P.beta3))


def test_max_dwell_makes_3_77_tight():
    """At Delta t = (3-72) bound, the left side of (3-77) equals e_M."""
    rhoh_sq = np.array([0.0, 0.01, 0.05])
    bound, ok = bnd.max_dwell(rhoh_sq, P)
    assert ok.all()
    lhs = bnd.beta7(rhoh_sq, P) + bnd.estimation_bound(bound, P)
    np.testing.assert_allclose(lhs, P.e_M, rtol=1e-10)
    # larger initial error leaves less time
    assert np.all(np.diff(bound) < 0)


def test_max_dwell_not_certifiable_when_beta7_exceeds_e_M():
    bound, ok = bnd.max_dwell(np.array([0.01, 4.0]), P)
    assert ok.tolist() == [True, False]
    assert np.isfinite(bound[0]) and bound[1] == np.inf


def test_min_dwell_guarantees_e_T():
    """After the (3-78) time, the (3-54) bound (hence ||e||) is below e_T."""
    rho_sq = np.array([0.02, 0.1, 0.5])
    bound, ok = bnd.min_dwell(rho_sq, P)
    assert ok.all() and np.all(bound > 0)
    for r, b in zip(rho_sq, bound):
        tau = np.linspace(b, b + 20, 200)
        assert np.all(bnd.error_bound_a(np.full_like(tau, r), tau, P) <= P.e_T + 1e-12)
    # a small arrival error needs no dwell at all (beta_0, beta_2 < 0)
    small, ok_small = bnd.min_dwell(np.array([1e-4]), P)
    assert ok_small.all() and small[0] == 0.0


def test_min_dwell_not_certifiable_below_the_ultimate_ball():
    low = dataclasses.replace(P, e_T=0.9 * P.ultimate_ball)
    bound, ok = bnd.min_dwell(np.array([0.1, 1e-4]), low)
    assert not ok.any() and np.all(bound == np.inf) and not np.isnan(bound).any()


def test_error_bounds_decay_to_their_limits():
    tau = np.array([0.0, 1.0, 100.0])
    b = bnd.error_bound_a(np.full(3, 0.3), tau, P)
    assert b[0] > b[1] > b[2]
    assert b[2] == pytest.approx(P.ultimate_ball, rel=1e-9)
    bh = bnd.error_bound_u(np.full(3, 0.3), tau, P)
    assert bh[0] == pytest.approx(bnd.beta7(0.3, P)) and bh[2] == pytest.approx(np.sqrt(3) * P.beta6)
    # (3-59) starts at ||rho(t_i^a)|| and tends to sqrt(1/(2 lambda_e k_n2))
    r = bnd.rho_bound(np.full(3, 0.3), tau, P)
    assert r[0] == pytest.approx(np.sqrt(0.3)) and r[2] == pytest.approx(np.sqrt(1 / (2 * 2.0 * 20.0)))


def test_estimation_bound_solves_the_comparison_ode():
    """(3-76) is the solution of V' = lambda_u V + eps, V(0) = 0, with V = ||e~||^2 / 2."""
    tau = np.linspace(0, 3, 3001)
    b = bnd.estimation_bound(tau, P)
    v = b ** 2 / 2
    dv = np.gradient(v, tau)
    np.testing.assert_allclose(dv[5:-5], P.lambda_u * v[5:-5] + P.eps, rtol=1e-4)
    assert b[0] == 0.0


def test_a_nonzero_initial_estimation_error_grows_and_shortens_the_max_dwell():
    """(3-76) from e~(t_i^u) = e0 solves V' = lambda_u V + eps with V(0) = e0^2 / 2; e0 = 0 is (3-76)."""
    tau = np.linspace(0, 3, 3001)
    b = bnd.estimation_bound(tau, P, 0.05)
    v = b ** 2 / 2
    np.testing.assert_allclose(np.gradient(v, tau)[5:-5], P.lambda_u * v[5:-5] + P.eps, rtol=1e-4)
    assert b[0] == pytest.approx(0.05)
    np.testing.assert_array_equal(bnd.estimation_bound(tau, P, 0.0), bnd.estimation_bound(tau, P))
    rhoh_sq = np.full(3, 0.01)
    e0 = np.array([0.0, 0.05, 0.2])
    bound, ok = bnd.max_dwell(rhoh_sq, P, e0)
    assert ok.all() and np.all(np.diff(bound) < 0)
    np.testing.assert_allclose(bound[0], bnd.max_dwell(rhoh_sq[:1], P)[0][0], rtol=1e-12)
    lhs = bnd.beta7(rhoh_sq, P) + bnd.estimation_bound(bound, P, e0)  # (3-77) is tight at the bound
    np.testing.assert_allclose(lhs, P.e_M, rtol=1e-10)
    gap = P.e_M - bnd.beta7(0.01, P)
    assert not bnd.max_dwell(np.array([0.01]), P, np.array([gap]))[1][0]


def test_error_budgets_invert_the_bounds():
    rhoh_sq, gap = np.array([0.01, 0.05]), np.array([2.0, 3.0])
    e0 = bnd.departure_budget(rhoh_sq, gap, P)
    np.testing.assert_allclose(bnd.max_dwell(rhoh_sq, P, e0)[0], gap, rtol=1e-9)
    assert bnd.departure_budget(np.array([0.01]), np.array([50.0]), P)[0] == 0.0  # too long a gap
    for eps_m in (0.0, 0.01, 0.2):
        e_bar = bnd.sampled_error_bound(eps_m, 0.1, P)
        assert bnd.measurement_budget(e_bar, 0.1, P) == pytest.approx(eps_m, abs=1e-12)
    rho_sq, dur = np.array([0.02, 0.5]), np.array([3.0, 3.0])
    room = bnd.arrival_budget(rho_sq, dur, P)
    np.testing.assert_allclose(bnd.error_bound_a(rho_sq, dur, P) + room, P.e_T)
