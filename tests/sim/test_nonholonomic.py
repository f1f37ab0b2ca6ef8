"""Section 3.2 controller, predictor, reset map and reference (3-6)-(3-79)."""

import dataclasses

import numpy as np
import pytest

from pipeline.sim import nonholonomic as nh
from pipeline.sim.bounds_ch3 import BoundParams, max_dwell
from pipeline.sim.disturbance import sinusoid_disturbance
from pipeline.sim.tour import (
    exploration_reference,
    region_membership,
    tour_reference,
    tour_schedule,
    tour_waypoints,
)
from pipeline.sim.unicycle import unicycle_rhs

WP = np.array([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0], [4.5, 2.6], [1.5, 2.6]])
DBAR = np.array([0.01, 0.01, 0.01])
CP = nh.ControllerParams(k_s=1.0, k_n2=20.0, k1_hat=1.0, k2_hat=1.0, alpha0=0.2, alpha1=1.0, eps1=0.05,
                         alpha2=0.2, alpha3=1.0, eps2=0.05, dbar3=0.01, dbar4=0.025)
BP = BoundParams(k_s=1.0, k_n2=20.0, k1_hat=1.0, k2_hat=1.0, alpha0=0.2, eps1=0.05, alpha2=0.2, eps2=0.05,
                 dbar=float(np.linalg.norm(DBAR)), c=0.8, e_M=2.0, e_T=1.0)
BOX = nh.ProjectionBox(lo=np.array([-2.0, -2.0, -2 * np.pi]), hi=np.array([8.0, 5.0, 4 * np.pi]), layer=0.2)


@pytest.fixture(scope="module")
def ref():
    return exploration_reference(WP, speed=0.5, omega_peak=1.5, laps=1.0, h=0.01)


def run(ref, radius=0.8, fill=1.0, draws=1, seed=0, offset=(0.05, -0.05, 0.05)):
    dist = sinusoid_disturbance(np.random.default_rng(seed), draws, 3, DBAR, fill=fill)
    q0 = np.tile(ref.q_d[0] + np.array(offset), (draws, 1))
    return nh.simulate(ref, q0, CP, BP, nh.Plant(WP, radius, BOX), dist)


def test_transform_round_trip():
    rng = np.random.default_rng(3)
    err = rng.normal(size=(3, 1000)) * [[2.0], [2.0], [3.0]]
    theta = rng.uniform(-10, 10, size=1000)
    c, s = np.cos(theta), np.sin(theta)
    aux = nh.to_auxiliary(*err, c, s)
    np.testing.assert_allclose(nh.from_auxiliary(*aux, c, s), err, atol=1e-12)


def test_open_loop_3_18_matches_finite_differences():
    """d/dt of (3-16) along (3-1), (3-6) equals (3-18) with f (3-21), chi (3-23)/(3-24)."""
    rng = np.random.default_rng(4)
    q, qd, v, vd, d = (rng.normal(size=(n, 50)) for n in (3, 3, 2, 2, 3))
    h = 1e-6

    def aux_at(step):
        qq = q + step * unicycle_rhs(q.T, v.T, d.T).T
        qqd = qd + step * unicycle_rhs(qd.T, vd.T).T
        return np.array(nh.to_auxiliary(*(qq - qqd), np.cos(qq[2]), np.sin(qq[2])))

    fd = (aux_at(h) - aux_at(-h)) / (2 * h)
    c, s = np.cos(q[2]), np.sin(q[2])
    err = q - qd
    w, z1, z2 = nh.to_auxiliary(*err, c, s)
    u1, u2 = nh.auxiliary_input(*v, *err, c, s, *vd)
    chi1, chi21, chi22 = nh.chi_terms(*d, c, s, w, z1, z2)
    w_dot = (u1 * z2 - u2 * z1) + nh.f_term(z1, z2, *vd) + chi1  # u^T J^T z = u1 z2 - u2 z1
    np.testing.assert_allclose(fd, [w_dot, u1 + chi21, u2 + chi22], rtol=1e-6, atol=1e-6)
    # the kappa bounds (3-48)/(3-49) dominate chi (3-50)
    zd = rng.normal(size=(2, 50))
    k1, k2 = nh.kappa(np.abs(w), np.hypot(*zd) + np.hypot(zd[0] - z1, zd[1] - z2),
                      np.abs(d[2]).max(), np.abs(d[0]).max() + np.abs(d[1]).max() + 1e-9)
    assert np.all(np.abs(chi1) <= k1) and np.all(np.hypot(chi21, chi22) <= k2)


def test_closed_loop_lyapunov_derivative():
    """Without disturbance, (3-30)...(3-42) give V' = -k1 w^2 - k2 ||z~||^2 (from (3-51))."""
    rng = np.random.default_rng(5)
    n = 40
    err, vd = rng.normal(size=(3, n)), rng.normal(size=(2, n))
    theta = rng.uniform(-3, 3, n)
    c, s = np.cos(theta), np.sin(theta)
    w, z1, z2 = nh.to_auxiliary(*err, c, s)
    delta, ddelta = nh.delta_profile(rng.uniform(0, 2, n), 0.2, 1.0, 0.05)
    ang = rng.uniform(0, 2 * np.pi, n)
    zd1, zd2 = delta * np.cos(ang), delta * np.sin(ang)
    k1, k2 = 1.3, 0.7
    v1, v2, dzd1, dzd2 = nh.dixon_control(w, z1, z2, err[0], err[1], c, s, zd1, zd2, delta, ddelta,
                                          k1, k2, *vd)
    u1, u2 = nh.auxiliary_input(v1, v2, *err, c, s, *vd)
    w_dot = (u1 * z2 - u2 * z1) + nh.f_term(z1, z2, *vd)
    zt1, zt2 = zd1 - z1, zd2 - z2
    v_dot = w * w_dot + zt1 * (dzd1 - u1) + zt2 * (dzd2 - u2)
    np.testing.assert_allclose(v_dot, -k1 * w ** 2 - k2 * (zt1 ** 2 + zt2 ** 2), rtol=1e-9, atol=1e-9)
    # (3-38) preserves ||z_d|| = delta_d: d/dt ||z_d||^2 = 2 delta delta'
    np.testing.assert_allclose(zd1 * dzd1 + zd2 * dzd2, delta * ddelta, rtol=1e-9, atol=1e-12)


def test_projection_is_identity_inside_and_caps_outward_motion():
    lo, hi = np.array([0.0]), np.array([1.0])
    tau = np.array([1.0, -1.0, 1.0, 1.0, -1.0])
    qh = np.array([0.5, 0.5, 1.05, 1.2, 1.05])
    out, p = nh.project(qh, tau, lo, hi, 0.1)
    np.testing.assert_allclose(out, [1.0, -1.0, 0.5, 0.0, -1.0])
    np.testing.assert_allclose(p, [0, 0, 0.5, 1.0, 0])
    # continuity across the box edge
    edge, _ = nh.project(np.array([1.0 - 1e-9, 1.0 + 1e-9]), np.ones(2), lo, hi, 0.1)
    assert abs(edge[0] - edge[1]) < 1e-6


@pytest.mark.parametrize("phi, continuous", [(True, True), (False, True), (True, False), (False, False)])
def test_one_draw_on_python_numbers_gets_the_batch_rates(phi, continuous):
    """The single-draw path of simulate (components as Python numbers) and the batched one
    (components as arrays) compute the same right-hand side, with the projection (3-11)
    acting (headings in the boundary layer above and below the box) and not acting."""
    rng = np.random.default_rng(5)
    x = rng.normal(size=(8, 6)) * 0.3
    x[5] = [0.3, -0.2, 4 * np.pi + 0.1, 4 * np.pi + 0.1, -2 * np.pi - 0.1, -2 * np.pi - 0.1]
    q_d, v_d, d = x[3:6].mean(axis=1) + 0.1, np.array([0.5, 0.2]), rng.normal(size=(3, 6)) * 0.01
    mode = nh.Mode.of(np.full(6, phi), CP, continuous)
    rates, v1, v2, p = nh.switched_rhs(x, q_d, v_d, d, mode, np.full(6, 0.7), CP, BOX)
    for n in range(6):
        one = nh.switched_rhs(x[:, n].tolist(), q_d.tolist(), v_d.tolist(), d[:, n].tolist(), mode.first(),
                              0.7, CP, BOX)
        np.testing.assert_allclose(np.array(one[0], float), np.array(rates)[:, n], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose([one[1], one[2], one[3]], [v1[n], v2[n], np.broadcast_to(p, 6)[n]],
                                   rtol=1e-12, atol=1e-15)
        assert np.ndim(one[1]) == 0 and BOX.holds(x[3:6, n].tolist()) == BOX.holds(x[3:6, n:n + 1]) == (n < 2)
    if not (phi and continuous):  # q^ follows the predictor: projected where it leaves the box
        assert np.all(np.broadcast_to(p, 6)[:2] == 0) and np.any(np.broadcast_to(p, 6)[2:] > 0)


def test_reference_solves_3_6_and_visits_every_region(ref):
    dq = np.diff(ref.q_d, axis=0) / ref.h
    mid = (ref.q_d[1:] + ref.q_d[:-1]) / 2
    vmid = (ref.v_d[1:] + ref.v_d[:-1]) / 2
    np.testing.assert_allclose(dq, unicycle_rhs(mid, vmid), atol=2e-3)
    np.testing.assert_allclose(ref.q_d[-1, :2], ref.q_d[0, :2], atol=2e-3)  # a closed tour
    inside, j = region_membership(ref.q_d[:, 0], ref.q_d[:, 1], WP, 0.8)
    assert inside[0] and set(j[inside]) == set(range(5))
    arrivals = np.count_nonzero(np.diff(inside.astype(int)) == 1)
    assert arrivals == 5
    assert np.abs(ref.v_d).max() <= 1.5 + 1e-12 and np.abs(ref.dv_d).max() < 5.0  # Assumption 3.5


def test_zd_norm_equals_delta_and_bounds_hold(ref):
    res = run(ref)
    assert res.stats["zd_norm_dev"].max() < 1e-4  # (3-41) to integration tolerance
    for name, worst in res.worst.items():
        assert 0 < worst.max() <= 1.0 + 1e-4, name
    # with k_1e^ = k_2e^, (3-65) is an equality: the (3-68) bound is attained
    assert res.worst["rhohat_3_68"][0] > 1 - 1e-4
    assert res.events["arrival"].sum() == 6  # t_0 plus 5 arrivals
    assert res.stats["proj_max"].max() == 0.0 and res.stats["outside_box_steps"].max() == 0


def test_zero_disturbance_makes_the_predictor_exact(ref):
    res = run(ref, fill=0.0)
    e_tilde = np.linalg.norm(res.trace["q"] - res.trace["q_hat"], axis=1)
    assert (~res.trace["phi"]).sum() > 100
    assert e_tilde.max() < 1e-12


def test_with_feedback_everywhere_error_enters_the_3_54_ball(ref):
    res = run(ref, radius=100.0, offset=(0.3, -0.2, 0.4))
    assert res.trace["phi"].all() and res.events["t"].size == 1
    e = np.linalg.norm(res.trace["q"] - ref.q_d[::2], axis=1)
    assert np.all(e <= res.trace["bound_e"])
    assert e[0] > 0.4
    tail = res.t > 20.0
    assert e[tail].max() < BP.ultimate_ball
    assert res.trace["bound_e"][-1] < 1.01 * BP.ultimate_ball


def test_batched_draws_match_one_by_one(ref):
    short = dataclasses.replace(ref, t=ref.t[:801], q_d=ref.q_d[:801], v_d=ref.v_d[:801], dv_d=ref.dv_d[:801])
    batch = run(short, draws=3, seed=7)
    dist = sinusoid_disturbance(np.random.default_rng(7), 3, 3, DBAR)
    for n in range(3):
        one = dataclasses.replace(dist, amplitude=dist.amplitude[n:n + 1], freq_hz=dist.freq_hz[n:n + 1],
                                  phase=dist.phase[n:n + 1], direction=dist.direction[n:n + 1])
        single = nh.simulate(short, short.q_d[:1] + np.array([[0.05, -0.05, 0.05]]), CP, BP,
                             nh.Plant(WP, 0.8, BOX), one)
        for name in nh.WORST_FIELDS:
            assert single.worst[name][0] == pytest.approx(batch.worst[name][n], rel=1e-9, abs=1e-12)


def test_projection_keeps_the_estimate_in_the_known_set(ref):
    """A heading cap below the tour's last legs makes (3-11)'s projection act while phi = u."""
    box = nh.ProjectionBox(lo=BOX.lo, hi=np.array([8.0, 5.0, 4.0]), layer=0.5)
    dist = sinusoid_disturbance(np.random.default_rng(0), 1, 3, DBAR)
    res = nh.simulate(ref, ref.q_d[:1] + 0.05, CP, BP, nh.Plant(WP, 0.8, box), dist)
    u = ~res.trace["phi"]
    assert res.stats["proj_max"][0] > 0
    assert res.trace["q_hat"][u, 2].max() <= 4.0 + 0.5 + 1e-9
    assert res.trace["q"][u, 2].max() > 4.1  # the true heading leaves the set (the audit flags it)
    assert res.stats["outside_box_steps"][0] > 0


def test_a_u_turn_in_the_tour_is_rejected():
    with pytest.raises(ValueError, match="U-turn"):
        tour_schedule(np.array([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0]])[[0, 1, 2, 1]], 0.5, 1.5)


@pytest.mark.parametrize("landmarks, order", [
    (WP, [0, 1, 2, 3, 4]),  # the paper layout: left turns and a straight pass (landmark 2)
    (np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [2.0, 1.5], [0.0, 4.0]]), [0, 1, 2, 3, 4]),  # a right turn
])
def test_the_tour_passes_each_landmark_at_the_offset_on_its_left(landmarks, order):
    ref = tour_reference(landmarks, order=order, pass_offset_m=0.5, speed=0.6, omega_peak=1.5,
                         alpha_peak=4.0, laps=1.0, h=0.005)
    xy, heading = ref.q_d[:, :2], ref.q_d[:, 2]
    # Assumption 3.5 with the stated peaks, also across the slight bend at the paper's landmark 2
    assert np.abs(ref.v_d[:, 1]).max() <= 1.5 + 1e-12 and np.abs(ref.dv_d[:, 1]).max() <= 4.0 + 1e-9
    for j in order:
        dist = np.hypot(*(landmarks[j] - xy).T)
        k = dist.argmin()
        assert dist[k] == pytest.approx(0.5, abs=1e-4)
        rel = landmarks[j] - xy[k]  # at the closest point the landmark is straight to the left
        assert np.cos(heading[k]) * rel[1] - np.sin(heading[k]) * rel[0] == pytest.approx(0.5, abs=1e-3)


def test_a_zero_pass_offset_keeps_the_landmarks_as_corners():
    np.testing.assert_array_equal(tour_waypoints(WP, [0, 2, 3], 0.0, 0.5, 1.5), WP[[0, 2, 3]])


@dataclasses.dataclass
class SampledTruth:
    """Measured pose = true pose (plus a fixed offset) every ``every`` steps, in the regions."""

    every: int = 5
    offset: tuple = (0.0, 0.0, 0.0)
    continuous: bool = False

    def __call__(self, m, q, q_hat, inside, region):
        y = q + np.array(self.offset)[:, None]
        return inside, nh.reset_map(q_hat, y, inside)


def test_sampled_feedback_resets_at_instants_and_the_bounds_start_from_the_measured_error(ref):
    dist = sinusoid_disturbance(np.random.default_rng(0), 2, 3, DBAR)
    q0 = np.tile(ref.q_d[0] + np.array([0.05, -0.05, 0.05]), (2, 1))
    exact = nh.simulate(ref, q0, CP, BP, nh.Plant(WP, 0.8, BOX), dist, record=[0, 1])
    sampled = nh.simulate(ref, q0, CP, BP, nh.Plant(WP, 0.8, BOX), dist, record=[0, 1],
                          feedback=SampledTruth(offset=(0.02, 0.0, 0.0)))
    assert exact.trace["q"].shape == (len(exact.t), 2, 3)
    et = np.linalg.norm(sampled.trace["q"] - sampled.trace["q_hat"], axis=2)
    phi = sampled.trace["phi"]
    instants = np.arange(len(sampled.t)) % 5 == 0
    assert np.allclose(et[instants & phi[:, 0], 0], 0.02)  # each correction leaves the measurement error
    assert et[~instants & phi[:, 0], 0].max() > 0.02  # the predictor drifts between instants
    ev = sampled.events
    dep = ~ev["arrival"]
    assert np.all(ev["etilde"][dep] > 0.019) and np.all(exact.events["etilde"] == 0)
    assert np.all(ev["step"] % 5 == 0)  # switches only at measurement instants
    for name in ("ehat_3_63", "etilde_3_76", "e_3_77"):  # rigorous with the measured e~(t_i^u)
        assert sampled.worst[name].max() <= 1 + 1e-4, name
    # (3-72) with e~(t_i^u) > 0 allows less time than the paper's (3-72)
    paper, ok = max_dwell(ev["rho_sq"][dep], BP)
    assert ok.all() and np.all(ev["bound"][dep] < paper)


def test_reset_map_keeps_the_estimate_heading_continuous():
    q_hat = np.array([[0.0, 1.0], [0.0, 1.0], [4 * np.pi + 0.1, -0.2]])
    y = np.array([[0.5, 2.0], [0.5, 2.0], [0.05, 3.0]])
    out = nh.reset_map(q_hat, y, np.array([True, False]))
    np.testing.assert_allclose(out[:, 0], [0.5, 0.5, 4 * np.pi + 0.05])
    np.testing.assert_array_equal(out[:, 1], q_hat[:, 1])


def test_the_filter_gates_implausible_measurements_and_shrinks_its_variance():
    fp = nh.FilterParams(r=np.array([0.01, 0.01, 0.02]) ** 2, dbar=DBAR, c=0.8, gate=3.0)
    q_hat = np.zeros((3, 3))
    var = np.full((3, 3), 0.01 ** 2)
    y = np.array([[0.01, 0.5, 0.01], [0.0, 0.0, 0.0], [0.01, 0.0, 2 * np.pi + 0.01]])  # draw 1: 0.5 m off
    out, var2, used = nh.filter_update(q_hat, var, y, np.array([True, True, True]), 0.1, fp)
    assert used.tolist() == [True, False, True]
    np.testing.assert_array_equal(out[:, 1], q_hat[:, 1])
    assert np.all(var2[:, [0, 2]] < var[:, [0, 2]]) and np.all(var2[:, 1] > var[:, 1])  # grown, not corrected
    np.testing.assert_allclose(out[2], [0.01 * var2[2, 0] / fp.r[2], 0.0, 0.01 * var2[2, 2] / fp.r[2]])
    np.testing.assert_allclose(out[:, 0], out[:, 2])  # a heading innovation is wrapped


def test_a_draw_leaving_the_arena_is_frozen_and_the_others_run_on(ref):
    """A feedback that teleports draw 1's estimate makes its controller throw it out of the walls."""

    @dataclasses.dataclass
    class Teleport(SampledTruth):
        def __call__(self, m, q, q_hat, inside, region):
            y = q.copy()
            y[:, 1] += [50.0, 50.0, 0.0]
            return inside, nh.reset_map(q_hat, y, inside)

    dist = sinusoid_disturbance(np.random.default_rng(0), 2, 3, DBAR)
    arena = np.array([[-3.0, -3.0], [9.0, 6.0]])
    q0 = np.tile(ref.q_d[0], (2, 1))
    plant = nh.Plant(WP, 0.8, BOX, arena=arena)
    lost = nh.simulate(ref, q0, CP, BP, plant, dist, record=[0, 1], feedback=Teleport())
    fine = nh.simulate(ref, q0[:1], CP, BP, plant, dist.take(slice(0, 1)), record=[0],
                       feedback=SampledTruth())
    assert lost.stats["lost_step"][0] == -1 and lost.stats["lost_step"][1] > 0
    q1 = lost.trace["q"][:, 1]
    assert np.isfinite(q1).all() and np.all((q1[:, :2] >= arena[0]) & (q1[:, :2] <= arena[1]))
    np.testing.assert_array_equal(q1[-1], q1[lost.stats["lost_step"][1]])  # frozen where it was
    np.testing.assert_allclose(lost.trace["q"][:, 0], fine.trace["q"][:, 0], rtol=1e-12, atol=1e-12)
