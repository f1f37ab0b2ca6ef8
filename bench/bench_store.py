"""Start-up cost of store hit verification (issue 15), beside a cached rerun.

A cached run checks every hit before serving it (:meth:`pipeline.store.Store.problem`,
level ``quick``: sizes, the full sha256 of files up to 1 MiB, a sampled sha256 of larger
ones). This bench builds a paper-sized store (the file sizes below: a smoke store's,
measured on this branch, scaled to the paper preset's horizons, draws and frames;
random contents, written through the real store so the manifests are real), and times,
each in a fresh process (median of ``--repeat``):

- quick verification of every entry (what a fully cached paper run pays);
- full verification (``verify=full``), for reference;
- a cached rerun of ``python -m pipeline experiment=smoke`` on a small target, and the
  quick verification of its own store, so the share is measured in the same run.

Goals: quick verification of the paper-sized store <= 0.2 s, or <= 10 % of the cached
rerun. ``--store PATH`` measures an existing store (e.g. ``data/`` after
``make reproduce``) instead of the synthetic one. Timings are wall seconds on this
machine; the page cache is warm (files just written or read), as for a rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MB = 1 << 20
# stage -> {file: bytes} of a paper-preset store (see the module docstring)
PAPER_STORE = {
    "landmarks": {"images.npy": 10_000 * 96 * 96 * 3, "index.parquet": int(0.4 * MB),
                  "sequences.parquet": 9_000, "dataset.json": 1_500, "intrinsics.json": 400,
                  "metrics.json": 600},
    "localizer": {"predictions.parquet": int(1.2 * MB), "saliency.npz": int(2.5 * MB), "metrics.csv": 4_000,
                  "curves_atloc.csv": 3_000, "curves_posenet.csv": 3_000, "landmarks.csv": 200,
                  "timing.json": 300},
    "relay_explorer": {"trajectory.npz": int(2.4 * MB), "alternative.npz": int(2.4 * MB),
                       "montecarlo.parquet": 80_000, "checks.parquet": 12_000, "result.json": 6_000},
    "nonholonomic": {"trace.npz": int(1.4 * MB), "circle.npz": 500_000, "draws.parquet": 60_000,
                     "events.parquet": 20_000, "metrics.json": 3_000},
    "drift_data": {"data_A.npz": 500_000, "data_B.npz": 500_000},
    "drift_pretrain": {f"{kind}_{case}.npz": 20_000 for kind in ("net", "curve") for case in "ABC"},
    "adaptive": {"loop.npz": int(3.5 * MB), "pretrain_curve_A.npz": 20_000, "rmse.json": 800,
                 "retraining.json": 2_000, "theory.json": 3_000},
}
FIGURES = {"relay_explorer": 5, "nonholonomic": 6, "landmarks": 3, "localizer": 5, "adaptive": 8}
FIGURE_BYTES = {"png": 160_000, "pdf": 110_000}
TARGET = "[drift_data,drift_pretrain,adaptive,relay_explorer]"


def _sections() -> dict[str, dict[str, int]]:
    """Rendered report sections (figures and tables) and the report entry that copies them."""
    sections, report = {}, {"report.md": 60_000, "summary.json": 8_000, "theory_audit.csv": 20_000,
                            "paper_vs_ours.csv": 15_000}
    for stage, n in FIGURES.items():
        files = {f"figures/fig_{stage}_{i}.{ext}": size
                 for i in range(n) for ext, size in FIGURE_BYTES.items()}
        files.update({f"tables/table_{stage}.{ext}": 4_000 for ext in ("csv", "md")})
        files.update({"section.json": 3_000, "audit.csv": 3_000, "paper_vs_ours.csv": 2_000})
        sections[f"report_sections/{stage}"] = files
        report.update({k: v for k, v in files.items() if k.startswith(("figures/", "tables/"))})
    return {**sections, "report": report}


def build(root: Path) -> None:
    from pipeline.store import Store, stage_key

    rng = np.random.default_rng(0)
    store = Store(root)
    for stage, files in {**PAPER_STORE, **_sections()}.items():
        def write(out: Path, files=files) -> dict:
            for name, size in files.items():
                (out / name).parent.mkdir(parents=True, exist_ok=True)
                (out / name).write_bytes(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
            return {}
        store.get_or_compute(stage, stage_key(stage, {}, {}, "bench"), {}, write)


CHECK = """
import json, sys, time
from pathlib import Path
from pipeline.store import MANIFEST, Store
root, level = Path(sys.argv[1]), sys.argv[2]
entries = [m.parent for m in root.rglob(MANIFEST)  # complete entries: not quarantined, not a crash's .tmp-*
           if ".quarantine" not in m.parts and not m.parent.name.startswith(".")]
store = Store(root)
t0 = time.perf_counter()
bad = [e for e in entries if store.problem(e.parent.relative_to(root).as_posix(), e.name, level)]
print(json.dumps({"s": time.perf_counter() - t0, "entries": len(entries), "bad": len(bad)}))
"""


def verify_time(root: Path, level: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHECK, str(root), level], capture_output=True,
                         text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout)


def median_of(n: int, fn) -> tuple[float, float, float]:
    times = [fn() for _ in range(n)]
    return statistics.median(times), min(times), max(times)


def cli(tmp: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pipeline", "experiment=smoke", "tracking=none",
                    f"target={TARGET}", f"paths.data={tmp / 'data'}", f"paths.outputs={tmp / 'outputs'}"],
                   cwd=ROOT, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, help="an existing store to measure instead of the synthetic one")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory(prefix="bench-store-") as tmp:
        tmp = Path(tmp)
        store = args.store
        if store is None:
            store = tmp / "paper"
            build(store)
        files = [p for p in store.rglob("*") if p.is_file() and ".quarantine" not in p.parts]
        size = sum(p.stat().st_size for p in files)
        name = store if args.store else "(synthetic, paper-sized)"
        print(f"store {name}: {len(files)} files, {size / MB:.0f} MiB")
        quick = median_of(args.repeat, lambda: verify_time(store, "quick")["s"])
        full = median_of(max(1, args.repeat // 2), lambda: verify_time(store, "full")["s"])
        print(f"  hit verification, quick (every cached run): {quick[0]:.3f} s median "
              f"({quick[1]:.3f}-{quick[2]:.3f}), goal <= 0.2 s")
        print(f"  hit verification, full (verify=full):       {full[0]:.3f} s median")
        cli(tmp / "smoke")  # build the smoke store
        rerun = median_of(3, lambda: cli(tmp / "smoke"))
        own = median_of(args.repeat, lambda: verify_time(tmp / "smoke" / "data", "quick")["s"])
        print(f"cached rerun `python -m pipeline experiment=smoke target={TARGET}`: "
              f"{rerun[0]:.2f} s median ({rerun[1]:.2f}-{rerun[2]:.2f})")
        print(f"  of which quick verification of its own store: {own[0]:.3f} s "
              f"({100 * own[0] / rerun[0]:.1f} %)")
        print(f"paper-sized verification / cached rerun: {100 * quick[0] / rerun[0]:.1f} %, goal <= 10 %")


if __name__ == "__main__":
    main()
