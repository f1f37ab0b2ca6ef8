"""Stage ``drift_pretrain``: DNN1 of each case and seed (section 4.5, Figure 4-3).

Cases A and B train the network of Figure 4-2 on ``drift_data``'s mu = 10 and mu = 1
runs of each seed by Levenberg-Marquardt (``models.lm``); case C is the same
architecture with random weights and no training. The seed fixes the initial weights and
the 70/15/15 split. Writes ``net_<case>.npz`` (every seed's network, arrays prefixed
``s<seed>_``) and, for the trained cases, ``curve_<case>.npz`` (train/val/test MSE per
epoch, best epoch, stop reason, per seed). Trainings run in ``runtime.workers``
processes, one BLAS thread each. A small stage: heavy imports live inside functions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.config import param
from pipeline.errors import DataError
from pipeline.stage import Stage, StageContext, register

ACTIVATION_NAMES = ("tansig", "logsig", "linear")


def seed_prefix(seed: int) -> str:
    """The array-name prefix of one seed's network in ``net_<case>.npz``."""
    return f"s{seed}_"


@dataclass
class LMConfig:
    """Levenberg-Marquardt with MATLAB trainlm conventions (section 4.5)."""

    goal: float = param(1e-3, gt=0, doc="section 4.5: train until MSE < 1e-3 (scaled targets)")
    mu: float = param(1e-3, gt=0, doc="trainlm: initial damping")
    mu_dec: float = param(0.1, gt=0, lt=1, doc="trainlm: damping factor after a successful step")
    mu_inc: float = param(10.0, gt=1, doc="trainlm: damping factor after a failed step")
    mu_max: float = param(1e10, gt=0, doc="trainlm: stop when the damping exceeds this")
    max_fail: int = param(6, ge=1, le=10**6, doc="trainlm: consecutive validation failures before stopping")
    max_epochs: int = param(1000, ge=1, le=10**5, doc="trainlm: epoch cap")
    split: list[float] = param([0.70, 0.15, 0.15], ge=0, doc="section 4.5: train/val/test fractions")

    def options(self, key: str):
        """The :class:`models.lm.LMOptions` of this node, found at ``key`` in the config."""
        from models.lm import LMOptions

        return LMOptions(
            key=key,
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
        for name in ("goal", "mu", "mu_dec", "mu_inc", "mu_max"):
            if getattr(self, name) == float("inf"):
                yield name, f"must be finite (got {getattr(self, name)})"


@dataclass
class DNNConfig:
    layers: list[int] = param([10, 5, 8, 2], ge=1, le=10**4, doc="Figure 4-2: 10, 5, 8, 2 neurons")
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
    seeds: list[int] = param([0], ge=0, doc="one DNN1 per case and seed (interpolates adaptive.seeds)")
    dnn: DNNConfig = field(default_factory=DNNConfig)
    lm: LMConfig = field(default_factory=LMConfig)
    trained: list[str] = field(default_factory=lambda: ["A", "B"])  # cases with a data set
    random: list[str] = field(default_factory=lambda: ["C"])  # cases left untrained
    random_x_range: float = param(8.0, gt=0, doc="ours: case C input scaling |x_i| <= this")

    def problems(self):
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            yield "seeds", f"must be a non-empty list without repeats (got {self.seeds})"
        if self.dnn.layers and self.dnn.layers[-1] != 2:
            yield "dnn.layers", f"the last layer is the drift estimate in R^2 (got {self.dnn.layers[-1]})"
        if set(self.trained) & set(self.random):
            yield "random", "a case cannot be both trained and random"


def _load(path, case, seeds):
    """``x, f`` (seeds, N, 2) of ``drift_data``'s ``case``, in the order of ``seeds``."""
    import numpy as np

    from pipeline.artifacts import load_npz

    data = load_npz(path / f"data_{case}.npz")
    have = [int(s) for s in data["seeds"]]
    missing = sorted(set(seeds) - set(have))
    if missing:
        raise DataError(f"{path / f'data_{case}.npz'}: no data for seeds {missing}; recompute drift_data")
    rows = [have.index(s) for s in seeds]
    x, f = data["x"][rows], data["f"][rows]
    if x.ndim != 3 or x.shape != f.shape or x.shape[2] != 2 or not (
            np.isfinite(x).all() and np.isfinite(f).all()):
        raise DataError(f"{path / f'data_{case}.npz'}: expected finite x and f of shape (seeds, N, 2); "
                        "recompute drift_data")
    return x, f


def run(cfg: DriftPretrainConfig, ctx: StageContext) -> dict[str, float]:
    import numpy as np

    from models.drift import Scaling, init_net, net_to_arrays
    from models.lm import TrainJob, job_pool, train_jobs
    from pipeline.runtime import die_with_parent

    cases = cfg.trained + cfg.random
    nets = {case: {} for case in cases}
    jobs, keys = [], []
    for i, case in enumerate(cases):
        data = None if case in cfg.random else _load(ctx.inputs["drift_data"], case, cfg.seeds)
        for j, seed in enumerate(cfg.seeds):
            rng = np.random.default_rng([seed, i])
            if data is None:
                span = np.full(2, cfg.random_x_range)
                nets[case][seed] = init_net(
                    rng,
                    2,
                    cfg.dnn.layers,
                    cfg.dnn.activations,
                    Scaling(-span, span),
                    Scaling(-np.ones(2), np.ones(2)),
                )
                continue
            x, f = data[0][j], data[1][j]
            net0 = init_net(rng, 2, cfg.dnn.layers, cfg.dnn.activations, Scaling.fit(x), Scaling.fit(f))
            # the split continues the stream that drew the initial weights
            jobs.append(TrainJob(net0, x, f, rng, cfg.lm.options("drift_pretrain.lm"), tuple(cfg.lm.split),
                                 f"case {case} seed {seed}"))
            keys.append((case, seed))
    workers = ctx.runtime.workers_for(len(jobs)) if ctx.runtime else 1
    ctx.log.info("pre-training %d networks (%d process(es))", len(jobs), workers)
    with job_pool(workers, die_with_parent) as pool:
        results = train_jobs(jobs, pool)
    metrics, curves = {}, {case: {} for case in cfg.trained}
    for (case, seed), (net, res) in zip(keys, results):
        nets[case][seed] = net
        p = seed_prefix(seed)
        curves[case].update(
            {
                f"{p}curve": res.curve,
                f"{p}best_epoch": res.best_epoch,
                f"{p}epochs": res.epochs,
                f"{p}stop": res.stop,
                f"{p}wall_s": res.wall_s,
            }
        )
        for epoch, (tr, va, _) in enumerate(res.curve):
            ctx.tracking.log_metrics(
                {
                    f"pretrain_{case}_s{seed}_train_mse": float(tr),
                    f"pretrain_{case}_s{seed}_val_mse": float(va),
                },
                step=epoch,
            )
        best = res.curve[res.best_epoch]
        metrics.update(
            {
                f"{case}_s{seed}_epochs": float(res.epochs),
                f"{case}_s{seed}_best_val_mse": float(best[1]),
                f"{case}_s{seed}_wall_s": res.wall_s,
            }
        )
        ctx.log.info(
            "case %s seed %d: %s after %d epochs, val MSE %.3g", case, seed, res.stop, res.epochs, best[1]
        )
    for case in cfg.trained:
        vals = [metrics[f"{case}_s{s}_best_val_mse"] for s in cfg.seeds]
        metrics.update(
            {
                f"{case}_best_val_mse_median": float(np.median(vals)),
                f"{case}_epochs_median": float(
                    np.median([metrics[f"{case}_s{s}_epochs"] for s in cfg.seeds])
                ),
            }
        )
        np.savez(ctx.out / f"curve_{case}.npz", seeds=np.array(cfg.seeds), **curves[case])
    for case in cases:
        arrays = {k: v for s in cfg.seeds for k, v in net_to_arrays(nets[case][s], seed_prefix(s)).items()}
        np.savez(ctx.out / f"net_{case}.npz", seeds=np.array(cfg.seeds), **arrays)
    return metrics


STAGE = register(
    Stage(
        name="drift_pretrain",
        schema=DriftPretrainConfig,
        run=run,
        inputs=("drift_data",),
        version="2",
        description="ch. 4 DNN1 per case and seed: LM pre-training (A, B), random (C)",
    )
)
