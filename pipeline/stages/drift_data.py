"""Stage ``drift_data``: the pre-training experiments of section 4.5 (Van der Pol, 600 s).

One run per pre-training case and seed: case A's data come from the simulated system
itself (mu = 10), case B's from the transfer system (mu = 1). Each run drives
(4-18)/(4-19) along a multisine reference with ``|r_i| <= amplitude`` drawn from its seed
(see ``pipeline.sim.vdp``; the cases of one seed share the reference) and the samples
``t, x, u, f`` of every seed are stacked in ``data_<case>.npz`` (x, u, f: (seeds, N, 2)).
A small stage: numpy is imported only when it runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.config import param
from pipeline.stage import Stage, StageContext, register


@dataclass
class DriftDataConfig:
    seeds: list[int] = param([0], ge=0, doc="one data set per seed (interpolates adaptive.seeds)")
    horizon_s: float = param(600.0, gt=0, le=1e6, doc="section 4.5: 600 s of simulated data")
    mu: dict[str, float] = field(default_factory=lambda: {"A": 10.0, "B": 1.0})
    sample_dt: float = param(0.05, gt=0, doc="ours: sampling interval of the stored pairs")
    amplitude: float = param(8.0, gt=0, doc="ours: |r_i| bound of the excitation reference")
    terms: int = param(3, ge=1, le=100, doc="ours: sinusoids per state component")
    freq_hz: list[float] = param([0.01, 0.1], gt=0, doc="ours: frequency range of the excitation")

    def footprint(self):
        """Peak bytes: x, u, f of every seed and case (seeds x cases x samples x 2)."""
        samples = self.horizon_s / self.sample_dt + 1
        yield "seeds", len(self.seeds) * max(len(self.mu), 1) * samples * 3 * 2 * 8.0

    def problems(self):
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            yield "seeds", f"must be a non-empty list without repeats (got {self.seeds})"
        if len(self.freq_hz) != 2 or self.freq_hz[0] > self.freq_hz[1]:
            yield "freq_hz", f"must be [low, high] with low <= high (got {self.freq_hz})"
        for case, mu in self.mu.items():
            if not mu > 0:
                yield f"mu.{case}", f"must be > 0 (got {mu})"
        if self.sample_dt >= self.horizon_s:
            yield "sample_dt", f"must be < horizon_s (got {self.sample_dt})"


def run(cfg: DriftDataConfig, ctx: StageContext) -> dict[str, float]:
    import numpy as np

    from pipeline.sim.vdp import excitation, excited_run

    refs = [
        excitation(np.random.default_rng(s), cfg.amplitude, cfg.terms, (cfg.freq_hz[0], cfg.freq_hz[1]))
        for s in cfg.seeds
    ]
    metrics = {}
    for case, mu in ctx.progress(sorted(cfg.mu.items()), desc="drift data"):
        runs = [excited_run(ref, mu, cfg.horizon_s, cfg.sample_dt) for ref in refs]
        data = {k: np.stack([r[k] for r in runs]) for k in ("x", "u", "f")}
        np.savez(ctx.out / f"data_{case}.npz", mu=mu, seeds=np.array(cfg.seeds), t=runs[0]["t"], **data)
        metrics[f"{case}_samples"] = float(runs[0]["t"].size)
        metrics[f"{case}_max_abs_x"] = float(np.abs(data["x"]).max())
        metrics[f"{case}_max_abs_f1"] = float(np.abs(data["f"][..., 0]).max())
    return metrics


STAGE = register(
    Stage(
        name="drift_data",
        schema=DriftDataConfig,
        run=run,
        version="2",
        description="ch. 4 pre-training data: Van der Pol under multisine excitation, per seed",
    )
)
