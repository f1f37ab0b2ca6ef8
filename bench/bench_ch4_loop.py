"""Speed of chapter 4: the batched closed loop and the ``adaptive`` stage's computation.

1. Fast timescale only (``pipeline.sim.adaptive``, no retraining, one core): CPU
   microseconds per step and the real-time factor for the three cases of one seed
   (batch 3) and for cases x 10 seeds (batch 30), side by side.
2. The stage's computation (``compute.simulate``: the batched loop with its 60 LM
   retrainings, 10 seeds x 3 cases, the default design of the paper preset) from the same
   DNN1 networks (a ``drift_pretrain`` artifact folder, computed through the store if not
   given), ``runtime.workers`` = 2, each run in a fresh process; with ``--against DIR`` the
   same computation by another checkout's code, interleaved round by round. Prints wall
   and CPU seconds and a digest of Table 4-1's per-seed rows (equal digests: identical
   results). Goal: the stage <= 60 s wall on the 2-core machine. The machine is shared: the
   load average is printed beside every number; compare only numbers of one run.

    .venv/bin/python bench/bench_ch4_loop.py [--loop-only] [--rounds N] [--against DIR] [--pretrain DIR]
        [--set KEY=VALUE ...]   # also this checkout with these overrides, in the same rounds
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from models.drift import Scaling, init_net, output_weights
from pipeline.sim import adaptive as sim
from pipeline.sim.vdp import THETA, drift

ACTS = ["tansig", "logsig", "tansig", "linear"]
ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"


def loop_cpu(batch: int, dt: float = 0.002, horizon: float = 20.0, sample_dt: float = 0.01) -> float:
    """CPU seconds per step of the loop without retraining."""
    nets = [
        init_net(
            np.random.default_rng(c),
            2,
            [10, 5, 8, 2],
            ACTS,
            Scaling(np.full(2, -8.0), np.full(2, 8.0)),
            Scaling(np.full(2, -400.0), np.full(2, 400.0)),
        )
        for c in range(batch)
    ]
    sps = int(round(sample_dt / dt))
    steps = int(round(horizon / sample_dt)) * sps
    xd, xd_dot = sim.desired(np.arange(steps + 1) * dt, 5.0, 1.0)
    state = sim.LoopState(
        np.tile([-5.0, 8.0], (batch, 1)),
        np.stack([output_weights(n) for n in nets]),
        np.tile([6.0, 6.0], (batch, 1)),
    )
    gains = sim.Gains(75.0, 0.05, 500.0, np.array([0.1, 0.05]), 0.1)
    cpu = time.process_time()
    sim.closed_loop(
        nets,
        state,
        lambda x, out: drift(x, 10.0, out),
        THETA,
        gains,
        xd,
        xd_dot,
        dt,
        sps,
        sim.Policy(period_rows=10**9, count=0),
        lambda requests: [],
    )
    return (time.process_time() - cpu) / steps


# one computation of the stage in a fresh process (cwd: the checkout whose code runs)
STAGE = """
import hashlib, json, logging, sys, time
from pathlib import Path
from hydra import compose, initialize_config_dir
from pipeline.config import validate
from pipeline.stage import StageContext
from pipeline.stages.adaptive import compute
from pipeline.stages.adaptive.evaluate import dnn_rows
from pipeline.stages.adaptive.schema import AdaptiveConfig
with initialize_config_dir(config_dir=str(Path('conf').resolve()), version_base=None):
    cfg = validate(AdaptiveConfig, compose('config', overrides=sys.argv[3:]).adaptive, 'adaptive')
runs = compute.runs_of(cfg)
nets = compute.load_nets(Path(sys.argv[1]), runs)
ctx = StageContext(out=Path('.'), inputs={}, log=logging.getLogger('bench'),
                   progress=lambda it=None, **kw: it)
t0, c0 = time.perf_counter(), time.process_time()
log, done, final, xd = compute.simulate(cfg, nets, ctx, int(sys.argv[2]))
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
rows = json.dumps(dnn_rows(log, done, runs, cfg.evaluation.settle_s), sort_keys=True)
lm = sum(r.info['cpu_s'] for r in done)
digest = hashlib.sha256(rows.encode()).hexdigest()[:12]
print(json.dumps({'wall': wall, 'main_cpu': cpu, 'lm_cpu': lm, 'digest': digest}))
"""


def pretrain_dir(data: str) -> Path:
    """The paper preset's ``drift_pretrain`` artifacts (from the store, computed if absent)."""
    from hydra import compose, initialize_config_dir

    from pipeline.runner import run

    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("config", overrides=["target=drift_pretrain", "tracking=none", f"paths.data={data}"])
    with contextlib.redirect_stdout(sys.stderr):
        return run(cfg, "paper")["drift_pretrain"].path


def stage_once(checkout: Path, pretrain: Path, workers: int, overrides: list[str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    res = subprocess.run([sys.executable, "-c", STAGE, str(pretrain), str(workers), *overrides], cwd=checkout,
                         env=env, capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"{checkout}: exit {res.returncode}\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--loop-only", action="store_true")
    ap.add_argument("--data", default="data", help="the stage store (drift_pretrain is reused)")
    ap.add_argument("--pretrain", type=Path, default=None, help="a drift_pretrain artifact folder")
    ap.add_argument("--against", type=Path, default=None, help="another checkout, timed in the same rounds")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="Hydra overrides for this checkout only (e.g. its other designs)")
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print("fast timescale, (4-8)-(4-10), dt = 2 ms, one core (CPU time)")
    with threadpool_limits(1, user_api="blas"):
        per_step = {b: loop_cpu(b) for b in (3, 30)}
    for b, s in per_step.items():
        print(
            f"  batch {b:2d} ({b // 3:2d} seed(s) x 3 cases): {s * 1e6:6.1f} CPU-us/step, 100 s loop "
            f"{s * 5e4:5.1f} CPU-s, real-time factor {100 * b / (s * 5e4):6.1f} run-s per CPU-s"
        )
    print(f"  batch 30 vs 10 x batch 3: {10 * per_step[3] / per_step[30]:.1f}x less CPU per run")
    if args.loop_only:
        return
    pretrain = (args.pretrain or pretrain_dir(args.data)).resolve()
    checkouts = {"this checkout": (ROOT, []), **({f"this checkout {' '.join(args.set)}": (ROOT, args.set)}
                                                  if args.set else {}),
                 **({f"against {args.against}": (args.against, [])} if args.against else {})}
    print(f"stage adaptive's computation, paper preset (10 seeds x 3 cases, 100 s, 60 retrainings), "
          f"runtime.workers={args.workers}, goal <= 60 s wall; DNN1 from {pretrain}")
    for i in range(args.rounds):
        for name, (checkout, overrides) in checkouts.items():
            load = os.getloadavg()[0]
            r = stage_once(checkout, pretrain, args.workers, overrides)
            print(f"  round {i + 1} {name}: wall {r['wall']:6.1f} s (load {load:.1f}), main-process CPU "
                  f"{r['main_cpu']:5.1f} s, LM CPU {r['lm_cpu']:5.1f} s, results {r['digest']}", flush=True)


if __name__ == "__main__":
    main()
