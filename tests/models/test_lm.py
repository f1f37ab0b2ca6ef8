"""Levenberg-Marquardt: trainlm conventions, agreement with scipy's MINPACK LM, small fits."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from models.drift import Scaling, flatten, init_net, jacobian_scaled, predict, predict_scaled, unflatten
from models.lm import MU_MIN, LMOptions, gram, levenberg_marquardt, split_indices, train_drift_net
from pipeline.errors import TrainingDiverged


def _curve_problem():
    t = np.linspace(0, 3, 40)
    y = 2.5 * np.exp(-1.3 * t) + 0.4 * np.sin(2.0 * t)

    def resid(p):
        return p[0] * np.exp(p[1] * t) + p[2] * np.sin(2.0 * t) - y

    def jac(p):
        return np.stack([np.exp(p[1] * t), p[0] * t * np.exp(p[1] * t), np.sin(2.0 * t)], axis=1)

    return resid, jac


def test_agrees_with_scipy_lm():
    resid, jac = _curve_problem()
    p0 = np.array([1.0, -0.5, 0.0])
    ours = levenberg_marquardt(resid, jac, p0, LMOptions(goal=1e-28, max_epochs=200))
    ref = least_squares(resid, p0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert np.allclose(ours.params, ref.x, atol=1e-8)
    assert np.allclose(ours.params, [2.5, -1.3, 0.4], atol=1e-8)
    assert ours.stop in ("goal", "mu_max")


def test_agrees_with_scipy_lm_on_a_network():
    """Same tiny network fit from the same start: both reach the same cost."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-2, 2, size=(60, 2))
    teacher = init_net(rng, 2, [4, 2], ["tansig", "linear"], Scaling.fit(x), Scaling(-np.ones(2), np.ones(2)))
    y = predict(teacher, x)
    net = init_net(rng, 2, [4, 2], ["tansig", "linear"], Scaling.fit(x), Scaling.fit(y))
    ys = net.y_scale.forward(y)

    def resid(p):
        return (predict_scaled(unflatten(net, p), x) - ys).T.ravel()

    def jac(p):
        return jacobian_scaled(unflatten(net, p), x, ys)[1]

    ours = levenberg_marquardt(resid, jac, flatten(net), LMOptions(goal=0.0, max_epochs=400))
    ref = least_squares(resid, flatten(net), jac=jac, method="lm", xtol=1e-14, ftol=1e-14)
    # an exactly representable target: both solvers drive the cost to (numerically) zero
    assert np.mean(resid(ref.x) ** 2) < 1e-6
    assert np.mean(resid(ours.params) ** 2) < 1e-6


def test_damping_schedule_is_trainlm():
    """mu starts at 1e-3, shrinks x0.1 per successful epoch; the MSE never increases."""

    def resid(p):
        return np.array([p[0] ** 2 - 4.0, p[0] - 2.0])

    def jac(p):
        return np.array([[2 * p[0]], [1.0]])

    res = levenberg_marquardt(resid, jac, np.array([3.0]), LMOptions(goal=1e-20, max_epochs=5))
    assert res.mu.size >= 3
    assert np.allclose(res.mu, 1e-3 * 0.1 ** np.arange(res.mu.size))
    assert np.all(np.diff(res.curve[:, 0]) < 0)


def test_failed_steps_raise_mu_tenfold():
    """Newton overshoots on arctan from p = 3: mu grows x10 per failed try (1e-6 -> 1e-1),
    the accepted step then shrinks it x0.1 (-> 1e-2); the accepted step lowers the MSE."""
    resid = lambda p: np.array([np.arctan(p[0])])  # noqa: E731
    jac = lambda p: np.array([[1.0 / (1.0 + p[0] ** 2)]])  # noqa: E731
    res = levenberg_marquardt(resid, jac, np.array([3.0]), LMOptions(goal=1e-30, max_epochs=1, mu=1e-6))
    assert np.isclose(res.mu[1], 1e-2)
    assert res.curve[1, 0] < res.curve[0, 0]


def test_validation_failures_stop_and_return_best():
    resid = lambda p: np.array([p[0] - 1.0])  # noqa: E731
    jac = lambda p: np.array([[1.0]])  # noqa: E731
    vals = iter([0.5, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1])

    def held_out(p):
        return next(vals), 0.0

    # large mu: small steps, so the training MSE keeps improving while validation does not
    res = levenberg_marquardt(
        resid, jac, np.array([100.0]), LMOptions(goal=0.0, max_fail=6, mu=1e6), held_out
    )
    assert res.stop == "validation" and res.best_epoch == 1 and res.epochs == 7


def _vdp_fit(n: int = 600):
    """A drift net of Figure 4-2 and Van der Pol-like data ``(net, x, y)``."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, size=(n, 2))
    y = np.stack([x[:, 0] - x[:, 0] ** 3 / 3 - x[:, 1], x[:, 0]], axis=1)
    net = init_net(
        rng, 2, [10, 5, 8, 2], ["tansig", "logsig", "tansig", "linear"], Scaling.fit(x), Scaling.fit(y)
    )
    return net, x, y


def test_drift_net_reaches_goal():
    net, x, y = _vdp_fit()
    fitted, res = train_drift_net(net, x, y, np.random.default_rng(1), LMOptions())
    assert res.stop == "goal" and res.curve[-1, 0] < 1e-3
    assert res.curve.shape == (res.epochs + 1, 3)
    span = y.max(axis=0) - y.min(axis=0)
    assert np.sqrt(np.mean(((predict(fitted, x) - y) / span) ** 2)) < 0.03


def test_split_and_gram():
    i_tr, i_va, i_te = split_indices(np.random.default_rng(0), 100, (0.7, 0.15, 0.15))
    assert (len(i_tr), len(i_va), len(i_te)) == (70, 15, 15)
    assert np.array_equal(np.sort(np.concatenate([i_tr, i_va, i_te])), np.arange(100))
    jac = np.random.default_rng(1).normal(size=(30, 7))
    assert np.allclose(gram(jac), jac.T @ jac)


def test_non_finite_data_is_one_line_naming_the_stage_and_the_training():
    net, x, y = _vdp_fit(100)
    y[7, 1] = np.nan
    with pytest.raises(TrainingDiverged) as err:
        train_drift_net(net, x, y, np.random.default_rng(1), LMOptions(key="drift_pretrain.lm"),
                        label="case A seed 3")
    assert str(err.value).startswith(
        "drift_pretrain: LM training diverged (case A seed 3, epoch 0: start MSE")
    assert "data are not finite" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_jacobian_is_one_line_naming_the_damping(bad):
    """One bad entry is enough (the check reads J^T J's diagonal, not J)."""
    resid, jac = _curve_problem()

    def nan_jac(p):
        j = jac(p).copy()
        j[3, 1] = bad
        return j

    options = LMOptions(key="adaptive.retraining.lm")
    with pytest.raises(TrainingDiverged, match=r"^adaptive: LM .*retraining\.lm\.mu \(now 0\.001\)"):
        levenberg_marquardt(resid, nan_jac, np.array([1.0, -0.5, 0.0]), options)


def test_a_damping_that_would_underflow_stops_at_its_floor_and_training_ends():
    """From mu = 1e-320 the first accepted step takes mu to 0; at 0 a failed step could never
    raise it again (the loop never ended). At the floor it grows until mu_max stops."""
    resid, jac = _curve_problem()
    res = levenberg_marquardt(resid, jac, np.array([1.0, -0.5, 0.0]),
                              LMOptions(mu=1e-320, goal=0.0, max_epochs=100))
    assert res.mu[1] == MU_MIN and res.stop == "mu_max"
    assert np.allclose(res.params, [2.5, -1.3, 0.4], atol=1e-8)
