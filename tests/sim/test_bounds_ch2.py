"""Chapter 2 dwell-time and error bounds against hand-computed values, and the audit."""

import math

import numpy as np
import pytest

from pipeline.sim import bounds_ch2 as b
from pipeline.sim.relay_explorer import laplacian


def test_relay_dwell_bound_paper_case_and_prefactors():
    # Table 2-1: k_r_hat = 0.5, d_r = 0.001, e_M,r = 1.5, e^_M,r = 1.2; f_r = 0 so c_r = 0
    hand = math.log(1 / 1e-6 * 0.3 ** 2 + 1) / 1.0  # ln(90001) = 11.4076
    assert b.relay_dwell_bound(0.5, 0.0, 0.001, 1.5, 1.2) == pytest.approx(hand)
    assert hand == pytest.approx(11.40757, abs=1e-5)
    # lambda_r_hat = lambda_r_tilde = 1 here, so printed and derived agree ...
    assert b.relay_dwell_bound(0.5, 0.0, 0.001, 1.5, 1.2, "derived") == pytest.approx(hand)
    # ... but not for another k_r_hat or c_r
    assert b.relay_dwell_bound(0.3, 0.0, 0.001, 1.5, 1.2) == pytest.approx(hand / 0.6)
    lam = 2 * 0.2 + 1
    assert b.relay_dwell_bound(0.5, 0.2, 0.001, 1.5, 1.2, "derived") == pytest.approx(
        math.log(lam / 1e-6 * 0.09 + 1) / lam)
    assert b.relay_dwell_bound(0.5, 0.0, 0.001, 1.2, 1.2) == 0.0  # sweep corner e_M,r = e^_M,r
    with pytest.raises(ValueError):
        b.relay_dwell_bound(0.5, 0.0, 0.001, 1.5, 1.2, "other")


def test_derived_relay_bound_solves_2_35_with_equality():
    c_r, d, eM, ehM = 0.3, 0.01, 1.5, 1.2
    t = b.relay_dwell_bound(0.5, c_r, d, eM, ehM, "derived")
    assert ehM + b.relay_estimation_growth(t, c_r, d) == pytest.approx(eM)


def test_leader_dwell_bound_degenerate_paper_case_and_hand_value():
    assert b.leader_dwell_bound(2.2, 0.001, 0.05, 0.05) == 0.0  # Table 2-1: e~_M,e = e~_m,e
    lam, q = 2 * 2.2 + 1, 0.001 ** 2 / (2 * 2.2 + 1)
    hand = math.log((0.05 ** 2 + q) / (0.02 ** 2 + q)) / lam
    t = b.leader_dwell_bound(2.2, 0.001, 0.05, 0.02)
    assert t == pytest.approx(hand) and t == pytest.approx(0.3393, abs=1e-4)
    # (2-45) started at e~_m,e reaches exactly e~_M,e after that dwell
    assert b.leader_estimation_growth(t, 0.02, 2.2, 0.001) == pytest.approx(0.05)
    assert b.leader_dwell_bound(2.2, 0.001, 0.02, 0.05) == 0.0  # reversed: no admissible dwell


def test_thresholds_and_guub():
    assert b.leader_error_at_service(0.08, 0.05) == pytest.approx(0.13)
    assert b.leader_error_at_loss(0.08, 0.05) == pytest.approx(0.13)
    g = b.guub_paper(k_ef=0.4, lambda_min=2.0, c_1=0.1, c_2=0.3, P_norm=2.0)
    assert g.phi == pytest.approx(0.7) and g.eps == pytest.approx(0.5 ** 2 / 1.6)
    assert g.ultimate == pytest.approx(math.sqrt(0.15625 / 0.7))
    np.testing.assert_allclose(g.at(np.array([0.0]), 1.0), math.sqrt(1 + 0.15625 / 0.7))
    p = b.guub_pinned(k_ef=0.4, mu=1.0, c_1=0.0, c_2=0.3, P_norm=2.0)
    assert p.ultimate == pytest.approx(0.3 / 0.4)  # c_2 / (k mu), the exact ultimate bound
    assert b.Guub(phi=-0.1, eps=1.0).ultimate == math.inf


def test_graph_constants_of_the_follower_pair():
    g = b.graph_constants(laplacian([[0, 1], [1, 0]]))
    assert g == pytest.approx({"lambda_min_L": 0.0, "lambda_2_L": 2.0, "norm_L": 2.0, "mu_pinned": 1.0})


def _paper_theory(**kw):
    base = dict(k_r_hat=0.5, c_r=0.0, d_r_bar=0.001, e_M_r=1.5, e_hat_M_r=1.2, e_tilde_M_r=0.13, R_com=1.5,
                c_e=2.2, d_0_bar=0.001, e_hat_M_e=0.08, e_tilde_M_e=0.05, e_tilde_m_e=0.05, k_ef_hat=0.4,
                c_1=0.0, P_norm=2.46, laplacian=laplacian([[0, 1], [1, 0]]))
    base.update(kw)
    return b.Ch2Theory(**base)


OBSERVED = {"relay_loss_max_s": 15.0, "leader_loss_max_s": 14.0, "c_e_observed": 2.0, "c2_observed": 0.28,
            "explorer_speed_max": 0.22, "v_e_max": 0.4, "relay_init_in_region": 1.0,
            "disturbance_max_ratio": 1.0, "literal_et_max": 2.0, "plant_drift_literal": 0.0,
            "aim_offset_max": 0.5, "turn_radius": 0.8, "relay_estimator_ratio": 0.7}


def test_audit_flags_the_paper_inconsistencies():
    rows = {r["check"]: r for r in b.theory_audit(_paper_theory(), OBSERVED)}
    failing = {c for c, r in rows.items() if not r["holds"]}
    assert failing == {"c_r > 0", "e_tilde_M_e > e_tilde_m_e", "e_tilde_M_e > e_tilde_M_r",
                       "e_tilde_M_r <= e_tilde_m_e", "leader dwell bound is positive",
                       "relay switching within the printed dwell bound",
                       "relay switching within the derived dwell bound",
                       "leader switching within the dwell bound", "E^T (L x I) E >= Lambda_min ||E||^2",
                       "literal x^2 plant keeps e~_0 within e_tilde_M_e"}
    assert rows["e_tilde_M_r + e_tilde_M_e <= R_com"]["value"] == pytest.approx(0.18)
    assert rows["e_tilde_M_r <= e_tilde_m_e"]["value"] == pytest.approx(-0.08)
    # the prefactor check only fails once lambda_r_hat != lambda_r_tilde, e.g. for c_r > 0 as Theorem 2.3 asks
    varied = _paper_theory(k_r_hat=0.3, e_tilde_M_e=0.2, e_tilde_m_e=0.15)
    again = {r["check"]: r for r in b.theory_audit(varied, OBSERVED)}
    assert not again["relay dwell prefactor: printed 1/lambda_r_hat vs derived 1/lambda_r_tilde"]["holds"]
    assert again["e_tilde_M_e > e_tilde_M_r"]["holds"] and again["leader dwell bound is positive"]["holds"]
    assert again["e_tilde_M_r <= e_tilde_m_e"]["holds"]
    lipschitz = {r["check"]: r for r in b.theory_audit(_paper_theory(c_r=0.1), OBSERVED)}
    assert lipschitz["c_r > 0"]["holds"]
    assert not lipschitz["relay dwell prefactor: printed 1/lambda_r_hat vs derived 1/lambda_r_tilde"]["holds"]


def test_only_rows_that_cannot_fail_are_marked_by_construction():
    rows = b.theory_audit(_paper_theory(), OBSERVED)
    assert all(isinstance(r["by_construction"], bool) for r in rows)
    fixed = {r["check"] for r in rows if r["by_construction"]}
    assert fixed == {"disturbances bounded by d_bar", "c_2 bounds ||N_d||"}
    assert all(r["holds"] for r in rows if r["by_construction"])


@pytest.mark.parametrize("key, value, check", [
    ("aim_offset_max", 1.0, "(2-56) aims within turn_radius of the leader"),   # k_vrd = 1: ||x^_0|| / 1
    ("relay_estimator_ratio", 1.5, "relay estimator is the observer (2-6)"),
])
def test_new_audit_rows_can_fail(key, value, check):
    rows = {r["check"]: r for r in b.theory_audit(_paper_theory(), {**OBSERVED, key: value})}
    assert not rows[check]["holds"] and rows[check]["value"] == value
    assert {r["check"]: r for r in b.theory_audit(_paper_theory(), OBSERVED)}[check]["holds"]


def test_relay_estimation_drift_ratio_is_the_linear_growth_of_e_tilde():
    """(2-22) with f_r = 0: ||e~_r|| <= d_r_bar (t - t_l^u), the estimate exact at the last feedback step."""
    t = np.arange(8) * 0.5
    phi = np.array([1, 1, 0, 0, 0, 1, 0, 0], bool)[:, None]
    elapsed = np.array([0, 0, 0.5, 1.0, 1.5, 0, 0.5, 1.0])[:, None]
    d = 0.01
    assert b.relay_estimation_drift_ratio(t, d * elapsed, phi, d)[0] == pytest.approx(1.0)
    assert b.relay_estimation_drift_ratio(t, 0.5 * d * elapsed, phi, d)[0] == pytest.approx(0.5)
    bigger = d * elapsed + np.array([0, 0, 0, 0, 0, 0, 0.004, 0])[:, None]
    assert b.relay_estimation_drift_ratio(t, bigger, phi, d)[0] == pytest.approx(1.8)
    # never in F: the estimate is exact at t_0
    never = np.zeros((8, 1), bool)
    assert b.relay_estimation_drift_ratio(t, d * t[:, None], never, d)[0] == pytest.approx(1.0)
