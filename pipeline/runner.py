"""Resolve a target into the stage graph and run it through the store (imperative shell).

Light on purpose: a fully cached run goes through here, the store, the tracker's record
check and the report's publishing without importing torch, pandas, matplotlib or mlflow
(stages import those inside the functions that compute or render).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline import console, provenance, references
from pipeline import runtime as rt
from pipeline.codehash import PACKAGES, RACY_NS, ROOT, module_file
from pipeline.config import RunConfig, is_config, to_plain, validate, validate_run
from pipeline.errors import ConfigError
from pipeline.provenance import Invocation
from pipeline.stage import NoTracking, Stage, StageContext, registry, resolve
from pipeline.store import Result, Store, stage_key
from pipeline.tracking import Tracker, TrackingConfig

if TYPE_CHECKING:
    from omegaconf import DictConfig

log = logging.getLogger("dwell")

RUN_RECORD = "stages.json"  # in the Hydra run dir of a run that finished
JOB_ERROR = "error.json"  # in the job dir of a multirun job that failed: exit_code, error


@dataclass(frozen=True)
class Plan:
    """A validated run: stages in dependency order with their schema objects, and the
    top-level keys (``top.paths``: resolved once, not at every use)."""

    top: RunConfig
    order: list[str]
    configs: dict[str, Any]
    inputs: dict[str, tuple[str, ...]]
    runtime: rt.Runtime
    tracking: TrackingConfig
    forced: frozenset[str]


# plans that the run-start check (pipeline.callbacks.RunCheck) made before Hydra's job
# machinery, by the run dir they are for: that run's job uses its plan
PLANNED: dict[str, Plan] = {}


class _StageCode:
    """Stage code hashes (``Stage.code``, ``Stage.report_code``) kept across processes in
    ``pipeline/__pycache__/`` while no source file of the project's packages changed (the
    set of files, their sizes and modification times; nothing is kept while a file was
    modified within the last seconds): walking every stage's import closure again is
    most of the work of a fully cached run. A hash is kept by every attribute its method
    reads, and only where those are project modules or their functions (a stage of a
    test file is hashed every time)."""

    def __init__(self) -> None:
        self.stamp: str | None = None
        self.hashes: dict[str, str] | None = None
        self.dirty = False

    @staticmethod
    def file() -> Path:
        return ROOT / "pipeline" / "__pycache__" / "dwell-stagecode.json"

    @staticmethod
    def _stamp() -> str | None:
        digest = hashlib.sha256(sys.version.encode())
        now = time.time_ns()
        for package in PACKAGES:
            for base, dirs, names in os.walk(ROOT / package):
                dirs[:] = sorted(d for d in dirs if d != "__pycache__")
                for name in sorted(n for n in names if n.endswith(".py")):
                    st = os.stat(os.path.join(base, name))
                    if now - st.st_mtime_ns < RACY_NS:
                        return None
                    digest.update(f"{base}/{name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        return digest.hexdigest()

    @staticmethod
    def _name(ref: Any) -> str | None:
        """``module:function`` of a code reference (a string or a callable) of a project
        module; None for anything else."""
        if not isinstance(ref, str):
            ref = f"{getattr(ref, '__module__', '')}:{getattr(ref, '__qualname__', '')}"
        name: str = ref
        return name if module_file(name.partition(":")[0]) else None

    def _get(self, kind: str, refs: tuple[Any, ...], compute: Callable[[], str]) -> str:
        names = [self._name(r) for r in refs]
        if None in names:
            return compute()
        if self.hashes is None:
            self.stamp = self._stamp()
            try:
                kept = json.loads(self.file().read_text())
            except (OSError, ValueError):
                kept = {}
            self.hashes = kept.get("hashes", {}) if self.stamp and kept.get("stamp") == self.stamp else {}
        key = "|".join((kind, *names))
        if key not in self.hashes:
            self.hashes[key] = compute()
            self.dirty = True
        return self.hashes[key]

    def code(self, stage: Stage) -> str:
        return self._get("code", (stage.run, stage.schema.__module__), stage.code)

    def report_code(self, stage: Stage, renderer: Any) -> str:
        return self._get("report", (stage.report, stage.schema.__module__, renderer),
                         lambda: stage.report_code(renderer))

    def save(self) -> None:
        if not (self.dirty and self.stamp):
            return
        self.dirty = False
        target = self.file()
        try:
            target.parent.mkdir(exist_ok=True)
            tmp = target.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"stamp": self.stamp, "hashes": self.hashes}))
            os.replace(tmp, target)
        except OSError:  # a read-only checkout: hash again next time
            pass


_STAGE_CODE = _StageCode()


def stage_inputs(stage: Stage, cfg: Any) -> tuple[str, ...]:
    """A stage's inputs; a callable ``inputs`` is evaluated on its validated config."""
    return tuple(stage.inputs(cfg)) if callable(stage.inputs) else tuple(stage.inputs)


def _as_list(value: Any) -> list[str]:
    if isinstance(value, Sequence) and not isinstance(value, str):  # a ListConfig too
        return [str(v) for v in value]
    return [str(value)]


def _validate_stage(schema: type, node: Any, key: str, tree: references.Unresolved | None, raw: Any) -> Any:
    """``validate(..., memo=True)`` of a stage config, on the node resolved without
    OmegaConf's grammar where it is all references (:mod:`pipeline.references`, looked up
    in ``tree``). A rejected value is validated again on the node itself, whose message
    names the source key of an interpolated value. A plain, resolved node (no ``tree``)
    has its unresolved tree in ``raw``."""
    if tree is None:
        return validate(schema, node, key, memo=True, raw=raw)
    plain = references.resolved(node, tree) if is_config(node) else None
    if plain is None:
        return validate(schema, node, key, memo=True)
    try:
        return validate(schema, plain, key, memo=True)
    except ConfigError:
        return validate(schema, node, key, memo=True)


def plan(cfg: DictConfig | Mapping[str, Any], stages: Mapping[str, Stage],
         raw: Mapping[str, Any] | None = None) -> Plan:
    """Validate ``target``, every needed stage config, ``force``, ``runtime`` and
    ``tracking``; no side effects. ``cfg`` may hold Hydra's node (a run's start). With
    ``raw`` (the unresolved tree, as plain containers), ``cfg`` is its resolved copy
    (:func:`references.resolved_tree`): nothing imports OmegaConf."""
    top = validate_run(cfg, stages, ignore=("hydra",), raw=raw)
    order: list[str] = []
    configs: dict[str, Any] = {}
    inputs: dict[str, tuple[str, ...]] = {}
    visiting: set[str] = set()
    tree = references.Unresolved(cfg) if raw is None else None
    unresolved = raw or {}

    def visit(name: str, via: str) -> None:
        if name in order:
            return
        if name not in stages:
            raise ConfigError(f"{via}: unknown stage {name!r} (known: {', '.join(sorted(stages))})")
        if name in visiting:
            raise ConfigError(f"{via}: stage graph has a cycle through {name!r}")
        visiting.add(name)
        configs[name] = _validate_stage(stages[name].schema, cfg.get(name), name, tree, unresolved.get(name))
        inputs[name] = stage_inputs(stages[name], configs[name])
        for dep in inputs[name]:
            visit(dep, f"{name}.inputs")
        visiting.discard(name)
        order.append(name)

    for target in _as_list(top.target):
        visit(target, "target")
    force = top.force
    if isinstance(force, bool):
        forced = frozenset(order if force else ())
    else:
        for name in _as_list(force):
            if name not in stages:
                raise ConfigError(f"force: unknown stage {name!r} (known: {', '.join(sorted(stages))})")
        forced = frozenset(_as_list(force))
    runtime = validate(rt.RuntimeConfig, cfg.get("runtime", {}), "runtime", raw=unresolved.get("runtime"))
    runtime = rt.resolve(runtime)
    tracking = validate(TrackingConfig, cfg.get("tracking", {}), "tracking", raw=unresolved.get("tracking"))
    return Plan(top, order, configs, inputs, runtime, tracking, forced)


@contextlib.contextmanager
def exit_on_config_error() -> Iterator[None]:
    """A config error raised inside is one line on stderr and exit 2 (for the run-start
    checks, which come before the job's own error handling)."""
    try:
        yield
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)


def store_forced(stage: Stage, name: str, inputs: Sequence[str], forced: frozenset[str]) -> bool:
    """Whether the store recomputes ``name``: it was named in ``force``, or it renders the
    report sections of a stage that was (so that ``force=[x]`` re-renders x's section)."""
    return name in forced or (stage.consumes_reports and bool(forced.intersection(inputs)))


def publish(src: Path, dest: Path, finalize=None) -> Path:
    """Replace ``dest`` by a copy of ``src`` completed by ``finalize(copy)``. Readers never
    see a half-written tree; parallel jobs publishing to one place take turns (the last one
    wins); leftovers of a killed publisher are removed. Directories get the umask's mode."""
    from filelock import FileLock

    dest.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(dest.parent / f".{dest.name}.lock")):
        for leftover in dest.parent.glob(f".{dest.name}.tmp-*"):  # we hold the lock: a dead publisher's
            shutil.rmtree(leftover, ignore_errors=True)
        tmp = dest.with_name(f".{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
        old = dest.with_name(f".{dest.name}.old")
        try:
            shutil.copytree(src, tmp, copy_function=shutil.copyfile)
            mode = 0o777 & ~_umask()  # not the store entry's mode (a temporary dir's 0700)
            for d in [tmp, *(p for p in tmp.rglob("*") if p.is_dir())]:
                d.chmod(mode)
            if finalize is not None:
                finalize(tmp)
            shutil.rmtree(old, ignore_errors=True)
            if dest.exists():
                dest.rename(old)
            tmp.rename(dest)
            shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return dest


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_run_record(results: Mapping[str, Result], path: Path) -> None:
    """Per-stage key, cached flag, wall time and metrics of one run (read by the sweep
    summary and by CI's cache checks)."""
    record = {name: {"key": r.key, "cached": r.cached, "wall_s": r.wall_s,
                     "metrics": dict(r.manifest.get("metrics", {}))} for name, r in results.items()}
    path.write_text(json.dumps(record, indent=2, sort_keys=True))


def timing_table(results: Sequence[Result]) -> str:
    """The per-stage table printed at the end of every run."""
    rows = [("stage", "status", "wall_s", "key")]
    rows += [(r.stage, "cached" if r.cached else "computed", f"{r.wall_s:.2f}", r.key) for r in results]
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _iso(t: float | None) -> str | None:
    return None if t is None else datetime.fromtimestamp(t, UTC).isoformat(timespec="seconds")


def run_provenance(inv: Invocation, results: Mapping[str, Result], runtime: rt.Runtime,
                   report: str) -> dict[str, Any]:
    """What produced a published report: commit, date, overrides, each stage's key and
    status (with when its artifact was computed), package versions, machine."""
    git = provenance.git_state()
    return {
        "commit": git["commit"], "dirty": git["dirty"], "date": _iso(time.time()),
        "experiment": inv.experiment, "report": report, "overrides": list(inv.overrides),
        "result_overrides": provenance.result_overrides(inv.overrides),
        "run_dir": str(inv.run_dir) if inv.run_dir else None,
        "stages": [{"stage": r.stage, "key": r.key, "status": "cached" if r.cached else "computed",
                    "wall_s": round(float(r.manifest.get("wall_s", r.wall_s)), 3),
                    "computed_at": _iso(r.manifest.get("end_time"))} for r in results.values()],
        "versions": provenance.versions(), "machine": provenance.machine(), "runtime": asdict(runtime),
    }


def run(cfg: DictConfig, experiment: str, invocation: Invocation | None = None) -> dict[str, Result]:
    """Run ``cfg.target`` and its inputs; return each stage's store result. Prints the
    timing table and where the report is."""
    inv = invocation or Invocation(experiment)
    stages = registry()
    p = PLANNED.pop(str(inv.run_dir), None) if inv.run_dir else None
    p = p or plan(cfg, stages)
    paths = p.top.paths
    store = Store(paths.data, verify=p.top.verify)
    tracker = Tracker(p.tracking, paths.outputs, paths.data, inv)
    results: dict[str, Result] = {}
    published: Path | None = None
    try:
        for name in p.order:
            stage = stages[name]
            results[name] = _run_stage(stage, stages, p, store, tracker, results, experiment)
            if stage.publish_to:
                report = provenance.report_name(experiment, inv.overrides)
                facts = run_provenance(inv, results, p.runtime, report)
                finish = resolve(stage.finalize) if stage.finalize else None
                published = publish(results[name].path, Path(paths.outputs) / stage.publish_to / report,
                                    (lambda tree, f=finish, facts=facts: f(tree, facts)) if finish else None)
    except BaseException:
        tracker.finish(failed=True)
        raise
    tracker.finish(report=published)
    print(timing_table(list(results.values())), flush=True)
    if published is not None:
        print(f"report: {published / 'report.md'}", flush=True)
    return results


def _run_stage(stage: Stage, stages: Mapping[str, Stage], p: Plan, store: Store, tracker: Tracker,
               results: Mapping[str, Result], experiment: str) -> Result:
    name = stage.name
    config = to_plain(p.configs[name])
    input_keys = {d: results[d].key + (f"/r{stages[d].report_version}/"
                                       f"{_STAGE_CODE.report_code(stages[d], stage.run)}"
                                       if stage.consumes_reports else "")
                  for d in p.inputs[name]}
    code = _STAGE_CODE.code(stage)
    _STAGE_CODE.save()
    key = stage_key(name, config, input_keys, f"{stage.version}/{code}")
    record = {"config": config, "inputs": input_keys, "version": stage.version, "code": code,
              "versions": provenance.versions(), "experiment": experiment}
    stage_log = log.getChild(name)
    handle = None

    def compute(tmp: Path) -> Mapping[str, Any]:
        nonlocal handle
        handle = tracker.start_stage(name, key, config, input_keys, stage.description)
        stage_log.info("computing (key %s)", key)
        ctx = StageContext(out=tmp, inputs={d: results[d].path for d in p.inputs[name]}, log=stage_log,
                           progress=console.progress(name, stage_log), store=store, runtime=p.runtime,
                           tracking=handle or NoTracking(), forced=p.forced)
        return stage.compute(p.configs[name], ctx)

    force = store_forced(stage, name, p.inputs[name], p.forced)
    # a hit's check is remembered for get_or_compute's own
    if force or store.problem(name, key, store.verify) is not None:
        tracker.connect()  # import mlflow and open its DB before the stage's clock starts
    try:
        res = store.get_or_compute(name, key, record, compute, force=force,
                                   inputs=[results[d] for d in p.inputs[name]])
    except BaseException as err:
        tracker.end_stage(handle, name, key, None, error=err)
        raise
    if res.cached:
        tracker.cached_stage(name, key, res.manifest, stage.description)
        stage_log.debug("cached (key %s)", key)
    else:
        tracker.end_stage(handle, name, key, res.manifest)
        stage_log.info("computed in %.1f s (key %s)", res.wall_s, key)
    return res


def remove_run_dir(path: Path, outputs: Path, existed: set[Path]) -> None:
    """Undo Hydra's run dir of a rejected run: delete ``path`` and then each parent up to
    ``outputs`` that this run created and left empty. A directory that existed before the
    run (a user's ``paths.outputs``, a mount point) is never removed."""
    path, outputs = path.resolve(), outputs.resolve()
    if path in existed or (outputs != path and outputs not in path.parents):
        return
    shutil.rmtree(path, ignore_errors=True)
    for parent in path.parents:
        if parent in existed or (parent != outputs and outputs not in parent.parents):
            break
        try:
            parent.rmdir()  # only if empty
        except OSError:
            break


def existing_dirs(path: Path) -> set[Path]:
    """``path`` and its ancestors that exist now (resolved)."""
    path = Path(os.path.abspath(path))
    return {p for p in [path, *path.parents] if p.is_dir()}
