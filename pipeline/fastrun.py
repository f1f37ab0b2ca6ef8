"""A command line run again without importing Hydra (start-up, issue 13).

``import hydra`` alone takes about as long as a config error or ``--cfg job`` may take in
all, so a repeated command line is served with OmegaConf alone. The first time a command
line runs, through Hydra, the run-start check (``pipeline.callbacks.RunCheck``) keeps
what Hydra composed for it (:func:`keep`): Hydra's own config, with Hydra's node as plain
containers (unpickling its typed node would import Hydra). When the same command line
runs again with everything the composition depends on unchanged, :func:`serve` replays
what Hydra does with that composition in a single run:

- the run-start callbacks (``RunCheck``: plan and validate the whole run, a config error
  is one line and exit 2 before anything is created; ``RunDirGuard``: the directories
  that existed). The plan is made from a plain copy of the composition kept beside it,
  resolved by :func:`pipeline.references.resolved_tree`: a config error exits before
  OmegaConf is imported (OmegaConf plans it where that copy needs its grammar);
- ``run_job``: the run dir from ``hydra.run.dir`` (``${now:...}`` resolved when it is made,
  as Hydra's resolver does), logging from ``hydra.job_logging``, ``.hydra/config.yaml``,
  ``hydra.yaml`` and ``overrides.yaml``, then the job on the config without Hydra's node;
- ``--cfg job``: the YAML of that config.

The composition is Hydra's, not rebuilt: no override is interpreted here, so what is served
is what Hydra composed for the same arguments. One exception, for config errors only: a
command line not run before that is one run before plus ``key=value`` overrides of
existing leaves (:mod:`pipeline.overrides`, the part of Hydra's grammar read exactly as
Hydra reads it) is planned from the earlier composition with those values set; a config
error exits there, anything else goes to Hydra. The key covers every input of that
composition: the arguments, the working directory, the program (``sys.argv[0]``), Python,
the installed distributions and their versions (Hydra, OmegaConf, the Hydra plugins), the
content of every file under ``conf/`` and of ``pipeline/__main__.py`` (``hydra.main``'s
arguments). Interpolations are not resolved by a composition, so they stay live; the
environment variables Hydra copies (``hydra.job.env_copy``) are compared on every hit.

Everything else is Hydra's: any flag other than ``--cfg job`` (``-m``, ``--help``,
``--cfg hydra``, ``--resolve``, ``--info``, ``-cp``/``-cn``...), an override of Hydra's own
node (``hydra.*``, ``hydra/...``), a command line not run before (but for the config error
above) or whose composition failed, and a composition using what :func:`serve` does not
replay (``hydra.job.chdir``, ``hydra.job.env_set``, ``hydra.verbose``, a callback other
than the project's, a sweep).
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline import composecache
from pipeline.codehash import ROOT

ENTRIES = ROOT / "pipeline" / "__pycache__" / "dwell-fastrun"
FORMAT = "3"  # 3: a plain copy beside each entry
# the callbacks of conf/config.yaml's hydra.callbacks that serve() replays: the run-start
# ones; the others act on a sweep only
REPLAYED = frozenset({"pipeline.callbacks.RunCheck", "pipeline.callbacks.RunDirGuard",
                      "pipeline.callbacks.TrackingSetup", "pipeline.callbacks.SweepSummary"})
OFF = "DWELL_FASTRUN"  # DWELL_FASTRUN=0: every command line through Hydra
SHOW_JOB = (("--cfg", "job"), ("-c", "job"), ("--cfg=job",))

# the entry this process's composition is kept at, while the command line is one serve()
# could replay (set by serve, taken by keep)
PENDING: list[Path] = []


def command(args: Sequence[str]) -> tuple[tuple[str, ...], bool] | None:
    """(overrides, whether ``--cfg job`` asks for the config) of a command line that
    :func:`serve` may answer; None for anything else."""
    overrides: list[str] = []
    show = False
    rest = list(args)
    while rest:
        flag = next((f for f in SHOW_JOB if tuple(rest[:len(f)]) == f), None)
        if flag and not show:
            show = True
            del rest[:len(flag)]
            continue
        arg = rest.pop(0)
        if arg.startswith("-") or arg.lstrip("+~").startswith(("hydra.", "hydra/", "hydra=")):
            return None
        overrides.append(arg)
    return tuple(overrides), show


def _distributions() -> list[str]:
    """The installed distributions, with their versions (the names of their metadata)."""
    return sorted(name for d in dict.fromkeys(sys.path) if os.path.isdir(d or ".")
                  for name in os.listdir(d or ".") if name.endswith((".dist-info", ".egg-info", ".pth")))


def key(overrides: Sequence[str]) -> str:
    """The key of the composition of ``overrides`` (see the module's docstring)."""
    digest = hashlib.sha256(repr((FORMAT, sys.version, sys.executable, sys.argv[0], os.getcwd(),
                                  tuple(overrides), _distributions())).encode())
    composecache.feed_tree(digest, ROOT / "conf")
    digest.update((ROOT / "pipeline" / "__main__.py").read_bytes())
    return digest.hexdigest()


def replayable(config: Any) -> bool:
    """Whether :func:`serve` replays everything Hydra does with the composed ``config``."""
    hc = config.hydra
    targets = {str(c.get("_target_")) for c in (hc.callbacks or {}).values()}
    return (str(hc.mode) in ("RUN", "RunMode.RUN") and not hc.job.chdir and not hc.job.env_set
            and hc.verbose is False and hc.job_logging is not None and targets <= REPLAYED)


def keep(config: Any) -> None:
    """Keep Hydra's composition of this process's command line (called at a run's start,
    before anything resolves ``${now:...}``) if :func:`serve` can replay it."""
    if not PENDING:
        return
    from omegaconf import OmegaConf, open_dict, read_write

    entry = PENDING.pop()
    if not replayable(config):
        return
    full = job_config(config)
    job_yaml = OmegaConf.to_yaml(full)  # what --cfg job prints
    plain = OmegaConf.to_container(full, resolve=False)
    with read_write(full), open_dict(full):
        full.hydra = OmegaConf.to_container(config.hydra, resolve=False, enum_to_str=True)
    OmegaConf.clear_cache(full)
    composecache.save(entry, full)
    composecache.save_plain(entry, full, plain)
    text = entry.with_suffix(".yaml")  # read without OmegaConf
    tmp = text.with_name(f"{text.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(job_yaml, encoding="utf-8")
        os.replace(tmp, text)  # a reader never sees half of it
    except OSError:
        pass


def job_config(config: Any) -> Any:
    """A copy of ``config`` without Hydra's node, as ``run_job`` makes the job's config."""
    import copy

    from omegaconf import open_dict, read_write

    task = copy.deepcopy(config)
    with read_write(task), open_dict(task):
        del task["hydra"]
    return task


def _register_resolvers(full: Any) -> None:
    """Hydra's resolvers (``hydra.core.utils.setup_globals``) on the served config."""
    from datetime import datetime

    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("now", lambda pattern: datetime.now().strftime(pattern),
                                    use_cache=True, replace=True)
    OmegaConf.register_new_resolver("hydra", lambda path: OmegaConf.select(full.hydra, path), replace=True)
    version = sys.version_info
    versions = {"major": f"{version[0]}", "minor": f"{version[0]}.{version[1]}",
                "micro": f"{version[0]}.{version[1]}.{version[2]}"}
    OmegaConf.register_new_resolver("python_version", lambda level="minor": versions.get(level), replace=True)


def serve(args: Sequence[str], job: Callable[..., None]) -> bool:
    """Answer the command line ``args`` from a kept composition, as Hydra would, calling
    ``job(config, invocation, multirun=False, existed=...)`` for a run; False (nothing
    done) where Hydra must answer it."""
    parsed = command(args)
    if parsed is None or os.environ.get(OFF) == "0":
        return False
    overrides, show = parsed
    entry = ENTRIES / f"{key(overrides)}.pkl"
    PENDING[:] = [] if show else [entry]
    try:
        job_yaml = entry.with_suffix(".yaml").read_text(encoding="utf-8")
    except OSError:
        if not show:
            _check_new(overrides)
        return False
    if show:
        sys.stdout.write(job_yaml)
        return True
    planned = _plan_plain(composecache.load_plain(entry))
    full = composecache.load(entry)
    if full is None:
        return False
    from pipeline import hydrafast

    hydrafast.install()
    _run(full, job_yaml, job, planned)
    return True


def _check_new(overrides: Sequence[str]) -> None:
    """A command line not run before that is one run before plus value overrides of
    existing leaves (:mod:`pipeline.overrides`): planned from the earlier composition's
    plain copy with them set, so that a config error exits here without Hydra; anything
    else (a plan that passes: the run) is Hydra's."""
    from pipeline import overrides as leaf_overrides

    for base, leaves in leaf_overrides.split(overrides, ROOT / "conf"):
        plain = composecache.load_plain(ENTRIES / f"{key(base)}.pkl")
        if plain is not None:
            _plan_plain(leaf_overrides.apply(plain, leaves))
            return


def _plan_plain(plain: dict[str, Any] | None) -> Any | None:
    """RunCheck's plan of a composition kept as a plain copy, made without OmegaConf (a
    config error exits here, before OmegaConf is imported); None where it needs
    OmegaConf (:class:`pipeline.references.NeedsGrammar`) or there is no plain copy."""
    if plain is None:
        return None
    from pipeline import references, runner
    from pipeline.stage import registry

    try:
        resolved = references.resolved_tree(plain)
    except references.NeedsGrammar:
        return None
    with runner.exit_on_config_error():
        return runner.plan(resolved, registry(), raw=plain)


def _run(full: Any, job_yaml: str, job: Callable[..., None], planned: Any | None) -> None:
    """Hydra's ``Hydra.run`` of a kept composition: the run-start callbacks (with the
    plan made already, if ``planned``), then ``run_job`` (see the module's docstring)."""
    import logging.config

    from omegaconf import OmegaConf, open_dict, read_write

    from pipeline import runner
    from pipeline.provenance import Invocation
    from pipeline.stage import registry

    _register_resolvers(full)
    output_dir = str(OmegaConf.select(full, "hydra.run.dir"))
    run_dir = os.path.abspath(output_dir)
    with runner.exit_on_config_error():  # RunCheck
        runner.PLANNED[run_dir] = planned or runner.plan(full, registry())
    existed = runner.existing_dirs(Path(run_dir))  # RunDirGuard
    task = job_config(full)
    hc = full.hydra
    with read_write(hc.runtime), open_dict(hc.runtime):
        hc.runtime.output_dir = run_dir
    Path(output_dir).mkdir(parents=True, exist_ok=True)
    logging_config = OmegaConf.to_container(hc.job_logging, resolve=True)
    if logging_config["root"] is not None:
        logging.config.dictConfig(logging_config)
    if hc.output_subdir is not None:
        written = Path(run_dir) / str(hc.output_subdir)
        written.mkdir(parents=True, exist_ok=True)
        texts = {"config.yaml": job_yaml,  # what keep() wrote: OmegaConf.to_yaml(task)
                 "hydra.yaml": OmegaConf.to_yaml(OmegaConf.masked_copy(full, "hydra")),
                 "overrides.yaml": OmegaConf.to_yaml(hc.overrides.task)}
        for name, text in texts.items():
            (written / name).write_text(text, encoding="utf-8")
    invocation = Invocation(experiment=hc.runtime.choices["experiment"], overrides=tuple(hc.overrides.task),
                            run_dir=Path(run_dir), sweep_dir=None)
    job(task, invocation, multirun=False, existed=existed)
