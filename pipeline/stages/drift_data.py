"""Stage ``drift_data``: the pre-training experiments of section 4.5 (Van der Pol, 600 s).

One run per pre-training case: case A's data come from the simulated system itself
(mu = 10), case B's from the transfer system (mu = 1). Each run drives (4-18)/(4-19)
along a seeded multisine reference with ``|r_i| <= amplitude`` (see
``pipeline.sim.vdp``) and stores the samples ``t, x, u, f`` as ``data_<case>.npz``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.config import param
from pipeline.sim.vdp import excitation, excited_run
from pipeline.stage import Stage, StageContext, register


@dataclass
class DriftDataConfig:
    seed: int = 0
    horizon_s: float = param(600.0, gt=0, doc="section 4.5: 600 s of simulated data")
    mu: dict[str, float] = field(default_factory=lambda: {"A": 10.0, "B": 1.0})
    sample_dt: float = param(0.05, gt=0, doc="ours: sampling interval of the stored pairs")
    amplitude: float = param(8.0, gt=0, doc="ours: |r_i| bound of the excitation reference")
    terms: int = param(3, ge=1, doc="ours: sinusoids per state component")
    freq_hz: list[float] = param([0.01, 0.1], gt=0, doc="ours: frequency range of the excitation")

    def problems(self):
        if len(self.freq_hz) != 2 or self.freq_hz[0] > self.freq_hz[1]:
            yield "freq_hz", f"must be [low, high] with low <= high (got {self.freq_hz})"
        for case, mu in self.mu.items():
            if mu <= 0:
                yield f"mu.{case}", f"must be > 0 (got {mu})"
        if self.sample_dt >= self.horizon_s:
            yield "sample_dt", f"must be < horizon_s (got {self.sample_dt})"


def run(cfg: DriftDataConfig, ctx: StageContext) -> dict[str, float]:
    rng = np.random.default_rng(cfg.seed)
    ref = excitation(rng, cfg.amplitude, cfg.terms, (cfg.freq_hz[0], cfg.freq_hz[1]))
    metrics = {}
    for case, mu in ctx.progress(sorted(cfg.mu.items()), desc="drift data"):
        data = excited_run(ref, mu, cfg.horizon_s, cfg.sample_dt)
        np.savez(ctx.out / f"data_{case}.npz", mu=mu, **data)
        metrics[f"{case}_samples"] = float(data["t"].size)
        metrics[f"{case}_max_abs_x"] = float(np.abs(data["x"]).max())
        metrics[f"{case}_max_abs_f1"] = float(np.abs(data["f"][:, 0]).max())
    return metrics


STAGE = register(
    Stage(
        name="drift_data",
        schema=DriftDataConfig,
        run=run,
        version="1",
        description="ch. 4 pre-training data: Van der Pol under multisine excitation",
    )
)
