"""Start-up cost of the CLI: a fully cached run, a config error and ``--cfg job``, each
beside a bare ``python -c "import hydra"`` measured in the same run (issue 13 goals:
cached <= 1.0 s, config error and --cfg job <= 0.6 s median wall on the 2-core machine).
"config error" repeats one command line (served from its own kept composition, as
``pipeline.fastrun`` keeps it); "new config error" gives the cached run's command line a
value no run has seen, every time (planned from the cached run's composition with the
value set: ``pipeline.overrides``).

    .venv/bin/python bench/bench_cli.py                       # smoke preset, temporary store
    .venv/bin/python bench/bench_cli.py --experiment paper --store data --outputs outputs
    .venv/bin/python bench/bench_cli.py --against /work/main  # this checkout beside another

The store is filled once (untimed) if it is not yet complete; every timed run must then
find all stages cached. The project's modules are byte-compiled once first (untimed, as
``pip install`` does for an installed package, and as Python itself does on the first
run unless ``PYTHONDONTWRITEBYTECODE`` is set; it writes ``__pycache__/`` in each checkout
timed): a rerun loads cached bytecode. ``--bytecode as-is`` times the checkouts and the
environment as they are instead: with ``PYTHONDONTWRITEBYTECODE=1`` and no
``__pycache__``, every run compiles every project module it imports, about 0.2 s of CPU
on the cached path. The output's second line says which. Commands run interleaved,
round by round, so that a change in the machine's load hits all of them alike; the
median CPU seconds (user + system) printed beside each wall median are much less
sensitive to the load. ``--against`` times the same commands of another checkout (with
its own ``.venv`` and outputs) in the same rounds, on the same store: keys follow the
code, so the two checkouts' entries live side by side.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOALS = {"cached run": 1.0, "config error": 0.6, "new config error": 0.6, "--cfg job": 0.6}
FRESH = itertools.count(time.time_ns() % 10**12)  # "{fresh}": a value no run has seen


def _cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _wall(cmd: list[str], expect: int, cwd: Path = ROOT) -> tuple[float, float]:
    """(wall, CPU) seconds of one run of ``cmd`` (CPU: user + system of the process and its
    children, which a loaded machine inflates far less than the wall time)."""
    t0, c0 = time.perf_counter(), _cpu()
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    if res.returncode != expect:
        raise SystemExit(f"{' '.join(cmd)}: exit {res.returncode} (expected {expect})\n{res.stderr[-2000:]}")
    return wall, cpu


PACKAGES = ("pipeline", "models")  # the project's packages (pyproject.toml)
# run by the checkout's python: "<modules whose .pyc matches the source>/<modules>"
CURRENT_BYTECODE = """
import importlib.util as u, pathlib, sys
src = [p for d in sys.argv[1:] for p in pathlib.Path(d).rglob("*.py")]
def current(p):
    pyc = pathlib.Path(u.cache_from_source(str(p)))
    head, st = pyc.read_bytes()[:16] if pyc.is_file() else b"", p.stat()
    return head == u.MAGIC_NUMBER + bytes(4) + (int(st.st_mtime) & 0xFFFFFFFF).to_bytes(4, "little") \
        + (st.st_size & 0xFFFFFFFF).to_bytes(4, "little")
print(f"{sum(map(current, src))}/{len(src)}")
"""


def _bytecode(checkout: Path, py: str, compile_: bool) -> str:
    """Byte-compile the project's packages of ``checkout`` if ``compile_``; say how many of
    their modules have current bytecode."""
    if compile_:
        _wall([py, "-m", "compileall", "-q", *PACKAGES], 0, checkout)
    res = subprocess.run([py, "-c", CURRENT_BYTECODE, *PACKAGES], cwd=checkout, capture_output=True,
                         text=True, check=True)
    return res.stdout.strip()


def _all_cached(outputs: Path) -> bool:
    records = sorted(outputs.glob("runs/*/*/stages.json"), key=lambda p: p.stat().st_mtime)
    return bool(records) and not any(not r["cached"] for r in json.loads(records[-1].read_text()).values())


def _commands(checkout: Path, py: str, experiment: str, data: Path, outputs: Path
              ) -> dict[str, tuple[list[str], int, Path]]:
    """The timed commands of one checkout, after filling its store (untimed)."""
    run = [py, "-m", "pipeline", f"experiment={experiment}", f"paths.data={data}", f"paths.outputs={outputs}"]
    _wall(run, 0, checkout)  # fill the store (or find it full)
    _wall(run, 0, checkout)
    if not _all_cached(outputs):
        raise SystemExit(f"{checkout}: the second run still computed stages: not a cached run")
    return {
        "python -c pass": ([py, "-c", "pass"], 0, checkout),
        'python -c "import hydra"': ([py, "-c", "import hydra"], 0, checkout),
        "cached run": (run, 0, checkout),
        "config error": ([*run, "relay_explorer.dt=-1"], 2, checkout),
        "new config error": ([*run, "relay_explorer.dt=-{fresh}"], 2, checkout),
        "--cfg job": ([*run, "--cfg", "job"], 0, checkout),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="smoke")
    ap.add_argument("--store", type=Path, help="paths.data (default: a temporary store)")
    ap.add_argument("--outputs", type=Path, help="paths.outputs (default: a temporary dir)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--against", type=Path, help="another checkout (with a .venv) to time beside this one")
    ap.add_argument("--bytecode", choices=("compiled", "as-is"), default="compiled",
                    help="compiled: byte-compile the project first (a rerun's state); as-is: as found")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-cli-"))
    data, outputs = (args.store or tmp / "data").resolve(), (args.outputs or tmp / "outputs").resolve()
    checkouts = {"": _commands(ROOT, sys.executable, args.experiment, data, outputs)}
    if args.against:
        other = args.against.resolve()
        checkouts[f" [{other.name}]"] = _commands(other, str(other / ".venv" / "bin" / "python"),
                                                  args.experiment, data, tmp / "other-outputs")
    compiled = {label: _bytecode(cmds["cached run"][2], cmds["cached run"][0][0], args.bytecode == "compiled")
                for label, cmds in checkouts.items()}
    commands = {name + label: spec for label, specs in checkouts.items() for name, spec in specs.items()}
    walls: dict[str, list[float]] = {name: [] for name in commands}
    cpus: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(args.rounds):
        for name, (cmd, expect, cwd) in commands.items():
            wall, cpu = _wall([a.replace("{fresh}", str(next(FRESH))) for a in cmd], expect, cwd)
            walls[name].append(wall)
            cpus[name].append(cpu)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"{args.experiment} preset, {args.rounds} rounds, {os.cpu_count()} CPUs, load average {load}")
    bytecode = ", ".join(f"{n}{label}" for label, n in compiled.items())
    print(f"bytecode ({args.bytecode}): project modules with current bytecode {bytecode}; "
          f"PYTHONDONTWRITEBYTECODE={os.environ.get('PYTHONDONTWRITEBYTECODE', '(unset)')}")
    print(f"{'command':36s} {'median_s':>9s} {'min_s':>7s} {'max_s':>7s} {'x hydra':>8s} {'cpu_s':>6s}  goal")
    for label in checkouts:
        hydra = statistics.median(walls['python -c "import hydra"' + label])
        for name in checkouts[label]:
            values = walls[name + label]
            goal, median = GOALS.get(name) if not label else None, statistics.median(values)
            verdict = "" if goal is None else f"<= {goal:.1f} s: {'met' if median <= goal else 'NOT met'}"
            spread = f"{min(values):7.3f} {max(values):7.3f}"
            cpu = statistics.median(cpus[name + label])
            print(f"{name + label:36s} {median:9.3f} {spread} {median / hydra:8.2f} {cpu:6.2f}  {verdict}")


if __name__ == "__main__":
    main()
