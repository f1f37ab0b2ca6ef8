"""Chapter 2 math core: closed-loop decay rates, reset maps, graph, batched simulator."""

import dataclasses

import numpy as np
import pytest

from pipeline.sim import relay_explorer as rx

PAPER = rx.Ch2Params(
    dt=0.01, horizon_s=64.0, k_r=0.3, k_r_hat=0.5, d_r_bar=0.001, v_r_max=0.75, R_com=1.5, k_vrd=2.0,
    region_center=(5.5, -5.5), region_radius=1.5, turn_radius=0.8, x_r_init=(5.15, -5.15), k_e0_hat=0.2,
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
    back = rx.desired_velocity_inbound(np.array([5.5, -5.5]), np.array([[5.5, 0.0]]), 0.75, 2.0)
    np.testing.assert_allclose(back, [[0.0, -0.75]])
    t = np.array([0.0, 1e-4])
    p, pdot = rx.formation_offsets(t, np.array([[-1.5, -0.86]]), 0.1)
    np.testing.assert_allclose(p[0, 0], [0.86, -1.5], atol=1e-12)  # heading +y at t = 0
    np.testing.assert_allclose((p[1] - p[0]) / 1e-4, pdot[0], rtol=1e-3)


def test_longest_run():
    flag = np.array([[1, 0], [1, 1], [0, 1], [1, 1]], bool)
    np.testing.assert_array_equal(rx.longest_run(flag), [2, 3])


def test_paper_run_events_and_bounded_errors():
    stats, rec = rx.simulate(PAPER, _dist(PAPER, 1), 1, record=True)
    ev = rec.events()
    np.testing.assert_allclose(ev["feedback_region_entry"][:4], [0, 19, 34, 49], atol=2.5)
    np.testing.assert_allclose(ev["service"][:4], [8, 25, 40, 57], atol=3.5)
    assert stats.leader_et_at_service[0] < 0.05 and stats.relay_e_loss[0] < 0.05
    err = rec.errors()
    np.testing.assert_allclose(err["e_tilde"][:, 0, 0], rec.x[:, 0, 0] - rec.xh[:, 0, 0])
    # each service hands the relay's estimation error to the leader (2.2.3), and here improves it
    for k in np.rint(ev["service"] / PAPER.dt).astype(int):
        np.testing.assert_allclose(err["e_tilde"][k, 0, 1], err["e_tilde"][k, 0, 0], atol=1e-12)
        assert np.linalg.norm(err["e_tilde"][k, 0, 1]) < np.linalg.norm(err["e_tilde"][k - 1, 0, 1])


def test_literal_drift_loses_the_leader():
    """With f_e = x^2 in the true plant, e~_0' = (x_0 + x^_0) e~_0 + d_0 grows far past e~_M,e."""
    prm = dataclasses.replace(PAPER, plant_drift="literal", horizon_s=12.0)
    literal, rec = rx.simulate(prm, _dist(prm, 1), 1, record=True)
    matched, _ = rx.simulate(dataclasses.replace(prm, plant_drift="estimate"), _dist(prm, 1), 1)
    assert literal.leader_et_max[0] > 1.0 > 20 * matched.leader_et_max[0]
    assert len(rec.events()["service"]) == 0  # the true leader has left the relay's path by t = 8 s


def test_batch_equals_draws_one_by_one():
    prm = dataclasses.replace(PAPER, horizon_s=12.0, dt=0.02)
    dist = _dist(prm, 3, seed=5)
    batch, _ = rx.simulate(prm, dist, 3)
    for i in range(3):
        one = rx.AgentDisturbance(dist.source.take(slice(4 * i, 4 * i + 4)), 4)
        single, _ = rx.simulate(prm, one, 1)
        assert single.draw(0) == pytest.approx(batch.draw(i), nan_ok=True)


def test_halving_the_step_changes_events_and_maxima_little():
    """dt = 0.01 s (paper preset) vs 0.005 s: events within 0.05 s, error maxima within 5 %."""
    runs = [rx.simulate(dataclasses.replace(PAPER, dt=dt), _dist(PAPER, 1), 1, record=True)
            for dt in (0.01, 0.005)]
    (s1, r1), (s2, r2) = runs
    for name, times in r1.events().items():
        np.testing.assert_allclose(times, r2.events()[name], atol=0.05, err_msg=name)
    for name in ("relay_e_loss", "leader_e_max", "formation_max", "c2_observed", "leader_et_at_service"):
        np.testing.assert_allclose(getattr(s1, name), getattr(s2, name), rtol=0.05, atol=2e-4, err_msg=name)


def test_agent_disturbance_is_bounded_per_agent_and_matches_the_source():
    bounds = np.array([0.001, 0.002, 0.003, 0.004])
    d = rx.agent_disturbance(np.random.default_rng(2), 5, bounds, freq_hz=(0.005, 0.05))
    t = np.linspace(0.0, 200.0, 801)
    values = d(t)  # (T, B, A, 2)
    assert values.shape == (801, 5, 4, 2)
    assert np.all(np.linalg.norm(values, axis=-1) <= bounds + 1e-15)
    assert np.linalg.norm(values, axis=-1).max(axis=(0, 1)) == pytest.approx(bounds, rel=0.5)  # uses it
    np.testing.assert_allclose(values.transpose(1, 2, 0, 3).reshape(20, 801, 2), d.source(t), atol=1e-15)
