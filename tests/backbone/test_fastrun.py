"""A command line run again without Hydra (pipeline.fastrun): what it serves is what Hydra
gives for the same command line (config, run dir files, console output, exit status), it
imports no Hydra, and everything it does not replay goes to Hydra."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from pipeline import fastrun

ROOT = Path(__file__).resolve().parents[2]
# prints the modules of interest the CLI loaded, after it ran
PROBE = ("import runpy, sys\n"
         "try:\n    runpy.run_module('pipeline', run_name='__main__', alter_sys=True)\n"
         "finally:\n    top = {m.split('.')[0] for m in sys.modules}\n"
         "    print('loaded:', *sorted(top & {'hydra', 'omegaconf'}))\n")


def cli(tmp: Path, *args: str, fast: bool = True) -> subprocess.CompletedProcess:
    """The CLI on a cheap target (no tracking); ``fast=False``: through Hydra."""
    env = {k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "DWELL_ROOT")}
    env[fastrun.OFF] = "1" if fast else "0"
    argv = ["experiment=smoke", "target=drift_data", "tracking=none", f"paths.data={tmp / 'data'}",
            f"paths.outputs={tmp / 'outputs'}", *args]
    return subprocess.run([sys.executable, "-c", PROBE, *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=900, env=env)


def loaded(res: subprocess.CompletedProcess) -> list[str]:
    return res.stdout.strip().splitlines()[-1].split()[1:]


def output(res: subprocess.CompletedProcess) -> str:
    return "\n".join(res.stdout.strip().splitlines()[:-1])


def run_dirs(tmp: Path) -> list[Path]:
    return sorted((tmp / "outputs" / "runs").glob("*/*"), key=lambda p: p.stat().st_mtime)


def written(run_dir: Path) -> dict[str, str]:
    """The files Hydra's run_job writes, with the run's own dir masked."""
    return {name: (run_dir / ".hydra" / name).read_text().replace(str(run_dir), "<run dir>")
            for name in ("config.yaml", "hydra.yaml", "overrides.yaml")}


@pytest.mark.parametrize("args, served", [
    (["a=1", "b.c=x"], (("a=1", "b.c=x"), False)),
    (["a=1", "--cfg", "job"], (("a=1",), True)),
    (["-c", "job", "+a=1", "~b"], (("+a=1", "~b"), True)),
    (["--cfg=job"], ((), True)),
    (["-m", "a=1,2"], None),
    (["--multirun", "a=1"], None),
    (["--help"], None),
    (["--cfg", "hydra"], None),
    (["--cfg", "all"], None),
    (["--cfg", "job", "--resolve"], None),
    (["--cfg", "job", "-p", "paths"], None),
    (["--info"], None),
    (["hydra.job.chdir=true"], None),
    (["hydra/job_logging=none"], None),
    (["+hydra.x=1"], None),
    (["~hydra.callbacks.run_dir"], None),
])
def test_command_serves_overrides_and_cfg_job_only(args, served):
    assert fastrun.command(args) == served


def test_the_key_follows_the_command_line_the_directory_and_the_conf_tree(tmp_path, monkeypatch):
    base = fastrun.key(("a=1",))
    assert fastrun.key(("a=1",)) == base
    assert fastrun.key(("a=2",)) != base
    assert fastrun.key(("a=1", "b=1")) != fastrun.key(("b=1", "a=1"))  # Hydra applies them in order
    shutil.copytree(ROOT / "conf", tmp_path / "conf")
    (tmp_path / "pipeline").mkdir()
    shutil.copy(ROOT / "pipeline" / "__main__.py", tmp_path / "pipeline")
    monkeypatch.setattr(fastrun, "ROOT", tmp_path)
    copy = fastrun.key(("a=1",))
    assert copy == base  # the same contents
    with (tmp_path / "conf" / "planner" / "smoke.yaml").open("a") as f:
        f.write("\n# a comment is an input of the composition too\n")
    assert fastrun.key(("a=1",)) != copy
    monkeypatch.chdir(tmp_path)
    assert fastrun.key(("a=1",)) not in (copy, base)


def _hydra(**changes) -> object:
    cfg = OmegaConf.create({"hydra": {
        "mode": "RUN", "verbose": False, "job": {"chdir": None, "env_set": {}},
        "job_logging": {"root": {"level": "INFO"}},
        "callbacks": {"check_run": {"_target_": "pipeline.callbacks.RunCheck"}}}})
    for key, value in changes.items():
        OmegaConf.update(cfg, f"hydra.{key}", value, force_add=True)
    return cfg


@pytest.mark.parametrize("change", [
    {"mode": "MULTIRUN"}, {"job.chdir": True}, {"job.env_set": {"A": "1"}}, {"verbose": True},
    {"job_logging": None}, {"callbacks.mine": {"_target_": "mine.Callback"}},
])
def test_a_composition_using_what_is_not_replayed_is_not_kept(change):
    assert fastrun.replayable(_hydra())
    assert not fastrun.replayable(_hydra(**change))


def test_a_rerun_is_served_without_hydra_as_hydra_runs_it(tmp_path):
    """Run 1 (Hydra) computes and keeps its composition; run 2 is served without Hydra;
    run 3 is run 2's command line through Hydra: the same console output and run dir files.
    A config error and --cfg job: the same output and exit status with and without Hydra,
    also for a config error on a new command line made of one run before and more values."""
    first = cli(tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "hydra" in loaded(first)
    fast = cli(tmp_path)
    assert fast.returncode == 0, fast.stderr[-3000:]
    assert loaded(fast) == ["omegaconf"]  # served without Hydra
    hydra = cli(tmp_path, fast=False)
    assert hydra.returncode == 0, hydra.stderr[-3000:]
    assert "hydra" in loaded(hydra)
    assert output(fast) == output(hydra) and "cached" in output(fast)
    assert fast.stderr == hydra.stderr
    dirs = run_dirs(tmp_path)
    assert len(dirs) == 3
    assert written(dirs[1]) == written(dirs[2]) == written(dirs[0])
    assert {p.name for p in dirs[1].iterdir()} == {p.name for p in dirs[2].iterdir()}  # log, record

    # config errors: a rule (planned from the plain copy: no OmegaConf), a type (OmegaConf's
    # merge decides), the runtime node, a path; --cfg job: run 1's
    (tmp_path / "file").write_text("")
    errors = [["drift_data.sample_dt=-1"], ["drift_data.sample_dt=abc"], ["runtime.workers=-1"],
              [f"paths.outputs={tmp_path / 'file' / 'out'}"]]
    for args in errors:
        assert cli(tmp_path, *args).returncode == 2  # keeps its composition too
    for args, code in [*((a, 2) for a in errors), (["--cfg", "job"], 0)]:
        fast, hydra = cli(tmp_path, *args), cli(tmp_path, *args, fast=False)
        assert (fast.returncode, hydra.returncode) == (code, code), fast.stderr[-3000:]
        assert "hydra" not in loaded(fast) and "hydra" in loaded(hydra)
        assert (output(fast), fast.stderr) == (output(hydra), hydra.stderr)
        assert fast.stderr.strip()  # the error line, or the hint after --cfg
        assert "omegaconf" not in loaded(fast) or args == ["drift_data.sample_dt=abc"]
    assert len(run_dirs(tmp_path)) == 3  # no run dir for a rejected run

    # new command lines: one run before plus value overrides. A config error is planned
    # from the earlier composition without Hydra or OmegaConf; a valid one runs through Hydra
    for args in (["drift_data.sample_dt=-5"], ["drift_data.sample_dt=-1", "seed=-2"],
                 ["runtime.workers=-1", "drift_data.sample_dt=0.5", "seed=-2"]):
        fast, hydra = cli(tmp_path, *args), cli(tmp_path, *args, fast=False)
        assert (fast.returncode, hydra.returncode) == (2, 2), fast.stderr[-3000:]
        assert loaded(fast) == [] and "hydra" in loaded(hydra)
        assert (output(fast), fast.stderr) == (output(hydra), hydra.stderr)
    valid = cli(tmp_path, "verbose=false")
    assert valid.returncode == 0 and "hydra" in loaded(valid) and "cached" in output(valid)
    assert len(run_dirs(tmp_path)) == 4


def test_a_changed_environment_copy_falls_back_to_hydra(tmp_path, monkeypatch):
    """Hydra copies ``hydra.job.env_copy`` into the job; a kept composition records them."""
    entry = tmp_path / "e.pkl"
    cfg = OmegaConf.create({"hydra": {"job": {"env_copy": ["DWELL_TEST_COPY"]}}})
    monkeypatch.setenv("DWELL_TEST_COPY", "a")
    fastrun.composecache.save(entry, cfg)
    assert fastrun.composecache.load(entry) == cfg
    monkeypatch.setenv("DWELL_TEST_COPY", "b")
    assert fastrun.composecache.load(entry) is None
