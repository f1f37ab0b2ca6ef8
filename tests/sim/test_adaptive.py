"""Chapter 4 closed loop: (4-8)-(4-10) on hand-made inputs, exact tracking, latency, step."""

import numpy as np
import pytest

from models.drift import Scaling, features, init_net, output_weights, predict
from pipeline.sim import adaptive as sim
from pipeline.sim.vdp import THETA, drift

ACTS = ["tansig", "logsig", "tansig", "linear"]


def make_net(seed=0, y_span=400.0):
    return init_net(
        np.random.default_rng(seed),
        2,
        [10, 5, 8, 2],
        ACTS,
        Scaling(np.full(2, -8.0), np.full(2, 8.0)),
        Scaling(np.full(2, -y_span), np.full(2, y_span)),
    )


def test_control_law_4_8():
    e, xd_dot, f_hat, th = (
        np.array([0.2, -0.1]),
        np.array([1.0, 2.0]),
        np.array([3.0, -4.0]),
        np.array([2.0, 4.0]),
    )
    u = sim.control(e, xd_dot, f_hat, th, k=75.0, k_s=0.05)
    expect = np.array([(-75 * 0.2 - 0.05 + 1.0 - 3.0) / 2.0, (75 * 0.1 + 0.05 + 2.0 + 4.0) / 4.0])
    assert np.allclose(u, expect)


def test_adaptation_laws_4_9_4_10():
    sigma, e = np.array([1.0, -2.0, 0.5]), np.array([0.5, -1.0])
    assert np.allclose(sim.weight_rate(500.0, sigma, e), 500.0 * np.outer(sigma, e))
    u, gth = np.array([3.0, -2.0]), np.array([0.1, 0.05])
    assert np.allclose(sim.theta_rate(gth, u, e), np.diag(gth) @ np.diag(u).T @ e)


def test_stacked_features_equal_model_features():
    nets = [make_net(s) for s in range(3)]
    x = np.array([[1.0, -2.0], [4.0, 0.5], [-7.0, 3.0]])
    stacked = sim.StackedNets(nets)
    expect = np.stack([features(n, x[i : i + 1])[0] for i, n in enumerate(nets)])
    assert np.allclose(stacked.features(x), expect)
    stacked.replace(0, nets[2])
    assert np.allclose(stacked.features(x)[0], features(nets[2], x[:1])[0])


def run(
    nets,
    plant,
    theta_hat0,
    horizon=3.0,
    dt=0.002,
    sps=5,
    gains=None,
    period_rows=10**9,
    count=0,
    retrain=None,
    latency=None,
):
    batch = len(nets)
    gains = gains or sim.Gains(75.0, 0.05, 500.0, np.array([0.1, 0.05]), 0.1)
    steps = int(round(horizon / (dt * sps))) * sps
    xd, xd_dot = sim.desired(np.arange(steps + 1) * dt, 5.0, 1.0)
    state = sim.LoopState(
        np.tile([-5.0, 8.0], (batch, 1)),
        np.stack([output_weights(n) for n in nets]),
        np.tile(theta_hat0, (batch, 1)),
    )
    return sim.closed_loop(
        nets,
        state,
        plant,
        THETA,
        gains,
        xd,
        xd_dot,
        dt,
        sps,
        period_rows,
        count,
        retrain or (lambda *a: None),
        latency or (lambda i, w: 0.0),
    )


def test_true_drift_as_features_and_exact_g_track_to_zero():
    """If f is exactly W^T sigma of the network and g_hat = g, (4-11) is e' = -k e - k_s sgn(e)."""
    net = make_net(1)

    def plant(x, out):
        out[:] = predict(net, x)
        return out

    frozen = sim.Gains(75.0, 0.05, 0.0, np.array([0.0, 0.0]), 0.1)
    log, _ = run([net], plant, THETA.copy(), horizon=2.0, gains=frozen)
    late = log.t > 0.5
    assert np.abs(log.e[late]).max() < 1e-4  # only the k_s sgn(e) chatter of O(k_s dt) is left
    assert np.abs(log.e[0]).max() > 5.0
    # with the paper's adaptation on, the transient perturbs W_hat; tracking stays close
    log, _ = run([net], plant, THETA.copy(), horizon=2.0)
    assert np.abs(log.e[late]).max() < 1e-2


def test_latency_paper_swaps_at_paper_times():
    nets = [make_net(0), make_net(1)]
    new = make_net(7)
    calls = []

    def retrain(case, iteration, net, x, f):
        calls.append((case, iteration, x.shape[0]))
        return new, {"wall_s": 0.123}

    durations = [12.4, 5.9]
    log, done = run(
        nets,
        lambda x, out: drift(x, 10.0, out),
        np.array([6.0, 6.0]),
        horizon=80.0,
        dt=0.005,
        sps=2,
        period_rows=2500,
        count=2,
        retrain=retrain,
        latency=lambda i, w: durations[i - 1],
    )
    times = [(r.case, r.iteration, round(r.start_row * 0.01, 6), round(r.deploy_row * 0.01, 6)) for r in done]
    assert sorted(times) == [(0, 1, 25.0, 37.4), (0, 2, 62.4, 68.3), (1, 1, 25.0, 37.4), (1, 2, 62.4, 68.3)]
    assert sorted(calls) == [(0, 1, 2499), (0, 2, 6239), (1, 1, 2499), (1, 2, 6239)]
    row = done[0].deploy_row  # the swap: at deployment W_hat is the new network's output layer
    assert np.allclose(log.w_hat[row, 0], output_weights(new))
    assert not np.allclose(log.w_hat[row - 1, 0], output_weights(new))


def test_latency_measured_rounds_wall_time_up_to_the_sample_grid():
    net = make_net(0)
    log, done = run(
        [net],
        lambda x, out: drift(x, 10.0, out),
        np.array([6.0, 6.0]),
        horizon=2.0,
        dt=0.005,
        sps=2,
        period_rows=50,
        count=1,
        retrain=lambda *a: (net, {"wall_s": 0.123}),
        latency=lambda i, w: w,
    )
    assert [(r.start_row, r.deploy_row) for r in done] == [(50, 63)]


def test_measured_drift_is_close_to_f_when_theta_hat_is_exact():
    net = make_net(2)
    log, _ = run(
        [net],
        lambda x, out: drift(x, 10.0, out),
        THETA.copy(),
        horizon=2.0,
        gains=sim.Gains(75.0, 0.05, 500.0, np.array([0.0, 0.0]), 0.1),
    )
    rows = log.t.size
    meas = log.measured_drift(rows, 0, THETA)
    true = drift(log.x[:rows, 0], 10.0)
    late = log.t > 0.2
    assert np.abs(meas[late] - true[late]).max() < 0.02 * np.abs(true[late]).max()


def test_theta_projection_keeps_g_hat_invertible():
    net = make_net(3)
    gains = sim.Gains(75.0, 0.05, 500.0, np.array([50.0, 50.0]), 0.5)
    log, _ = run([net], lambda x, out: drift(x, 10.0, out), np.array([0.6, 0.6]), horizon=1.0, gains=gains)
    assert log.theta_hat.min() >= 0.5
    assert log.projected[0] > 0


@pytest.mark.parametrize("case_seed", [4])
def test_step_convergence(case_seed):
    """RMSE of e over 3 s (no retraining) converges as dt halves (first order or better)."""
    net = make_net(case_seed)
    rmse = []
    for dt in (0.004, 0.002, 0.001):
        log, _ = run(
            [net],
            lambda x, out: drift(x, 10.0, out),
            np.array([6.0, 6.0]),
            horizon=3.0,
            dt=dt,
            sps=int(round(0.02 / dt)),
        )
        rmse.append(np.sqrt(log.e2_mean[:, 0].sum(axis=1).mean()))
    d1, d2 = abs(rmse[0] - rmse[1]), abs(rmse[1] - rmse[2])
    assert d2 < 0.7 * d1 and d2 < 0.01 * rmse[2]


def test_steady_rows_drop_fast_transients():
    log = sim.Log.empty(6, 1, 2, 3)
    log.t[:] = np.arange(6) * 0.01
    log.e[:, 0, 0] = [5.0, 1.0, 0.5, 0.5, 0.51, 0.52]  # |de/dt| = 400, 50, 0, 1, 1 per second
    assert log.steady(6, 0, np.inf, 5.0).tolist() == [2, 3, 4]
    assert log.steady(6, 0, np.inf, np.inf).tolist() == [0, 1, 2, 3, 4]
    assert log.steady(6, 0, 0.505, np.inf).tolist() == [2, 3]
