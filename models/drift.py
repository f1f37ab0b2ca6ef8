"""The drift DNN of Figure 4-2 as pure numpy functions (chapter 4).

The network maps the state ``x`` (n = 2) through hidden layers 10, 5, 8 (tanh, logistic
sigmoid, tanh) to a linear layer of n outputs, the drift estimate. Inputs and targets
are scaled to [-1, 1] per component, as MATLAB's ``mapminmax`` does for a trained
network, and the training loss is the MSE on the scaled targets.

In the notation of (4-3), the inner DNN ``Phi_i`` is everything up to the last hidden
layer, and the feature vector the output layer acts on is
``sigma(Phi_i(x)) = [h_last(x); 1]`` (the last hidden layer plus a bias): with it the
output weights ``W`` (L x n, L = layers[-2] + 1) reproduce the trained network exactly,
target de-scaling included (:func:`output_weights`). The controller adapts this ``W``
by (4-9); the inner layers change only at retraining. numpy, not torch: the closed loop
evaluates this small network 10^5 times, and the LM trainer needs an exact Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.special import expit

# name -> (activation ufunc, derivative expressed through the activation's output); the
# activations accept ``out=`` so the closed loop can evaluate them in place
ACTIVATIONS = {
    "tansig": (np.tanh, lambda a: 1.0 - a * a),
    "logsig": (expit, lambda a: a * (1.0 - a)),
    "linear": (np.positive, lambda a: np.ones_like(a)),
}


@dataclass(frozen=True)
class Scaling:
    """Per-component affine map of ``[lo, hi]`` onto ``[-1, 1]`` (MATLAB ``mapminmax``)."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray) -> Scaling:
        return cls(lo=data.min(axis=0), hi=data.max(axis=0))

    @property
    def gain(self) -> np.ndarray:
        """``d(scaled)/d(raw)``; a constant component maps to 0 with gain 1."""
        span = self.hi - self.lo
        return np.where(span > 0, 2.0 / np.where(span > 0, span, 1.0), 1.0)

    @property
    def offset(self) -> np.ndarray:
        return -1.0 - self.lo * self.gain

    def forward(self, raw: np.ndarray) -> np.ndarray:
        return raw * self.gain + self.offset

    def inverse(self, scaled: np.ndarray) -> np.ndarray:
        return (scaled - self.offset) / self.gain


@dataclass(frozen=True)
class DriftNet:
    """A fully connected network ``x -> f_hat(x)``: weights[l] is (fan_in, fan_out)."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activations: tuple[str, ...]
    x_scale: Scaling
    y_scale: Scaling

    @property
    def layers(self) -> tuple[int, ...]:
        return tuple(w.shape[1] for w in self.weights)

    @property
    def feature_dim(self) -> int:
        """L of (4-3): the last hidden layer's width plus the bias feature."""
        return self.layers[-2] + 1

    @property
    def n_params(self) -> int:
        return sum(w.size + b.size for w, b in zip(self.weights, self.biases))


def init_net(
    rng: np.random.Generator,
    n_in: int,
    layers: tuple[int, ...] | list[int],
    activations: tuple[str, ...] | list[str],
    x_scale: Scaling,
    y_scale: Scaling,
) -> DriftNet:
    """Seeded random weights (Glorot-uniform, zero biases); also case C's "random DNN"."""
    sizes = (n_in, *layers)
    weights, biases = [], []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        lim = np.sqrt(6.0 / (fan_in + fan_out))
        weights.append(rng.uniform(-lim, lim, size=(fan_in, fan_out)))
        biases.append(np.zeros(fan_out))
    return DriftNet(tuple(weights), tuple(biases), tuple(activations), x_scale, y_scale)


def flatten(net: DriftNet) -> np.ndarray:
    """All weights and biases as one vector (layer by layer, W row-major then b)."""
    return np.concatenate([np.concatenate([w.ravel(), b]) for w, b in zip(net.weights, net.biases)])


def unflatten(net: DriftNet, p: np.ndarray) -> DriftNet:
    """``net`` with its weights and biases replaced from the flat vector ``p``."""
    weights, biases, i = [], [], 0
    for w, b in zip(net.weights, net.biases):
        weights.append(p[i : i + w.size].reshape(w.shape))
        i += w.size
        biases.append(p[i : i + b.size].copy())
        i += b.size
    return replace(net, weights=tuple(weights), biases=tuple(biases))


def layer_outputs(net: DriftNet, xs: np.ndarray) -> list[np.ndarray]:
    """Layer outputs [xs, a_1, ..., a_out] for scaled inputs ``xs`` (N, n_in), i.e.
    ``net.x_scale.forward(x)``."""
    outs = [xs]
    for w, b, act in zip(net.weights, net.biases, net.activations):
        outs.append(ACTIVATIONS[act][0](outs[-1] @ w + b))
    return outs


def predict_scaled(net: DriftNet, x: np.ndarray) -> np.ndarray:
    """The network output in scaled target units for raw states ``x`` (N, n)."""
    return layer_outputs(net, net.x_scale.forward(x))[-1]


def predict(net: DriftNet, x: np.ndarray) -> np.ndarray:
    """``f_hat(x)`` in physical units, (N, n)."""
    return net.y_scale.inverse(predict_scaled(net, x))


def features(net: DriftNet, x: np.ndarray) -> np.ndarray:
    """``sigma(Phi_i(x))`` of (4-3)/(4-9): last hidden layer and a 1, shape (N, L)."""
    hidden = layer_outputs(net, net.x_scale.forward(x))[-2]
    return np.concatenate([hidden, np.ones((hidden.shape[0], 1))], axis=1)


def estimate_jacobian(net: DriftNet, w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``d(W^T sigma(Phi_i(x)))/dx`` (N, n_out, n_in): the state Jacobian of the drift estimate
    with inner layers ``net`` and output weights ``w`` (L x n_out), by the chain rule."""
    outs = layer_outputs(net, net.x_scale.forward(x))
    # d h / d x for the current layer h, (N, width, n_in); the input scaling first
    grad = np.broadcast_to(np.diag(net.x_scale.gain), (x.shape[0], x.shape[1], x.shape[1]))
    for layer in range(len(net.weights) - 1):
        deriv = ACTIVATIONS[net.activations[layer]][1](outs[layer + 1])  # (N, width)
        grad = deriv[:, :, None] * np.einsum("io,nij->noj", net.weights[layer], grad)
    return np.einsum("lo,nlj->noj", w[:-1], grad)  # the bias feature has no slope


def output_weights(net: DriftNet) -> np.ndarray:
    """``W`` (L x n) with ``W^T sigma(Phi_i(x)) == predict(net, x)``: the initial W-hat."""
    gain = net.y_scale.gain
    w_last = net.weights[-1] / gain
    b_last = (net.biases[-1] - net.y_scale.offset) / gain
    return np.vstack([w_last, b_last[None, :]])


def jacobian_scaled(
    net: DriftNet, x: np.ndarray, targets_scaled: np.ndarray, outs: list[np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Residuals ``r = out - t`` (n_out*N,) and ``dr/dp`` (n_out*N, n_params) by backpropagation.

    Rows are output-major (all samples of output 0, then output 1, ...), columns as in
    :func:`flatten`. The Jacobian is returned in Fortran order (each parameter's column
    contiguous): it is filled in place, parameter block by parameter block, and BLAS
    forms ``J^T J`` from it without a copy. ``outs``: :func:`layer_outputs` of ``x`` where the
    caller has them already (the trainer evaluates the Jacobian at its last residuals' point).
    """
    outs = layer_outputs(net, net.x_scale.forward(x)) if outs is None else outs
    n, n_out = x.shape[0], outs[-1].shape[1]
    resid = (outs[-1] - targets_scaled).T.ravel()
    jac_t = np.empty((net.n_params, n_out, n))  # the transpose, C order
    # delta[o, j, s] = d out_j(s) / d pre-activation o of the current layer, for every output j
    delta = np.eye(n_out)[:, :, None] * ACTIVATIONS[net.activations[-1]][1](outs[-1]).T[None]
    col = net.n_params
    for layer in range(len(net.weights) - 1, -1, -1):
        a_in, fan_out = outs[layer], delta.shape[0]
        fan_in = a_in.shape[1]
        col -= fan_out
        jac_t[col : col + fan_out] = delta
        col -= fan_in * fan_out
        block = jac_t[col : col + fan_in * fan_out].reshape(fan_in, fan_out, n_out, n)
        np.multiply(a_in.T[:, None, None, :], delta[None], out=block)
        if layer:
            deriv = ACTIVATIONS[net.activations[layer - 1]][1](a_in).T  # (fan_in, n)
            delta = np.einsum("io,ojs->ijs", net.weights[layer], delta) * deriv[:, None, :]
    return resid, jac_t.reshape(net.n_params, -1).T


def net_to_arrays(net: DriftNet, prefix: str = "") -> dict[str, np.ndarray]:
    """Flat ``npz``-ready arrays (no pickles); inverse of :func:`net_from_arrays`."""
    arrays = {
        f"{prefix}layers": np.array(net.layers),
        f"{prefix}params": flatten(net),
        f"{prefix}x_lo": net.x_scale.lo,
        f"{prefix}x_hi": net.x_scale.hi,
        f"{prefix}y_lo": net.y_scale.lo,
        f"{prefix}y_hi": net.y_scale.hi,
        f"{prefix}activations": np.array(net.activations),
    }
    return arrays


def net_from_arrays(arrays: dict[str, np.ndarray] | np.lib.npyio.NpzFile, prefix: str = "") -> DriftNet:
    x_scale = Scaling(arrays[f"{prefix}x_lo"], arrays[f"{prefix}x_hi"])
    y_scale = Scaling(arrays[f"{prefix}y_lo"], arrays[f"{prefix}y_hi"])
    layers = tuple(int(v) for v in arrays[f"{prefix}layers"])
    shell = init_net(
        np.random.default_rng(0),
        x_scale.lo.size,
        layers,
        tuple(str(a) for a in arrays[f"{prefix}activations"]),
        x_scale,
        y_scale,
    )
    return unflatten(shell, np.asarray(arrays[f"{prefix}params"], dtype=float))
