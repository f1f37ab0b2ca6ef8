"""Stage ``drift_pretrain``: DNN1 of each case (section 4.5, Figure 4-3).

Cases A and B train the network of Figure 4-2 on ``drift_data``'s mu = 10 and mu = 1
runs by Levenberg-Marquardt (``models.lm``); case C is the same architecture with
seeded random weights and no training. Writes ``net_<case>.npz`` and, for the trained
cases, ``curve_<case>.npz`` (train/val/test MSE per epoch, best epoch, stop reason).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from models.drift import Scaling, init_net, net_to_arrays
from models.lm import LMOptions, train_drift_net
from pipeline.config import param
from pipeline.errors import DataError
from pipeline.stage import Stage, StageContext, register

ACTIVATION_NAMES = ("tansig", "logsig", "linear")


@dataclass
class LMConfig:
    """Levenberg-Marquardt with MATLAB trainlm conventions (section 4.5)."""

    goal: float = param(1e-3, gt=0, doc="section 4.5: train until MSE < 1e-3 (scaled targets)")
    mu: float = param(1e-3, gt=0, doc="trainlm: initial damping")
    mu_dec: float = param(0.1, gt=0, lt=1, doc="trainlm: damping factor after a successful step")
    mu_inc: float = param(10.0, gt=1, doc="trainlm: damping factor after a failed step")
    mu_max: float = param(1e10, gt=0, doc="trainlm: stop when the damping exceeds this")
    max_fail: int = param(6, ge=1, doc="trainlm: consecutive validation failures before stopping")
    max_epochs: int = param(1000, ge=1, doc="trainlm: epoch cap")
    split: list[float] = param([0.70, 0.15, 0.15], ge=0, doc="section 4.5: train/val/test fractions")

    def options(self) -> LMOptions:
        return LMOptions(
            goal=self.goal,
            mu=self.mu,
            mu_dec=self.mu_dec,
            mu_inc=self.mu_inc,
            mu_max=self.mu_max,
            max_fail=self.max_fail,
            max_epochs=self.max_epochs,
        )

    def problems(self):
        if len(self.split) != 3 or abs(sum(self.split) - 1.0) > 1e-9 or self.split[0] <= 0:
            yield "split", f"must be three fractions summing to 1 with train > 0 (got {self.split})"
        if self.mu > self.mu_max:
            yield "mu", f"must be <= mu_max (got {self.mu})"


@dataclass
class DNNConfig:
    layers: list[int] = param([10, 5, 8, 2], ge=1, doc="Figure 4-2: 10, 5, 8, 2 neurons")
    activations: list[str] = field(default_factory=lambda: ["tansig", "logsig", "tansig", "linear"])

    def problems(self):
        if len(self.layers) < 2:
            yield "layers", f"needs at least one hidden layer and the output layer (got {self.layers})"
        if len(self.activations) != len(self.layers):
            yield "activations", f"needs one per layer ({len(self.layers)}), got {len(self.activations)}"
        for a in self.activations:
            if a not in ACTIVATION_NAMES:
                yield "activations", f"{a!r} is not one of {ACTIVATION_NAMES}"


@dataclass
class DriftPretrainConfig:
    seed: int = 0
    dnn: DNNConfig = field(default_factory=DNNConfig)
    lm: LMConfig = field(default_factory=LMConfig)
    trained: list[str] = field(default_factory=lambda: ["A", "B"])  # cases with a data set
    random: list[str] = field(default_factory=lambda: ["C"])  # cases left untrained
    random_x_range: float = param(8.0, gt=0, doc="ours: case C input scaling |x_i| <= this")

    def problems(self):
        if self.dnn.layers and self.dnn.layers[-1] != 2:
            yield "dnn.layers", f"the last layer is the drift estimate in R^2 (got {self.dnn.layers[-1]})"
        if set(self.trained) & set(self.random):
            yield "random", "a case cannot be both trained and random"


def _load(path, case):
    file = path / f"data_{case}.npz"
    if not file.exists():
        raise DataError(f"{file}: missing (drift_data has no data set for case {case})")
    with np.load(file) as data:
        x, f = data["x"], data["f"]
    if x.ndim != 2 or x.shape != f.shape or x.shape[1] != 2 or not np.isfinite(x).all():
        raise DataError(f"{file}: expected finite x and f of shape (N, 2)")
    return x, f


def run(cfg: DriftPretrainConfig, ctx: StageContext) -> dict[str, float]:
    metrics = {}
    for i, case in enumerate(ctx.progress(cfg.trained + cfg.random, desc="pretrain")):
        rng = np.random.default_rng([cfg.seed, i])
        if case in cfg.random:
            span = np.full(2, cfg.random_x_range)
            net = init_net(
                rng,
                2,
                cfg.dnn.layers,
                cfg.dnn.activations,
                Scaling(-span, span),
                Scaling(-np.ones(2), np.ones(2)),
            )
        else:
            x, f = _load(ctx.inputs["drift_data"], case)
            net0 = init_net(rng, 2, cfg.dnn.layers, cfg.dnn.activations, Scaling.fit(x), Scaling.fit(f))
            with threadpool_limits(1, user_api="blas"):
                net, res = train_drift_net(net0, x, f, rng, cfg.lm.options(), tuple(cfg.lm.split))
            np.savez(
                ctx.out / f"curve_{case}.npz",
                curve=res.curve,
                best_epoch=res.best_epoch,
                epochs=res.epochs,
                stop=res.stop,
                wall_s=res.wall_s,
            )
            best = res.curve[res.best_epoch]
            metrics.update(
                {
                    f"{case}_epochs": float(res.epochs),
                    f"{case}_best_epoch": float(res.best_epoch),
                    f"{case}_train_mse": float(best[0]),
                    f"{case}_best_val_mse": float(best[1]),
                    f"{case}_test_mse": float(best[2]),
                    f"{case}_wall_s": res.wall_s,
                }
            )
            ctx.log.info("case %s: %s after %d epochs, val MSE %.3g", case, res.stop, res.epochs, best[1])
        np.savez(ctx.out / f"net_{case}.npz", **net_to_arrays(net))
    return metrics


STAGE = register(
    Stage(
        name="drift_pretrain",
        schema=DriftPretrainConfig,
        run=run,
        inputs=("drift_data",),
        version="1",
        description="ch. 4 DNN1 per case: LM pre-training (A, B), random (C)",
    )
)
