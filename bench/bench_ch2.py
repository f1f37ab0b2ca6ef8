"""Chapter 2 benchmarks: real-time factor of the paper run, batched Monte Carlo and sensitivity
runs vs the same runs one by one.

    .venv/bin/python bench/bench_ch2.py [--draws 1000] [--loop 20]

Prints (1) simulated seconds per wall second of the 64 s paper-preset run on one core,
recorded (as the stage runs it) and unrecorded; (2) the wall time of ``--draws``
disturbance draws simulated as one vectorised batch, and of ``--loop`` draws simulated one
by one (scaled to ``--draws``); (3) the stage's sensitivity batch (the calibrated values varied
one at a time) vs its variants one by one, and the full calibration grid as one batch.
Everything is measured side by side in this process.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the goal states

from hydra import compose, initialize_config_dir  # noqa: E402

from pipeline.config import validate  # noqa: E402
from pipeline.sim import relay_explorer as rx  # noqa: E402
from pipeline.stages.relay_explorer import compute  # noqa: E402
from pipeline.stages.relay_explorer.schema import RelayExplorerConfig  # noqa: E402

CONF = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")


def paper_config() -> RelayExplorerConfig:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["experiment=paper"])
    return validate(RelayExplorerConfig, cfg.relay_explorer, "relay_explorer")


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--loop", type=int, default=20)
    args = ap.parse_args()
    cfg = paper_config()
    prm = compute.params(cfg)
    one = compute.disturbance(cfg, prm, 1, stream=compute.STREAM_RECORDED)
    rec_s = min(timed(lambda: rx.simulate(prm, one, 1, record=True)) for _ in range(3))
    bare_s = min(timed(lambda: rx.simulate(prm, one, 1)) for _ in range(3))
    print(f"paper run: {prm.horizon_s:g} s simulated, dt = {prm.dt:g} s, {prm.steps} steps")
    print(f"  recorded:   {rec_s:.3f} s wall -> real-time factor {prm.horizon_s / rec_s:.1f}x")
    print(f"  unrecorded: {bare_s:.3f} s wall -> real-time factor {prm.horizon_s / bare_s:.1f}x")

    batch = compute.disturbance(cfg, prm, args.draws, stream=compute.STREAM_MONTECARLO)
    batch_s = timed(lambda: rx.simulate(prm, batch, args.draws))
    singles = [compute.disturbance(cfg, prm, 1, stream=100 + i) for i in range(args.loop)]
    loop_s = timed(lambda: [rx.simulate(prm, d, 1) for d in singles])
    per_draw = loop_s / args.loop
    print(f"Monte Carlo, {args.draws} draws:")
    print(f"  one vectorised batch: {batch_s:.2f} s ({batch_s / args.draws * 1e3:.2f} ms per draw)")
    print(f"  one by one: {per_draw:.3f} s per draw (measured on {args.loop}) -> "
          f"{per_draw * args.draws:.1f} s for {args.draws}")
    print(f"  batch speed-up: {per_draw * args.draws / batch_s:.1f}x")

    variants = compute.one_at_a_time(cfg)
    shared = compute.select(one, [0] * len(variants))
    sens_s = timed(lambda: rx.simulate(compute.batched(prm, variants), shared, len(variants)))
    apart_s = timed(lambda: [rx.simulate(compute.batched(prm, [v]), one, 1) for v in variants])
    grid = compute.full_grid(cfg)
    grid_s = timed(lambda: rx.simulate(compute.batched(prm, grid), compute.select(one, [0] * len(grid)),
                                       len(grid)))
    print(f"sensitivity table, {len(variants)} variants: one batch {sens_s:.2f} s, "
          f"one by one {apart_s:.2f} s -> speed-up {apart_s / sens_s:.1f}x")
    print(f"calibration grid, {len(grid)} points in one batch: {grid_s:.2f} s "
          f"(one by one, est. {apart_s / len(variants) * len(grid):.0f} s)")


if __name__ == "__main__":
    main()
