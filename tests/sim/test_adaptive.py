"""Chapter 4 closed loop: (4-8)-(4-10) as the loop calls them, exact tracking, the
retraining schedule (latency, W_hat at deployment, the guard), measured targets, step."""

import numpy as np
import pytest

from models.drift import Scaling, estimate_jacobian, features, init_net, output_weights, predict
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


def plant(x, out):
    return drift(x, 10.0, out)


def test_control_law_4_8():
    e, xd_dot, f_hat, th = (
        np.array([0.2, -0.1]),
        np.array([1.0, 2.0]),
        np.array([3.0, -4.0]),
        np.array([2.0, 4.0]),
    )
    expect = np.array([(-75 * 0.2 - 0.05 + 1.0 - 3.0) / 2.0, (75 * 0.1 + 0.05 + 2.0 + 4.0) / 4.0])
    assert np.allclose(sim.control(e, xd_dot, f_hat, th, k=75.0, k_s=0.05), expect)
    out = np.empty(2)
    assert sim.control(e, xd_dot, f_hat, th, 75.0, 0.05, out=out) is out and np.allclose(out, expect)


def test_adaptation_laws_4_9_4_10():
    sigma, e = np.array([1.0, -2.0, 0.5]), np.array([0.5, -1.0])
    assert np.allclose(sim.weight_rate(500.0, sigma, e), 500.0 * np.outer(sigma, e))
    batch = sim.weight_rate(2.0, np.stack([sigma, -sigma]), np.stack([e, e]))
    assert batch.shape == (2, 3, 2) and np.allclose(batch[1], -2.0 * np.outer(sigma, e))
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
    nets, theta_hat0, horizon=3.0, dt=0.002, sps=5, gains=None, policy=None, retrain=None, drift_fn=plant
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
        drift_fn,
        THETA,
        gains,
        xd,
        xd_dot,
        dt,
        sps,
        policy or sim.Policy(period_rows=10**9, count=0),
        retrain or (lambda reqs: []),
    )


def fixed(net, info=None):
    """A retrain callback answering every request with ``net``; records the requests."""
    calls = []

    def retrain(requests):
        calls.extend(requests)
        return [lambda: (net, dict(info or {"wall_s": 0.123})) for _ in requests]

    return retrain, calls


def test_loop_calls_the_tested_laws(monkeypatch):
    """run_segment's step is control (4-8), weight_rate (4-9) and theta_rate (4-10) themselves:
    replacing each changes the loop (no inlined copy)."""
    counts = {"control": 0, "weight_rate": 0, "theta_rate": 0}
    for name in counts:
        original = getattr(sim, name)

        def spy(*a, _name=name, _f=original, **kw):
            counts[_name] += 1
            return _f(*a, **kw)

        monkeypatch.setattr(sim, name, spy)
    log, _, _ = run([make_net(0)], np.array([6.0, 6.0]), horizon=0.1, dt=0.002, sps=5)
    steps = 50
    assert counts == {"control": steps, "weight_rate": steps, "theta_rate": 2 * steps}
    monkeypatch.setattr(sim, "weight_rate", lambda g, s, e, out: np.multiply(out, 0.0, out=out))
    frozen, _, _ = run([make_net(0)], np.array([6.0, 6.0]), horizon=0.1, dt=0.002, sps=5)
    assert np.array_equal(frozen.w_hat[-1], frozen.w_hat[0]) and not np.array_equal(
        log.w_hat[-1], log.w_hat[0]
    )


def test_true_drift_as_features_and_exact_g_track_to_zero():
    """If f is exactly W^T sigma of the network and g_hat = g, (4-11) is e' = -k e - k_s sgn(e)."""
    net = make_net(1)

    def teacher(x, out):
        out[:] = predict(net, x)
        return out

    frozen = sim.Gains(75.0, 0.05, 0.0, np.array([0.0, 0.0]), 0.1)
    log, _, _ = run([net], THETA.copy(), horizon=2.0, gains=frozen, drift_fn=teacher)
    late = log.t > 0.5
    assert np.abs(log.e[late]).max() < 1e-4  # only the k_s sgn(e) chatter of O(k_s dt) is left
    assert np.abs(log.e[0]).max() > 5.0
    # with the paper's adaptation on, the transient perturbs W_hat; tracking stays close
    log, _, _ = run([net], THETA.copy(), horizon=2.0, drift_fn=teacher)
    assert np.abs(log.e[late]).max() < 1e-2


@pytest.mark.parametrize("mode", ["reset", "keep", "model"])
def test_latency_paper_swaps_at_paper_times(mode):
    """The paper's schedule at a tenth of its time scale: 25 -> 37.4 s and 62.4 -> 68.3 s
    become 2.5 -> 3.74 s and 6.24 -> 6.83 s (a 250-row period, lags of 124 and 59 rows)."""
    nets = [make_net(0), make_net(1)]
    new = make_net(7)
    retrain, calls = fixed(new)
    policy = sim.Policy(period_rows=250, count=2, lag_rows=(124, 59), w_hat=mode)
    log, done, final = run(
        nets, np.array([6.0, 6.0]), horizon=8.0, dt=0.005, sps=2, policy=policy, retrain=retrain
    )
    times = [(r.run, r.iteration, round(r.start_row * 0.01, 6), round(r.deploy_row * 0.01, 6)) for r in done]
    assert sorted(times) == [(0, 1, 2.5, 3.74), (0, 2, 6.24, 6.83), (1, 1, 2.5, 3.74), (1, 2, 6.24, 6.83)]
    samples = sorted((c.run, c.iteration, c.x.shape[0]) for c in calls)
    assert samples == [(0, 1, 249), (0, 2, 623), (1, 1, 249), (1, 2, 623)]  # every row so far but the last
    assert all(r.deployed for r in done) and final == [new, new]
    first = next(r for r in done if r.run == 0 and r.iteration == 1)
    row, start = first.deploy_row, first.start_row
    req = next(c for c in calls if c.run == 0 and c.iteration == 1)
    assert np.array_equal(req.theta_hat, log.theta_hat[start, 0])  # the targets' theta_hat
    if mode == "keep":  # W_hat is continuous: one sample interval of (4-9) apart
        step = np.abs(log.w_hat[row, 0] - log.w_hat[row - 1, 0]).max()
        assert step < 0.05 * np.abs(log.w_hat[row - 1, 0]).max()
    else:  # W_hat becomes the new network's output layer
        assert np.allclose(log.w_hat[row, 0], output_weights(new))
    assert not np.allclose(log.w_hat[row - 1, 0], output_weights(new))
    # theta_hat moved while the network trained; only `model` sets it back to the targets' one
    th_step = np.abs(log.theta_hat[row, 0] - req.theta_hat).max()
    moved = np.abs(log.theta_hat[row - 1, 0] - req.theta_hat).max()
    assert moved > 1e-3
    assert (th_step < 1e-3 * moved) == (mode == "model")


def test_collection_data_leave_out_the_rows_measured_during_an_earlier_retraining():
    """The paper's second retraining uses "the first 25 seconds and the second 25 seconds":
    at a tenth of the scale, rows 0-249 and 374-622 (the last row has no rate yet)."""
    retrain, calls = fixed(make_net(7))
    policy = sim.Policy(period_rows=250, count=2, lag_rows=(124, 59), data="collection")
    run([make_net(0)], np.array([6.0, 6.0]), horizon=7.0, dt=0.005, sps=2, policy=policy, retrain=retrain)
    assert [c.x.shape[0] for c in calls] == [249, 250 + 249]
    rows = np.arange(20)
    assert np.array_equal(sim.training_rows("collection", rows, [(3, 5), (9, 10)]),
                          [0, 1, 2, 5, 6, 7, 8, *range(10, 20)])
    assert sim.training_rows("all", rows, [(3, 5)]) is rows


def test_latency_measured_rounds_wall_time_up_to_the_sample_grid():
    net = make_net(0)
    retrain, _ = fixed(net, {"wall_s": 0.123})
    _, done, _ = run(
        [net],
        np.array([6.0, 6.0]),
        horizon=2.0,
        dt=0.005,
        sps=2,
        policy=sim.Policy(period_rows=50, count=1),
        retrain=retrain,
    )
    assert [(r.start_row, r.deploy_row) for r in done] == [(50, 63)]


def test_retraining_targets_are_measured_not_the_true_drift():
    """The targets handed to retraining are (x(t+dt) - x(t))/dt - Y(x,u) theta_hat: the true f
    plus Y(x,u) theta_tilde. With theta_hat(0) = [6, 6] != theta = [5, 3] they must differ from
    f(x) by that term; targets equal to f(x) fail here."""
    net = make_net(2)
    retrain, calls = fixed(net)
    log, done, _ = run(
        [net, make_net(3)],
        np.array([6.0, 6.0]),
        horizon=3.0,
        dt=0.002,
        sps=5,
        policy=sim.Policy(period_rows=250, count=1, lag_rows=(10,)),
        retrain=retrain,
    )
    for req in calls:
        rows = np.flatnonzero(np.isin(log.x[:, req.run, 0], req.x[:, 0]))
        theta_hat = log.theta_hat[done[0].start_row, req.run]
        expect = drift(req.x, 10.0) + log.u[rows, req.run] * (THETA - theta_hat)
        late = log.t[rows] > 0.3  # after the initial transient the finite difference is accurate
        err = np.abs(req.f[late] - expect[late]).max()
        gap = np.abs(req.f[late] - drift(req.x[late], 10.0)).mean()
        assert err < 0.02 * np.abs(expect[late]).max()
        assert gap > 10 * err  # the Y theta_tilde term is there: the targets are not f


def test_measured_drift_is_close_to_f_when_theta_hat_is_exact():
    net = make_net(2)
    log, _, _ = run(
        [net], THETA.copy(), horizon=2.0, gains=sim.Gains(75.0, 0.05, 500.0, np.array([0.0, 0.0]), 0.1)
    )
    rows = slice(0, log.t.size)
    meas, true = log.measured_drift(rows, 0, THETA), drift(log.x[:, 0], 10.0)
    late = log.t > 0.2
    assert np.abs(meas[late] - true[late]).max() < 0.02 * np.abs(true[late]).max()


def test_guard_keeps_the_running_network_when_the_new_one_is_worse():
    """A retrained network whose output is 100x off loses on the held-out window and is not
    deployed (W_hat stays continuous); a tie is not a win either."""
    net = make_net(0)
    bad = make_net(9, y_span=4e4)
    retrain, _ = fixed(bad)
    policy = sim.Policy(period_rows=100, count=1, lag_rows=(30,), w_hat="reset", guard="error")
    log, done, final = run(
        [net], np.array([6.0, 6.0]), horizon=1.6, dt=0.002, sps=5, policy=policy, retrain=retrain
    )
    (r,) = done
    assert not r.deployed and r.guard_mse_new > r.guard_mse_running and final == [net]
    assert np.abs(log.w_hat[r.deploy_row, 0] - log.w_hat[r.deploy_row - 1, 0]).max() < 1.0
    # the new network must beat the running one: the running one itself with W_hat kept ties
    same, _ = fixed(make_net(0))
    _, done, _ = run(
        [net],
        np.array([6.0, 6.0]),
        horizon=1.6,
        dt=0.002,
        sps=5,
        retrain=same,
        policy=sim.Policy(period_rows=100, count=1, lag_rows=(30,), w_hat="keep", guard="error"),
    )
    assert not done[0].deployed and done[0].guard_mse_new == done[0].guard_mse_running


def test_guard_errors_compare_both_estimates():
    net, other = make_net(0), make_net(1)
    x = np.random.default_rng(0).uniform(-5, 5, size=(40, 2))
    target = predict(net, x)
    run_mse, new_mse = sim.guard_errors(net, output_weights(net), other, output_weights(other), x, target)
    assert run_mse < 1e-20 and new_mse > 1.0
    # each estimate against its own targets (`model` deploys another theta_hat with the new one)
    nets = (net, output_weights(net), other, output_weights(other))
    both = sim.guard_errors(*nets, x, target, predict(other, x))
    assert max(both) < 1e-20
    assert np.isnan(
        sim.guard_errors(net, output_weights(net), other, output_weights(other), x[:0], target[:0])[0]
    )


def test_slope_guard_rejects_a_jacobian_change_above_k():
    """The 100x-off network changes the estimate's state Jacobian by far more than k = 75 on
    the held-out rows: the slope guard keeps the running one and records the change."""
    net, bad = make_net(0), make_net(9, y_span=4e4)
    retrain, _ = fixed(bad)
    policy = sim.Policy(period_rows=100, count=1, lag_rows=(30,), w_hat="reset", guard="slope")
    _, done, final = run(
        [net], np.array([6.0, 6.0]), horizon=1.6, dt=0.002, sps=5, policy=policy, retrain=retrain
    )
    assert not done[0].deployed and done[0].guard_slope_change > 75.0 and final == [net]


def test_slope_change_is_the_largest_eigenvalue_of_the_jacobian_difference():
    net = make_net(0)
    w = output_weights(net)
    x = np.random.default_rng(1).uniform(-5, 5, size=(30, 2))
    assert sim.slope_change(net, w, net, w, x) == 0.0
    jac = estimate_jacobian(net, w, x)
    expect = np.linalg.eigvalsh(0.5 * (jac + jac.transpose(0, 2, 1))).max()
    assert np.isclose(sim.slope_change(net, w, net, 0 * w, x), expect)
    assert np.isnan(sim.slope_change(net, w, net, w, x[:0]))
    assert sim.guard_accepts("slope", 75.0, 1.0, 2.0, 10.0) and not sim.guard_accepts(
        "slope", 75.0, 2.0, 1.0, 80.0
    )
    assert sim.guard_accepts("error", 75.0, 2.0, 1.0, 80.0) and not sim.guard_accepts(
        "error", 75.0, 1.0, 1.0, 0.0
    )
    assert sim.guard_accepts("none", 75.0, 1.0, 2.0, 1e9) and sim.guard_accepts(
        "slope", 75.0, 1.0, 2.0, np.nan
    )


def test_theta_projection_keeps_g_hat_invertible():
    gains = sim.Gains(75.0, 0.05, 500.0, np.array([50.0, 50.0]), 0.5)
    log, _, _ = run([make_net(3)], np.array([0.6, 0.6]), horizon=1.0, gains=gains)
    assert log.theta_hat.min() >= 0.5
    assert log.projected[0] > 0


def test_runs_are_independent_in_the_batch():
    """A run alone gives bit-identical results to the same run inside a batch."""
    nets = [make_net(s) for s in (4, 5, 6)]
    batch, _, _ = run(nets, np.array([6.0, 6.0]), horizon=1.0)
    alone, _, _ = run(nets[1:2], np.array([6.0, 6.0]), horizon=1.0)
    assert np.array_equal(batch.e[:, 1], alone.e[:, 0]) and np.array_equal(
        batch.w_hat[:, 1], alone.w_hat[:, 0]
    )


def test_step_convergence():
    """RMSE of e over 2 s (no retraining) converges as dt halves (first order or better)."""
    rmse = []
    for dt in (0.004, 0.002, 0.001):
        log, _, _ = run([make_net(4)], np.array([6.0, 6.0]), horizon=2.0, dt=dt, sps=int(round(0.02 / dt)))
        rmse.append(np.sqrt(log.e2_mean[:, 0].sum(axis=1).mean()))
    d1, d2 = abs(rmse[0] - rmse[1]), abs(rmse[1] - rmse[2])
    assert d2 < 0.7 * d1 and d2 < 0.01 * rmse[2]


def test_steady_rows_drop_fast_transients():
    log = sim.Log.empty(6, 1, 2, 3)
    log.t[:] = np.arange(6) * 0.01
    log.e[:, 0, 0] = [5.0, 1.0, 0.5, 0.5, 0.51, 0.52]  # |de/dt| = 400, 50, 0, 1, 1 per second
    assert log.steady(0, 6, 0, np.inf, 5.0).tolist() == [2, 3, 4]
    assert log.steady(0, 6, 0, np.inf, np.inf).tolist() == [0, 1, 2, 3, 4]
    assert log.steady(0, 6, 0, 0.505, np.inf).tolist() == [2, 3]
    assert log.steady(3, 6, 0, np.inf, np.inf).tolist() == [3, 4]
