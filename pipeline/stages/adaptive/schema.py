"""Config schema of stage ``adaptive`` (stdlib and :mod:`pipeline.config` only).

Seeds are an axis of the run: ``seeds`` (cases x seeds are one batched simulation) is
either a subset of ``reported_seeds`` (the numbers the report shows) or of
``tuning_seeds`` (the seeds on which the retraining design was chosen,
``python -m pipeline.stages.adaptive.tune``); the two lists are disjoint.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from pipeline.config import param
from pipeline.stages.drift_pretrain import LMConfig

CASES = ("A", "B", "C")
LATENCIES = ("paper", "measured")
# the estimates when a retrained DNN is deployed: keep (paper-literal, W_hat and theta_hat
# are continuous states of Theorem 4.1), reset (W_hat := the retrained network's output
# layer) or model (also theta_hat := the estimate the retraining targets were formed with)
W_HAT_MODES = ("keep", "reset", "model")
# ours: judge a retrained DNN on the rows measured since its retraining started (never
# trained on): none | error (its estimate must beat the running one there) | slope (it must
# change the error system's state Jacobian there by less than the gain k)
GUARDS = ("none", "error", "slope")
# the rows a retraining trains on: all (every row so far) | collection (the paper: only the
# collection periods, not the rows measured while an earlier retraining was in progress)
DATA_MODES = ("all", "collection")
STATES = 2  # n of (4-18)
FEATURES = 9  # L of Figure 4-2 (last hidden layer + bias): used for size estimates only
MAX_SEEDS = 1000
MAX_STEPS = 5e7


def nonfinite(key: str, value: Any) -> Iterator[tuple[str, str]]:
    """``(key, rule)`` if any number in ``value`` (a number or nested lists) is inf or NaN."""
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, (list, tuple)):
            stack.extend(v)
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isfinite(v):
            yield key, f"must be finite (got {value})"
            return


@dataclass
class GainsConfig:
    k: float = param(75.0, gt=0, doc="(4-8): k = 75 (section 4.5)")
    k_s: float = param(0.05, ge=0, doc="(4-8): k_s = 0.05; (4-12) asks k_s > 2 sigma W* + eps")
    Gamma_W: float = param(500.0, gt=0, doc="(4-9): Gamma_W = Gamma_W * I_L (paper: 500 I_13)")
    Gamma_theta: list[float] = param([0.1, 0.05], gt=0, doc="(4-10): diag(0.1, 0.05)")

    def problems(self):
        for name in ("k", "k_s", "Gamma_W", "Gamma_theta"):
            yield from nonfinite(name, getattr(self, name))
        if len(self.Gamma_theta) != 2:
            yield "Gamma_theta", f"needs one positive entry per parameter (q = 2), got {self.Gamma_theta}"


@dataclass
class RetrainTime:
    start: float = 0.0
    end: float = 0.0


@dataclass
class DeploymentConfig:
    """What happens when a retrained DNN is ready (docs/deviations/ch4.md, "Deployment")."""

    w_hat: str = "keep"  # one of W_HAT_MODES
    guard: str = "none"  # one of GUARDS


@dataclass
class RetrainingConfig:
    period_s: float = param(25.0, gt=0, doc="section 4.5: 25 s of new data between retrainings")
    # the data gate (ours): drop rows with ||e|| above max_error or ||e'|| above
    # max_error_rate (1/s); null: no gate on that quantity (the paper has none)
    max_error: float | None = param(None, gt=0, doc="ours: ||e|| gate on retraining rows; null: none")
    max_error_rate: float | None = param(None, gt=0, doc="ours: ||e'|| gate (1/s); null: none")
    data: str = "collection"  # one of DATA_MODES
    count: int = param(2, ge=0, le=50, doc="section 4.5: two retrainings (DNN2, DNN3)")
    latency: str = "paper"  # paper: the paper's training durations; measured: our wall time
    reference: list[RetrainTime] = field(
        default_factory=lambda: [RetrainTime(25.0, 37.4), RetrainTime(62.4, 68.3)]
    )
    deployment: DeploymentConfig = field(default_factory=DeploymentConfig)
    lm: LMConfig = field(default_factory=LMConfig)

    def problems(self):
        for name in ("period_s", "max_error", "max_error_rate"):
            yield from nonfinite(name, getattr(self, name))
        if self.data not in DATA_MODES:
            yield "data", f"must be one of {DATA_MODES} (got {self.data!r})"
        if self.latency not in LATENCIES:
            yield "latency", f"must be one of {LATENCIES} (got {self.latency!r})"
        if self.latency == "paper" and len(self.reference) < self.count:
            yield (
                "reference",
                f"latency=paper needs {self.count} reference durations (got {len(self.reference)})",
            )
        for i, r in enumerate(self.reference):
            yield from nonfinite(f"reference.{i}", [r.start, r.end])
            if r.end <= r.start:
                yield f"reference.{i}", f"end must be after start (got {r.start} -> {r.end})"
        if self.deployment.w_hat not in W_HAT_MODES:
            yield "deployment.w_hat", f"must be one of {W_HAT_MODES} (got {self.deployment.w_hat!r})"
        if self.deployment.guard not in GUARDS:
            yield "deployment.guard", f"must be one of {GUARDS} (got {self.deployment.guard!r})"


@dataclass
class EvaluationConfig:
    """How a run is scored (Table 4-1's extra columns, the failure count)."""

    settle_s: float = param(1.0, ge=0, doc="ours: the initial transient, left out of the settled RMSE")
    fail_error: float = param(1.0, gt=0, doc="ours: a seed fails where max ||e|| after settle_s exceeds this")

    def problems(self):
        yield from nonfinite("settle_s", self.settle_s)
        yield from nonfinite("fail_error", self.fail_error)


@dataclass
class AdaptiveConfig:
    # the seeds simulated (one batch with the cases); each moves the pre-training data,
    # DNN1's initial weights and every LM split
    seeds: list[int] = param(list(range(10)), ge=0, doc="a subset of reported_seeds or of tuning_seeds")
    reported_seeds: list[int] = param(list(range(10)), ge=0, doc="the seeds the report shows")
    tuning_seeds: list[int] = param(list(range(100, 110)), ge=0, doc="the seeds the design was chosen on")
    cases: list[str] = field(default_factory=lambda: list(CASES))
    mu: float = param(10.0, gt=0, doc="(4-18): the simulated system, mu = 10")
    g: list[Any] = field(default_factory=lambda: [[5.0, 0.0], [0.0, 3.0]])  # (4-19), rows
    x0: list[float] = field(default_factory=lambda: [-5.0, 8.0])
    theta_hat0: list[float] = field(default_factory=lambda: [6.0, 6.0])
    theta_min: float = param(0.1, gt=0, doc="ours: projection floor keeping g_hat invertible")
    radius: float = param(5.0, gt=0, doc="x_d = [5 cos t, 5 sin t] (section 4.5)")
    omega: float = param(1.0, gt=0, doc="x_d angular rate, rad/s")
    horizon_s: float = param(100.0, gt=0, le=1e5, doc="Figures 4-4 to 4-9: 100 s")
    dt: float = param(0.002, gt=0, doc="ours: integration step (convergence in tests)")
    sample_dt: float = param(0.01, gt=0, doc="ours: logging / data sampling interval")
    gains: GainsConfig = field(default_factory=GainsConfig)
    retraining: RetrainingConfig = field(default_factory=RetrainingConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)

    @property
    def role(self) -> str:
        """``reported`` or ``tuning``: which list the simulated seeds come from."""
        return "reported" if set(self.seeds) <= set(self.reported_seeds) else "tuning"

    def footprint(self) -> Iterator[tuple[str, float]]:
        """Peak bytes: the per-row log (seeds x cases x rows x states x (6 + L)) and the
        step-grid reference (steps x 2 x states)."""
        rows = self.horizon_s / self.sample_dt
        batch = len(self.seeds) * len(self.cases)
        yield "seeds", rows * batch * STATES * (6 + FEATURES) * 8.0
        yield "dt", self.horizon_s / self.dt * 2 * STATES * 8.0

    def problems(self):
        for name in ("seeds", "reported_seeds", "tuning_seeds"):
            seeds = getattr(self, name)
            if len(set(seeds)) != len(seeds) or len(seeds) > MAX_SEEDS:
                yield name, f"must be at most {MAX_SEEDS} seeds without repeats (got {seeds})"
        if not self.seeds:
            yield "seeds", "must name at least one seed"
        if set(self.reported_seeds) & set(self.tuning_seeds):
            yield (
                "tuning_seeds",
                (
                    f"must be disjoint from reported_seeds (shared: "
                    f"{sorted(set(self.reported_seeds) & set(self.tuning_seeds))})"
                ),
            )
        if not (set(self.seeds) <= set(self.reported_seeds) or set(self.seeds) <= set(self.tuning_seeds)):
            yield "seeds", "must be a subset of reported_seeds or of tuning_seeds (never a mix)"
        for c in self.cases:
            if c not in CASES:
                yield "cases", f"{c!r} is not one of {CASES}"
        if len(set(self.cases)) != len(self.cases) or not self.cases:
            yield "cases", f"must be a non-empty list without repeats (got {self.cases})"
        for name in (
            "mu",
            "g",
            "x0",
            "theta_hat0",
            "theta_min",
            "radius",
            "omega",
            "horizon_s",
            "dt",
            "sample_dt",
        ):
            yield from nonfinite(name, getattr(self, name))
        if len(self.x0) != STATES:
            yield "x0", f"must have {STATES} entries (got {self.x0})"
        if len(self.theta_hat0) != STATES:
            yield "theta_hat0", f"must have {STATES} entries (got {self.theta_hat0})"
        elif any(v == 0 for v in self.theta_hat0):
            yield "theta_hat0", f"a zero entry makes g_hat = diag(theta_hat) singular (got {self.theta_hat0})"
        elif any(v < self.theta_min for v in self.theta_hat0):
            yield "theta_hat0", f"entries must be >= theta_min = {self.theta_min} (got {self.theta_hat0})"
        square = len(self.g) == STATES and all(isinstance(r, list) and len(r) == STATES for r in self.g)
        if (
            not square
            or any(self.g[i][j] != 0 for i in range(STATES) for j in range(STATES) if i != j)
            or any(self.g[i][i] == 0 for i in range(STATES))
        ):
            yield "g", f"must be an invertible diagonal 2x2 matrix, Y(x,u) = diag(u) (got {self.g})"
        steps = self.sample_dt / self.dt
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 2:
            yield "sample_dt", f"must be an integer multiple >= 2 of dt = {self.dt} (got {self.sample_dt})"
        if self.sample_dt >= self.horizon_s:
            yield "sample_dt", f"must be < horizon_s (got {self.sample_dt})"
        if self.horizon_s / self.dt > MAX_STEPS:
            yield "dt", f"horizon_s / dt = {self.horizon_s / self.dt:.3g} steps exceeds {MAX_STEPS:.0e}"
        rows = self.retraining.period_s / self.sample_dt
        if math.isfinite(rows) and round(rows) < 3:  # the last row of a period has no rate yet
            yield (
                "retraining.period_s",
                f"must give LM 2 or more samples: 3 or more sample_dt (got {self.retraining.period_s})",
            )
