"""The drift DNN: scaling, exact output layer, Jacobian, artifact round trip."""

import numpy as np
import pytest

from models.drift import (
    Scaling,
    estimate_jacobian,
    features,
    flatten,
    init_net,
    jacobian_scaled,
    net_from_arrays,
    net_to_arrays,
    output_weights,
    predict,
    predict_scaled,
    unflatten,
)

ACTS = ["tansig", "logsig", "tansig", "linear"]


@pytest.fixture
def net():
    rng = np.random.default_rng(0)
    x = rng.uniform(-8, 8, size=(50, 2))
    y = np.stack([400 * np.sin(x[:, 0]), 0.1 * x[:, 1]], axis=1)
    return init_net(rng, 2, [10, 5, 8, 2], ACTS, Scaling.fit(x), Scaling.fit(y)), x


def test_scaling_maps_range_to_unit_interval():
    data = np.array([[0.0, -3.0], [4.0, 5.0], [2.0, 1.0]])
    s = Scaling.fit(data)
    scaled = s.forward(data)
    assert np.allclose(scaled.min(axis=0), -1) and np.allclose(scaled.max(axis=0), 1)
    assert np.allclose(s.inverse(scaled), data)


def test_output_layer_reproduces_network(net):
    """W^T sigma(Phi(x)) with W from output_weights is the trained network (4-3)."""
    net, x = net
    sig = features(net, x)
    assert sig.shape == (50, net.feature_dim) == (50, 9)
    assert np.allclose(sig[:, -1], 1.0)
    assert np.allclose(sig @ output_weights(net), predict(net, x))


def test_jacobian_matches_finite_differences(net):
    net, x = net
    t = np.zeros((x.shape[0], 2))
    p0 = flatten(net)
    r0, jac = jacobian_scaled(net, x, t)
    assert jac.shape == (2 * x.shape[0], net.n_params) == (100, 151)

    def resid(p):
        return (predict_scaled(unflatten(net, p), x) - t).T.ravel()

    assert np.allclose(r0, resid(p0))
    h = 1e-6
    fd = np.stack([(resid(p0 + h * v) - resid(p0 - h * v)) / (2 * h) for v in np.eye(p0.size)], axis=1)
    assert np.abs(fd - jac).max() < 1e-7


def test_arrays_round_trip(net):
    net, x = net
    back = net_from_arrays(net_to_arrays(net))
    assert back.layers == net.layers and back.activations == net.activations
    assert np.array_equal(predict(back, x), predict(net, x))


def test_estimate_jacobian_matches_finite_differences(net):
    net, x = net
    w = output_weights(net) * np.array([1.0, -3.0])  # any output weights, not only the trained ones
    jac = estimate_jacobian(net, w, x)
    h = 1e-6
    fd = np.stack(
        [(features(net, x + h * d) @ w - features(net, x - h * d) @ w) / (2 * h) for d in np.eye(2)], axis=2
    )
    assert jac.shape == (50, 2, 2) and np.allclose(jac, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
