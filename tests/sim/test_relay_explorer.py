"""Chapter 2 math core: closed-loop decay rates, reset maps, graph, batched simulator."""

import dataclasses

import numpy as np
import pytest

from pipeline.sim import relay_explorer as rx

PAPER = rx.Ch2Params(
    dt=0.01, horizon_s=64.0, k_r=0.3, k_r_hat=0.5, d_r_bar=0.001, v_r_max=0.75, R_com=1.5, k_vrd=2.0,
    region_center=(5.5, -5.5), region_radius=1.5, turn_radius=0.8, x_r_init=(5.3, -5.3), k_e0_hat=0.2,
    a=1.0, omega=0.1, d_0_bar=0.002, plant_drift="estimate", k_ef_hat=0.4,
    p_body=((-1.5, -0.86), (-1.5, 0.86)), adjacency=((0.0, 1.0), (1.0, 0.0)), d_f_bar=0.002,
    follower_reset=True, guub_rates=(0.8, 0.2))


def _dist(prm, draws, seed=0):  # as conf/relay_explorer/paper.yaml
    return rx.agent_disturbance(np.random.default_rng(seed), draws, prm.disturbance_bounds,
                                freq_hz=(0.005, 0.05))


def test_relay_feedback_loop_decays_at_k_r_despite_the_disturbance():
    """Theorem 2.1: ||e_r(t)|| <= ||e_r(0)|| exp(-k_r t) (the sgn term dominates d_r)."""
    k_r, d_bar, dt = 0.3, 0.05, 1e-3
    d = rx.agent_disturbance(np.random.default_rng(3), 1, np.array([d_bar]))
    t = np.arange(0, 10, dt)
    xrd = np.stack([np.sin(t), 0.5 * t], -1)
    xrd_dot = np.stack([np.cos(t), 0.5 * np.ones_like(t)], -1)
    x = np.array([[1.0, -2.0]])
    e0 = np.linalg.norm(x - xrd[0])
    worst = 0.0
    for k in range(len(t) - 1):
        v = rx.relay_control_feedback(x - xrd[k], xrd_dot[k], k_r, d_bar)
        x = x + dt * (v + d(t[k])[0, :, 0])
        bound = e0 * np.exp(-k_r * t[k + 1]) + 2 * d_bar * dt  # one step of sgn chatter
        worst = max(worst, np.linalg.norm(x - xrd[k + 1]) - bound)
    assert worst <= 0.0
    # without the sgn term the same disturbance pushes the error above the pure decay
    assert np.linalg.norm(x - xrd[-1]) < 1e-2


@pytest.mark.parametrize("k_hat", [0.2, 0.5])
def test_estimate_loops_decay_exponentially(k_hat):
    """Theorems 2.2 and 2.4: (2-16) and (2-18) give ||e^(t)|| <= ||e^(0)|| exp(-k t)."""
    dt, n = 0.01, 2000
    t = np.arange(n + 1) * dt
    a, omega = 1.0, 0.1
    x0d, x0d_dot = rx.leader_desired(t, a, omega)
    xh0 = np.array([[0.3, 0.4]])  # leader observer (2-11) with controller (2-17)
    xrd, xrd_dot = np.array([5.0, -5.0]) + np.outer(t, [-0.5, 0.5]), np.array([-0.5, 0.5])
    xhr = np.array([[2.0, -1.0]])  # relay observer (2-6) with (2-14) on a straight leg (2-57)
    e0_l, e0_r = np.linalg.norm(xh0 - x0d[0]), np.linalg.norm(xhr - xrd[0])
    for k in range(n):
        v0 = rx.leader_control(xh0, x0d[k], x0d_dot[k], k_hat)
        xh0 = xh0 + dt * (rx.drift_square(xh0) + v0)
        xhr = xhr + dt * rx.relay_control_estimate(xhr - xrd[k], xrd_dot, k_hat)
    # Euler's truncation of the curved x_0d adds a floor a w^2 dt / (2 k)
    floor = a * omega ** 2 * dt / (2 * k_hat)
    assert np.linalg.norm(xh0 - x0d[-1]) <= e0_l * np.exp(-k_hat * t[-1]) + floor
    assert np.linalg.norm(xh0 - x0d[-1]) > floor / 10  # the floor is real, the check not vacuous
    # on a straight leg Euler is exact: rate -log(1 - k dt)/dt >= k
    assert np.linalg.norm(xhr - xrd[-1]) == pytest.approx(e0_r * (1 - k_hat * dt) ** n, rel=1e-9)
    assert (1 - k_hat * dt) ** n <= np.exp(-k_hat * t[-1])


def test_reset_maps():
    xr, xhr = np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([[1.1, 2.1], [3.3, 4.4]])
    np.testing.assert_array_equal(rx.reset_relay(xr, xhr, np.array([True, False])), [[1, 2], [3.3, 4.4]])
    x0 = np.array([[0.5, 0.5], [0.0, 1.0]])
    xh0 = np.array([[9.0, 9.0], [9.0, 9.0]])
    new = rx.reset_leader(xhr, x0 - xr, xh0, np.array([True, False]))
    # after a service the leader inherits the relay's estimation error: e~_0 = e~_r
    np.testing.assert_allclose(x0[0] - new[0], xr[0] - xhr[0])
    np.testing.assert_array_equal(new[1], xh0[1])
    xf = np.array([[[0.0, 0.0], [1.0, 0.0]]] * 2)
    xhf = rx.reset_followers(new, xf - x0[:, None], np.zeros_like(xf), np.array([True, False]))
    np.testing.assert_allclose(xf[0] - xhf[0], np.tile(x0[0] - new[0], (2, 1)))
    np.testing.assert_array_equal(xhf[1], 0.0)


def test_graph_laplacian():
    L = rx.laplacian([[0, 1], [1, 0]])
    np.testing.assert_array_equal(L, [[1, -1], [-1, 1]])
    path = rx.laplacian([[0, 2, 0], [2, 0, 1], [0, 1, 0]])
    np.testing.assert_array_equal(path, [[2, -2, 0], [-2, 3, -1], [0, -1, 1]])
    np.testing.assert_allclose(path @ np.ones(3), 0.0)
    with pytest.raises(ValueError):
        rx.laplacian([[0, 1], [0, 0]])


def test_follower_control_matches_2_19_term_by_term():
    rng = np.random.default_rng(0)
    xhf, xh0, p = rng.normal(size=(1, 2, 2)), rng.normal(size=(1, 2)), rng.normal(size=(2, 2))
    k = 0.4
    v = rx.follower_control(xhf, xh0, p, rx.laplacian([[0, 1], [1, 0]]), k)
    for i, j in ((0, 1), (1, 0)):
        hand = k * (xhf[0, j] - xhf[0, i] - p[j] + p[i]) + k * (p[i] + xh0[0] - xhf[0, i])
        np.testing.assert_allclose(v[0, i], hand)


def test_desired_velocities_and_formation_offsets():
    xh0, xrd = np.array([[1.0, 0.0]]), np.array([[4.0, 0.0]])
    out = rx.desired_velocity_outbound(xh0, xrd, 0.75, 2.0)
    # u = x0 + k (x0 - x_rd) = (1 - 6, 0): towards the leader here, at v_max
    np.testing.assert_allclose(out, [[-0.75, 0.0]])
    # in general (2-56) heads for the aim point (1 + 1/k) x^_0, not for the leader
    xh0, xrd = np.array([[0.6, 0.8], [1.0, 0.0]]), np.array([[5.0, -5.0], [0.0, 3.0]])
    k = np.array([[2.0], [0.5]])
    aim = rx.outbound_aim_point(xh0, k)
    np.testing.assert_allclose(np.linalg.norm(aim - xh0, axis=-1), np.linalg.norm(xh0, axis=-1) / k[:, 0])
    towards = (aim - xrd) / np.linalg.norm(aim - xrd, axis=-1, keepdims=True)
    np.testing.assert_allclose(rx.desired_velocity_outbound(xh0, xrd, 0.75, k), 0.75 * towards)
    back = rx.desired_velocity_inbound(np.array([5.5, -5.5]), np.array([[5.5, 0.0]]), 0.75, 2.0)
    np.testing.assert_allclose(back, [[0.0, -0.75]])
    t = np.array([0.0, 1e-4])
    p, pdot = rx.formation_offsets(t, np.array([[-1.5, -0.86]]), 0.1)
    np.testing.assert_allclose(p[0, 0], [0.86, -1.5], atol=1e-12)  # heading +y at t = 0
    np.testing.assert_allclose((p[1] - p[0]) / 1e-4, pdot[0], rtol=1e-3)


def test_longest_run():
    flag = np.array([[1, 0], [1, 1], [0, 1], [1, 1]], bool)
    np.testing.assert_array_equal(rx.longest_run(flag), [2, 3])


def test_paper_run_events_and_bounded_errors_over_disturbance_draws():
    """Figure 2-3's event pattern and the error levels hold for every one of 12 disturbance
    draws; a service hands the relay's error to the leader in every draw (2.2.3), and improves
    the leader's estimate in most services (not all: a statistic, not a per-seed fact)."""
    B = 12
    run = rx.simulate(PAPER, _dist(PAPER, B, seed=11), B, record=True)
    rec, err = run.record, run.record.errors()
    ratios = []
    for b in range(B):
        ev = rec.events(b)
        np.testing.assert_allclose(ev["feedback_region_entry"][:4], [0, 19, 34, 49], atol=2.5)
        np.testing.assert_allclose(ev["service"][:4], [8, 25, 40, 57], atol=3.5)
        assert len(ev["service"]) == 4
        for k in np.rint(ev["service"] / PAPER.dt).astype(int):
            np.testing.assert_allclose(err["e_tilde"][k, b, 1], err["e_tilde"][k, b, 0], atol=1e-12)
            after, before = (np.linalg.norm(err["e_tilde"][j, b, 1]) for j in (k, k - 1))
            ratios.append(after / before)
    assert np.all(run.stats.leader_et_at_service < 0.05) and np.all(run.stats.relay_e_loss < 0.05)
    np.testing.assert_allclose(err["e_tilde"][:, :, 0], rec.x[:, :, 0] - rec.xh[:, :, 0])
    ratios = np.array(ratios)
    assert (ratios < 1).mean() >= 0.8 and np.median(ratios) < 0.5


def test_literal_drift_loses_the_leader():
    """With f_e = x^2 in the true plant, e~_0' = (x_0 + x^_0) e~_0 + d_0 grows far past e~_M,e
    (every draw of 4)."""
    prm = dataclasses.replace(PAPER, plant_drift="literal", horizon_s=12.0)
    literal = rx.simulate(prm, _dist(prm, 4, seed=3), 4)
    matched = rx.simulate(dataclasses.replace(prm, plant_drift="estimate"), _dist(prm, 4, seed=3), 4)
    assert np.all(literal.stats.leader_et_max > 1.0) and np.all(matched.stats.leader_et_max < 0.05)
    assert not literal.switching.phi_e.any()  # the true leader has left the relay's path by t = 8 s


def test_batch_equals_draws_one_by_one():
    prm = dataclasses.replace(PAPER, horizon_s=12.0, dt=0.02)
    dist = _dist(prm, 3, seed=5)
    batch = rx.simulate(prm, dist, 3).stats
    for i in range(3):
        one = rx.AgentDisturbance(dist.source.take(slice(4 * i, 4 * i + 4)), 4)
        assert rx.simulate(prm, one, 1).stats.draw(0) == pytest.approx(batch.draw(i), nan_ok=True)


def test_per_draw_design_values_equal_separate_runs():
    """k_vrd, turn_radius and x_r_init given per draw (the sensitivity and calibration batches)
    give the runs of each value on its own, under a shared disturbance."""
    prm = dataclasses.replace(PAPER, horizon_s=30.0, dt=0.02)
    designs = [(2.0, 0.8, (5.3, -5.3)), (1.0, 0.8, (5.3, -5.3)), (3.0, 0.6, (5.0, -5.0))]
    one = _dist(prm, 1, seed=2)
    shared = rx.AgentDisturbance(one.source.take(np.tile(np.arange(4), 3)), 4)
    batch = rx.simulate(dataclasses.replace(prm, k_vrd=np.array([d[0] for d in designs]),
                                            turn_radius=np.array([d[1] for d in designs]),
                                            x_r_init=np.array([d[2] for d in designs])), shared, 3)
    for i, (k, r, x) in enumerate(designs):
        alone = rx.simulate(dataclasses.replace(prm, k_vrd=k, turn_radius=r, x_r_init=x), one, 1)
        assert alone.stats.draw(0) == pytest.approx(batch.stats.draw(i), nan_ok=True)
        for name, times in alone.switching.events(0).items():
            np.testing.assert_array_equal(times, batch.switching.events(i)[name], err_msg=name)


def test_rising_edges_match_the_per_draw_events():
    t = np.arange(6) * 0.5
    phi = np.array([[1, 0], [0, 0], [1, 1], [1, 0], [0, 1], [1, 1]], bool)
    sw = rx.Switching(t, phi, ~phi)
    edges = sw.rising_edges()
    for name in ("feedback_region_entry", "service"):
        draw, times = edges[name]
        for b in range(2):
            np.testing.assert_array_equal(times[draw == b], sw.events(b)[name])
    np.testing.assert_array_equal(edges["feedback_region_entry"][1][edges["feedback_region_entry"][0] == 0],
                                  [0.0, 1.0, 2.5])


def test_event_time_mae_pairs_in_order_and_charges_missing_events():
    paper = {"feedback_region_entry": [0.0, 19.0], "service": [8.0, 25.0]}
    ours = {"feedback_region_entry": [0.0, 18.0, 40.0], "service": [9.0]}
    # |0-0|, |18-19|, |9-8|, and the missing second service costs T - 25 = 39
    assert rx.event_time_mae(ours, paper, horizon_s=64.0) == pytest.approx((0 + 1 + 1 + 39) / 4)
    assert rx.event_time_mae(paper, paper, horizon_s=64.0) == 0.0


def test_small_k_vrd_or_turn_radius_and_the_relay_never_returns():
    """The calibration's failure modes: the relay services the leader once, never comes within
    turn_radius, settles on the (2-56) aim point (1 + 1/k_vrd) x^_0 and never turns back."""
    k_vrd, turn = np.array([1.0, 2.0]), np.array([0.8, 0.4])  # each one step below the calibrated value
    prm = dataclasses.replace(PAPER, horizon_s=40.0, k_vrd=k_vrd, turn_radius=turn)
    one = _dist(prm, 1)
    rec = rx.simulate(prm, rx.AgentDisturbance(one.source.take(np.tile(np.arange(4), 2)), 4), 2,
                      record=True).record
    for b in range(2):
        ev = rec.events(b)
        assert len(ev["feedback_region_entry"]) == 1 and len(ev["service"]) == 1, b
        assert rec.outbound[-1, b]
        aim = rx.outbound_aim_point(rec.xh[-1, b, 1], k_vrd[b])
        assert np.linalg.norm(rec.x[-1, b, 0] - aim) < 0.05, b


def test_halving_the_step_changes_events_and_maxima_little():
    """dt = 0.01 s (paper preset) vs 0.005 s: events within 0.05 s, error maxima within 5 %
    (each of 3 disturbance draws)."""
    coarse, fine = (rx.simulate(dataclasses.replace(PAPER, dt=dt), _dist(PAPER, 3, seed=4), 3)
                    for dt in (0.01, 0.005))
    for b in range(3):
        for name, times in coarse.switching.events(b).items():
            np.testing.assert_allclose(times, fine.switching.events(b)[name], atol=0.05, err_msg=name)
    for name in ("relay_e_loss", "leader_e_max", "formation_max", "c2_observed", "leader_et_at_service"):
        np.testing.assert_allclose(getattr(coarse.stats, name), getattr(fine.stats, name), rtol=0.05,
                                   atol=2e-4, err_msg=name)


def test_agent_disturbance_is_bounded_per_agent_and_matches_the_source():
    bounds = np.array([0.001, 0.002, 0.003, 0.004])
    d = rx.agent_disturbance(np.random.default_rng(2), 5, bounds, freq_hz=(0.005, 0.05))
    t = np.linspace(0.0, 200.0, 801)
    values = d(t)  # (T, B, A, 2)
    assert values.shape == (801, 5, 4, 2)
    assert np.all(np.linalg.norm(values, axis=-1) <= bounds + 1e-15)
    assert np.linalg.norm(values, axis=-1).max(axis=(0, 1)) == pytest.approx(bounds, rel=0.5)  # uses it
    np.testing.assert_allclose(values.transpose(1, 2, 0, 3).reshape(20, 801, 2), d.source(t), atol=1e-15)
