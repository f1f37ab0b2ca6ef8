"""The stage contract: how an experiment step declares itself to the pipeline.

A stage is a pure-ish function ``run(cfg, ctx) -> metrics`` that writes its artifacts
into ``ctx.out``. It is declared once with :func:`register`, naming its config schema
(a dataclass) and the stages whose artifacts it consumes. Its cache key covers the
source of the code behind ``run`` (:meth:`Stage.code`: its module, its schema's module
and every project module they import, :mod:`pipeline.codehash`), so an edit recomputes
it by itself; ``version`` is only a manual bump (e.g. for a change in a data file the
code reads).

A stage may also contribute a :class:`Section` to the report through ``report``.
Everything here is free of Hydra and of the store; the shell (``pipeline.runner``)
wires the pieces together.

Layout of a stage (so that planning a run, and a fully cached run, import no heavy
library): ``pipeline/stages/<name>/__init__.py`` registers the :class:`Stage` and imports
only its ``schema`` module (dataclasses, stdlib, :mod:`pipeline.config`); ``run`` and
``report`` are given as ``"module:function"`` references to ``compute.py`` (schema +
run, returning artifacts) and ``present.py`` (tables, figures, prose), imported only when
the runner calls them. A small stage may be one module whose heavy imports live inside
its functions.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.codehash import code_hash

if TYPE_CHECKING:
    import pandas as pd

    from pipeline.runtime import Runtime

AUDIT_COLUMNS = ("check", "equation", "value", "requirement", "holds", "note")
# optional audit column and its default: True where a row cannot fail (a value taken from
# the run itself, a sign fixed by the schema); such rows do not count as failing checks
AUDIT_DEFAULTS = {"by_construction": False}
PAPER_VS_OURS_COLUMNS = ("quantity", "paper", "ours")
# how "ours" was obtained: measured (the run produced it), input (a value we imposed,
# echoed back) or calibrated (free parameters were fitted to make it match the paper)
PAPER_VS_OURS_DEFAULTS = {"kind": "measured"}
PAPER_VS_OURS_KINDS = ("measured", "input", "calibrated")


@dataclass(frozen=True)
class NoTracking:
    """The stage's handle on its tracking run when tracking is off.

    The tracker hands a running stage an object of this shape: ``uri`` and ``run_id``
    name the MLflow run opened for the stage (both None when tracking is off), so that a
    training loop, also one in a worker process, can log into it (e.g. Lightning's
    ``MLFlowLogger(tracking_uri=uri, run_id=run_id)``); ``log_metrics`` logs step
    metrics (training curves) from the stage's own process.
    """

    uri: str | None = None
    run_id: str | None = None

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        return None


@dataclass(frozen=True)
class StageContext:
    """What a running stage may touch.

    ``out`` is an empty temporary directory that becomes the stage's artifact directory
    when ``run`` returns; ``inputs`` maps each consumed stage's name to its artifact
    directory; ``progress`` wraps an iterable (or ``total=``) in a progress bar.
    ``store`` (a :class:`pipeline.store.Store`, None outside the runner) lets a stage
    cache sub-artifacts of its own, as the report does for each chapter's section.
    ``runtime`` holds the execution settings (workers, threads, device, inference
    batch): they may change how fast a stage runs, never what it writes, so they are
    outside every cache key (:mod:`pipeline.runtime`). ``tracking`` is the stage's
    tracking run (:class:`NoTracking` describes the interface). ``forced`` names the
    stages the run was told to recompute (``force=``), so that a stage caching
    sub-artifacts of its own (the report's sections) recomputes them too.
    """

    out: Path
    inputs: Mapping[str, Path]
    log: logging.Logger
    progress: Callable[..., Any]
    store: Any = None
    runtime: Runtime | None = None
    tracking: Any = NoTracking()
    forced: frozenset[str] = frozenset()


@dataclass
class Section:
    """A stage's contribution to ``outputs/reports/<experiment>/``.

    ``tables`` and ``figures`` are ordered mappings from the results-contract file name
    (without extension, e.g. ``"table_2_1"`` or ``"fig_2_3"``) to a DataFrame or a
    matplotlib Figure. ``audit`` rows use :data:`AUDIT_COLUMNS`; ``paper_vs_ours`` rows
    use :data:`PAPER_VS_OURS_COLUMNS` (the report adds abs_diff and rel_diff).
    ``markdown`` is the narrative placed before the tables; ``captions`` maps a table or
    figure name to a one-line caption. ``deviations`` names the docs/deviations/*.md
    files that apply. ``order`` places a section among others of the same chapter
    (ascending).
    """

    chapter: int
    title: str
    order: int = 0
    markdown: str = ""
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    figures: dict[str, Any] = field(default_factory=dict)
    captions: dict[str, str] = field(default_factory=dict)
    audit: pd.DataFrame | None = None
    paper_vs_ours: pd.DataFrame | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    deviations: tuple[str, ...] = ()


RunFn = Callable[[Any, StageContext], Mapping[str, float]]
# report(cfg, artifact_dir, paper_values) -> Section; cfg is the stage's schema object
ReportFn = Callable[[Any, Path, Mapping[str, Any]], Section]


def resolve(ref: Callable[..., Any] | str) -> Callable[..., Any]:
    """A callable, or the function a ``"package.module:function"`` reference names
    (imported on first use)."""
    if callable(ref):
        return ref
    module, _, attr = ref.partition(":")
    if not attr:
        raise ValueError(f"stage function reference {ref!r} is not of the form 'module:function'")
    return getattr(importlib.import_module(module), attr)


@dataclass(frozen=True)
class Stage:
    """A declared stage. ``schema`` is the dataclass its config node must satisfy."""

    name: str
    schema: type
    run: RunFn | str
    # the consumed stages; a callable gets the validated config (the report uses this)
    inputs: tuple[str, ...] | Callable[[Any], Iterable[str]] = ()
    # manual bump on top of the code hash (e.g. a change in a data file the code reads)
    version: str = "1"
    report: ReportFn | str | None = None
    # manual bump of the report section (its key already covers the presentation code)
    report_version: str = "1"
    # the report stage: its key also covers each input's report section code and version
    consumes_reports: bool = False
    # copy the artifact to outputs/<publish_to>/<name>/ after every run (hit or not), where
    # name is the experiment (+ a hash of the result-changing overrides); ``finalize``
    # (tree, provenance) completes the copy before it is published
    publish_to: str | None = None
    finalize: Callable[[Path, Mapping[str, Any]], None] | str | None = None
    description: str = ""

    def code(self) -> str:
        """Hash of the code behind ``run``: its module, the schema's module and every
        project module they import (package ``__init__`` files included)."""
        return code_hash([self.run, self.schema.__module__])

    def report_code(self, renderer: Callable[..., Any] | str) -> str:
        """Hash of the code behind this stage's report section as ``renderer`` (the
        report stage's ``run``) draws it: presentation, schema and report modules."""
        return code_hash([self.report, self.schema.__module__, renderer])

    def compute(self, cfg: Any, ctx: StageContext) -> Mapping[str, float]:
        """Run the stage (importing its compute module on first use)."""
        return resolve(self.run)(cfg, ctx)

    def section(self, cfg: Any, artifact: Path, paper: Mapping[str, Any]) -> Section:
        """The stage's report section (importing its presentation module on first use)."""
        if self.report is None:
            raise ValueError(f"stage {self.name!r} has no report section")
        return resolve(self.report)(cfg, artifact, paper)


_REGISTRY: dict[str, Stage] = {}


def register(stage: Stage) -> Stage:
    """Add ``stage`` to the registry (module import time). Names are unique."""
    if stage.name in _REGISTRY and _REGISTRY[stage.name] is not stage:
        raise ValueError(f"stage {stage.name!r} registered twice")
    _REGISTRY[stage.name] = stage
    return stage


def registry() -> Mapping[str, Stage]:
    """All registered stages, importing every module of ``pipeline.stages`` first."""
    import pkgutil

    import pipeline.stages as pkg

    for mod in pkgutil.iter_modules(pkg.__path__):
        importlib.import_module(f"{pkg.__name__}.{mod.name}")
    return dict(_REGISTRY)
