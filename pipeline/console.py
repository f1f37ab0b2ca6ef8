"""What a run prints: quiet by default, progress bars only on a terminal.

- :func:`progress` is ``ctx.progress``: a tqdm bar when stderr is a terminal, otherwise
  plain log lines, at most one per :data:`PROGRESS_INTERVAL_S` seconds and none at all
  for a loop shorter than that (CI and SLURM logs stay readable).
- :class:`QuietFilter` (installed on the console and file handlers by
  ``conf/hydra/job_logging/dwell.yaml``) passes the project's own INFO lines and only
  WARNING and above from third-party loggers (Lightning, matplotlib...), whatever level
  those set for themselves; ``verbose=true`` lets everything through.
- :func:`install` makes every logger created afterwards (i.e. by a library imported
  later, such as Lightning, which adds a console handler of its own) leave printing to
  the root handlers, so that each event is one line: a library's own handler only
  prints for a logger that does not propagate to the root.
  A spawned worker process re-imports the program's main module, which calls it too.
- :func:`quiet_import` imports a module whose C extension prints a banner (pybullet)
  with the process's stdout and stderr silenced.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import time
from collections.abc import Iterable, Iterator
from types import ModuleType
from typing import Any

PROGRESS_INTERVAL_S = 30.0
PROJECT_LOGGERS = ("dwell", "pipeline", "models", "__main__")
VERBOSE_ENV = "DWELL_VERBOSE"  # inherited by worker processes


def verbose() -> bool:
    return os.environ.get(VERBOSE_ENV) == "1"


def set_verbose(on: bool) -> None:
    """Let third-party INFO lines through (``verbose=true``), here and in child processes
    (mlflow sets its loggers' handlers directly: it reads ``MLFLOW_LOGGING_LEVEL``)."""
    os.environ[VERBOSE_ENV] = "1" if on else "0"
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "INFO" if on else "WARNING")


class QuietFilter(logging.Filter):
    """Drop third-party records below WARNING unless verbose."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.WARNING or verbose():
            return True
        return record.name.split(".", 1)[0] in PROJECT_LOGGERS


class _UnlessPropagating(logging.Filter):
    """On a library's own handler: drop what the root handlers print anyway."""

    def __init__(self, logger: logging.Logger) -> None:
        super().__init__()
        self.logger = logger

    def filter(self, record: logging.LogRecord) -> bool:
        return not self.logger.propagate and QuietFilter().filter(record)


class _ShellLogger(logging.Logger):
    def addHandler(self, handler: logging.Handler) -> None:  # noqa: N802 - logging's name
        if self.name.split(".", 1)[0] not in PROJECT_LOGGERS:
            handler.addFilter(_UnlessPropagating(self))
        super().addHandler(handler)


def install() -> None:
    """One line per event: loggers created from now on print only through the root's
    handlers while they propagate to it (see the module docstring)."""
    logging.setLoggerClass(_ShellLogger)


def quiet_import(name: str) -> ModuleType:
    """Import ``name`` with file descriptors 1 and 2 pointed at /dev/null (a C extension's
    banner bypasses ``sys.stdout``); a module already imported is returned as is."""
    if name in sys.modules:
        return sys.modules[name]
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        return importlib.import_module(name)
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def interactive() -> bool:
    """Whether progress bars may be drawn (stderr is a terminal)."""
    return sys.stderr.isatty()


class LineProgress:
    """tqdm's interface (iterate, ``update``, ``set_postfix``, ``close``, context manager)
    as throttled log lines: one every ``interval`` seconds while the loop runs, plus a
    closing line for a loop that printed any."""

    def __init__(self, iterable: Iterable[Any] | None = None, total: float | None = None,
                 desc: str = "", unit: str = "it", log: logging.Logger | None = None,
                 interval: float = PROGRESS_INTERVAL_S, **_: Any) -> None:
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.log = log or logging.getLogger("dwell.progress")
        self.interval, self.n, self.postfix = interval, 0, ""
        self.start = self.last = time.monotonic()
        self.printed = False

    def __iter__(self) -> Iterator[Any]:
        try:
            for item in self.iterable or ():
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _line(self, now: float) -> str:
        done = f"{self.n:g}/{self.total:g} {self.unit}" if self.total else f"{self.n:g} {self.unit}"
        pct = f" ({100 * self.n / self.total:.0f} %)" if self.total else ""
        extra = f", {self.postfix}" if self.postfix else ""
        return f"{self.desc}: {done}{pct}, {now - self.start:.0f} s{extra}"

    def update(self, n: float = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.interval:
            self.last, self.printed = now, True
            self.log.info(self._line(now))

    def set_postfix(self, ordered_dict: dict[str, Any] | None = None, **kwargs: Any) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                 for k, v in items.items())

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def close(self) -> None:
        if self.printed:
            self.printed = False
            self.log.info(self._line(time.monotonic()) + ", done")


def progress(name: str, log: logging.Logger | None = None):
    """The ``ctx.progress`` of stage ``name``: ``progress(iterable=None, **tqdm_kwargs)``."""

    def make(iterable: Iterable[Any] | None = None, **kwargs: Any) -> Any:
        kwargs.setdefault("desc", name)
        if interactive():
            from tqdm.std import tqdm

            kwargs.setdefault("mininterval", 1.0)
            kwargs.setdefault("dynamic_ncols", True)
            return tqdm(iterable, **kwargs)
        return LineProgress(iterable, log=log, **kwargs)

    return make

