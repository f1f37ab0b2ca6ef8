"""Stage `vision_loop`: the camera-in-the-loop speed, side by side in one process.

1. One draw with atloc feedback (reset estimator): the loop including rendering and
   inference, as a real-time factor (goal >= 20x on the 2-core machine), ``--repeat``
   times: by wall time, and by the CPU time the loop's process spent (with one draw it
   renders in-process, so that is all of the loop's work: the factor an idle machine would
   give, much less sensitive to the other load than the wall time), with the CPU milliseconds
   per frame spent rendering and inferring. Set-up (loading, tracing the checkpoints, building
   the renderers) is timed apart, outside the loop.
2. The paper preset's Monte Carlo: ``--draws`` draws x the four variants (x the estimators
   given), one batch (goal: 100 draws x 4 variants <= 5 min).

Needs the paper preset's ``landmarks`` and ``localizer`` artifacts in ``--data`` (computed
there first if missing: ``python -m pipeline target=localizer``), or given as artifact
directories with ``--inputs LANDMARKS_DIR LOCALIZER_DIR`` (used as they are, whatever
their key: e.g. an earlier session's store).

    .venv/bin/python bench/bench_vision_loop.py [--draws 100] [--repeat 3] [--estimators reset filtered]
        [--workers 2] [--data data | --inputs LANDMARKS_DIR LOCALIZER_DIR] [override ...]

Overrides are Hydra's (e.g. ``localizer.max_epochs=4``); ``--draws 0`` times the one draw only.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import tempfile
import time
from pathlib import Path

from hydra import compose, initialize_config_dir

from pipeline import runner
from pipeline.config import validate
from pipeline.runtime import Runtime, available_cpus
from pipeline.stage import StageContext
from pipeline.stages.vision_loop import compute
from pipeline.stages.vision_loop.schema import VisionLoopConfig

CONF = Path(__file__).resolve().parents[1] / "conf"


class _Quiet:
    def update(self, n: int = 1) -> None:
        return None

    def close(self) -> None:
        return None


def timed_run(cfg: VisionLoopConfig, inputs: dict[str, Path], workers: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="bench_vision_") as tmp:
        ctx = StageContext(out=Path(tmp), inputs=inputs, log=logging.getLogger("bench"),
                           progress=lambda it=None, **kw: _Quiet(), runtime=Runtime(workers, 1, "cpu", 256))
        return compute.run(cfg, ctx)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3, help="one-draw runs (the loop is timed in each)")
    ap.add_argument("--estimators", nargs="+", default=["reset", "filtered"])
    ap.add_argument("--workers", type=int, default=available_cpus())
    ap.add_argument("--data", default="data", help="the stage store holding the paper artifacts")
    ap.add_argument("--inputs", nargs=2, metavar=("LANDMARKS_DIR", "LOCALIZER_DIR"),
                    help="the two artifact directories themselves (no store look-up)")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of the paper preset")
    args = ap.parse_args()
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        node = compose("config", overrides=["target=localizer", "tracking=none", f"paths.data={args.data}",
                                            *args.overrides])
    if args.inputs:
        inputs = dict(zip(("landmarks", "localizer"), map(Path, args.inputs)))
    else:
        results = runner.run(node, "paper")
        inputs = {"landmarks": results["landmarks"].path, "localizer": results["localizer"].path}
    cfg = validate(VisionLoopConfig, node.vision_loop, "vision_loop")
    one = dataclasses.replace(cfg, variants=["atloc"], estimators=["reset"],
                              montecarlo=dataclasses.replace(cfg.montecarlo, draws=1))
    batch = dataclasses.replace(cfg, estimators=list(args.estimators),
                                montecarlo=dataclasses.replace(cfg.montecarlo, draws=args.draws))
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    singles = [timed_run(one, inputs, args.workers) for _ in range(args.repeat)]
    many = timed_run(batch, inputs, args.workers) if args.draws else None
    total = time.perf_counter() - t0
    end = os.getloadavg()[0]
    print(f"machine: {available_cpus()} CPUs, load average {load:.1f} at start, {end:.1f} at end; "
          f"{args.workers} workers")
    for s in singles:
        h, n = s["horizon_s"], max(s["frames_rendered"], 1)
        print(f"one draw, atloc/reset: horizon {h:.1f} s simulated in {s['loop_s']:.2f} s wall, "
              f"{s['loop_cpu_s']:.2f} s CPU (loop incl. {s['frames_rendered']:.0f} frames rendered + "
              f"inferred) -> real-time factor {h / s['loop_s']:.1f}x wall, {h / s['loop_cpu_s']:.1f}x CPU "
              f"(goal >= 20x); per frame {1e3 * s['render_cpu_s'] / n:.1f} ms rendering, "
              f"{1e3 * s['inference_cpu_s'] / n:.1f} ms inference (CPU); stage {s['stage_s']:.1f} s with "
              f"loading (of it, building the renderers {s['renderers_s']:.2f} s)")
    combos = len(batch.variants) * len(batch.estimators)
    if many is None:
        return
    print(f"{args.draws} draws x {len(batch.variants)} variants x {len(batch.estimators)} estimators "
          f"({combos} combinations, {int(many['measurements'])} measurements): loop {many['loop_s']:.1f} s, "
          f"stage {many['stage_s']:.1f} s (goal: 100 draws x 4 variants <= 300 s)")
    print(f"both runs: {total:.1f} s (measured side by side, in this order)")


if __name__ == "__main__":
    main()
