"""Every corruption class of issue 15 is detected and repaired, and no corrupt table is
ever published.

- The readers of ``pipeline.artifacts`` turn a damaged file into one line naming the
  file, whether it still matches its checksum, and the stage to force.
- Through the CLI, on copies of an uninterrupted run's store: a truncated, deleted or
  garbage artifact (npz, parquet, json) and a truncated manifest are each quarantined
  with one warning line naming the file and recomputed; the store ends equal to the
  uninterrupted run's; a crash leftover is removed. A garbage MLflow DB is moved aside
  with one warning, and every entry (cached ones included) ends recorded in the new one.
- With the real report stage (and a one-table stand-in stage): a truncated table in the
  report entry or in a rendered section is repaired before it is published.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from pipeline import artifacts, runner
from pipeline import store as store_mod
from pipeline.config import param
from pipeline.errors import DataError
from pipeline.stage import Section, Stage
from pipeline.stages import report as report_stage
from pipeline.stages.report import compute as report_compute
from pipeline.stages.report import schema as report_schema
from pipeline.store import MANIFEST, QUARANTINE, Store


# ----------------------------------------------------------------------------- readers
def _entry(tmp_path: Path, write) -> Path:
    """A store entry of stage ``s`` holding what ``write(dir)`` writes."""
    def compute(out: Path) -> dict:
        write(out)
        return {}

    return Store(tmp_path).get_or_compute("s", "k", {}, compute).path


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _garbage(path: Path) -> None:
    path.write_bytes(b"\x00garbage" * (path.stat().st_size // 8 + 1))


WRITERS = {
    "t.parquet": (lambda p: pd.DataFrame({"x": range(100)}).to_parquet(p), artifacts.read_parquet, "Parquet"),
    "t.csv": (lambda p: pd.DataFrame({"x": range(100)}).to_csv(p, index=False), artifacts.read_csv, "CSV"),
    "a.npz": (lambda p: np.savez(p, a=np.arange(1000)), artifacts.load_npz, "an .npz archive"),
    "a.npy": (lambda p: np.save(p, np.arange(1000)), artifacts.load_npy, "an .npy array"),
    "r.json": (lambda p: p.write_text(json.dumps({"x": list(range(100))})), artifacts.read_json, "JSON"),
}


DECODES_ANYWAY = {"t.csv"}  # half a CSV, or bytes without a comma, still parse: the checksum tells


@pytest.mark.parametrize("damage", [_truncate, _garbage], ids=["truncated", "garbage"])
@pytest.mark.parametrize("name", sorted(WRITERS))
def test_a_damaged_artifact_is_one_line_naming_the_file_its_damage_and_the_stage(tmp_path, monkeypatch,
                                                                                name, damage):
    write, read, what = WRITERS[name]
    entry = _entry(tmp_path, lambda out: write(out / name))
    read(entry / name)  # intact: reads
    damage(entry / name)
    monkeypatch.setattr(store_mod, "_VERIFIED", {})  # as in the next process
    assert Store(tmp_path).problem("s", "k", "full").startswith(f"{name}: ")
    if name in DECODES_ANYWAY:
        read(entry / name)
        return
    with pytest.raises(DataError) as err:
        read(entry / name)
    message = str(err.value)
    assert message.startswith(f"{entry / name}: cannot be read as {what} (") and "\n" not in message
    assert "no longer matches its manifest checksum" in message and message.endswith("force=[s]")


def test_a_missing_artifact_and_a_file_the_stage_wrote_badly_are_told_apart(tmp_path):
    entry = _entry(tmp_path, lambda out: (out / "bad.json").write_text("{written so"))
    with pytest.raises(DataError, match=r"bad.json: cannot be read as JSON .*matches its manifest checksum: "
                                        r"the stage wrote it so\); recompute it with force=\[s\]$"):
        artifacts.read_json(entry / "bad.json")
    with pytest.raises(DataError, match=r"gone.json: missing; recompute it with force=\[s\]$"):
        artifacts.read_json(entry / "gone.json")
    with pytest.raises(DataError, match=r"^/nowhere/x.json: missing$"):  # outside a store
        artifacts.read_json("/nowhere/x.json")


# ----------------------------------------------------------------------------- the CLI
def _file(data: Path, stage: str, name: str) -> Path:
    (entry,) = [p for p in (data / stage).iterdir() if (p / MANIFEST).is_file()]
    return entry / name


ROUNDS = {  # stage -> (file, damage, what the warning says); one damaged file per entry and round
    "classes 1": {
        "drift_data": ("data_A.npz", _truncate, "bytes, the manifest says"),
        "drift_pretrain": ("net_A.npz", lambda p: p.write_bytes(b"\x00" * p.stat().st_size),
                           "content differs"),
        "adaptive": ("rmse.json", lambda p: p.write_text("{garbage"), "bytes, the manifest says"),
        "relay_explorer": ("checks.parquet", _garbage, "bytes, the manifest says"),
    },
    "classes 2": {
        "relay_explorer": ("trajectory.npz", Path.unlink, "missing"),
        "drift_data": (MANIFEST, _truncate, "unreadable"),
        "adaptive": ("loop.npz", lambda p: p.write_bytes(b"PK" + b"\x00" * (p.stat().st_size - 2)),
                     "content differs"),
    },
}


TRACKED = "classes 2"  # the round that also has a garbage MLflow DB (moved aside, entries logged again)


def test_every_corruption_class_is_quarantined_with_one_warning_and_recomputed(h, reference, tmp_path):
    ref_data = reference
    jobs, damaged = [], {}
    for n, (name, damages) in enumerate(ROUNDS.items()):
        d = tmp_path / f"round{n}"
        shutil.copytree(ref_data, d / "data")
        for stage, (file, damage, _) in damages.items():
            damage(_file(d / "data", stage, file))
        leftover = d / "data" / "drift_data" / ".tmp-0123456789abcdef-dead0000"  # a killed run's
        (leftover / "part").mkdir(parents=True)
        damaged[name] = d
        (d / "outputs").mkdir()
        if name == TRACKED:  # a garbage MLflow DB, and entries it never recorded
            (d / "outputs" / "mlflow.db").write_bytes(b"\x00garbage" * 512)
        tracking = "mlflow" if name == TRACKED else "none"
        jobs.append({"id": name, "argv": h.cli_args(d, f"target={h.TARGET}", tracking=tracking)})
    results = h.forked(tmp_path, [jobs])  # the rounds run side by side
    problems = []
    for name, d in damaged.items():
        r = results[name]
        assert r["code"] == 0, r["err"][-3000:]
        warnings = [line for line in (r["out"] + r["err"]).splitlines() if "moved the entry to" in line]
        for stage, (file, _, what) in ROUNDS[name].items():
            hits = [w for w in warnings if f"/{stage}/" in w and f"/{file}: " in w]
            if len(hits) != 1 or what not in hits[0]:
                problems.append(f"{name}: {stage}/{file}: warnings {hits}")
        if len(warnings) != len(ROUNDS[name]):
            problems.append(f"{name}: {len(warnings)} warnings for {len(ROUNDS[name])} damaged entries")
        (record,) = h.run_records(d / "outputs")
        computed = {s for s, rec in record.items() if not rec["cached"]}
        if computed != set(ROUNDS[name]):
            problems.append(f"{name}: computed {sorted(computed)}, damaged {sorted(ROUNDS[name])}")
        quarantined = sorted(p.parent.name for p in (d / "data" / QUARANTINE).glob("*/*"))
        if quarantined != sorted(ROUNDS[name]):
            problems.append(f"{name}: quarantined {quarantined}")
        found = h.corrupt_entries(d / "data") + h.artifact_differences(ref_data, d / "data")
        if name == TRACKED:
            db = [line for line in r["err"].splitlines() if "tracking DB" in line and "moved to" in line]
            found += h.tracking_problems(d) + ([] if len(db) == 1 else [f"DB warnings: {db}"])
        problems += [f"{name}: {p}" for p in found]
    assert not problems, "\n".join(problems)


# ----------------------------------------------------------------------------- the report
@dataclass
class P:
    value: float = param(1.0, ge=0)


TABLE = pd.DataFrame({"quantity": [f"q{i}" for i in range(50)], "value": np.linspace(0, 1, 50)})


def _run_a(cfg: P, ctx) -> dict:
    (ctx.out / "v.txt").write_text(str(cfg.value))
    return {"value": cfg.value}


def _section_a(cfg: P, artifact: Path, paper) -> Section:
    return Section(chapter=1, title="A", tables={"table_a": TABLE.assign(value=TABLE.value * cfg.value)})


STAGES = {"a": Stage(name="a", schema=P, run=_run_a, report=_section_a), "report": report_stage.STAGE}


@pytest.fixture
def report_run(monkeypatch, tmp_path):
    monkeypatch.setattr(runner, "registry", lambda: STAGES)
    for module in (report_compute, report_schema):
        monkeypatch.setattr(module, "registry", lambda: STAGES)

    def run(**over):
        base = {"target": "report", "force": False, "tracking": {"backend": "none"},
                "paths": {"data": str(tmp_path / "data"), "outputs": str(tmp_path / "out")},
                "a": {"value": 2.0}, "report": {"sections": [], "paper": {}}}
        return runner.run(OmegaConf.merge(OmegaConf.create(base), OmegaConf.create(over)), "exp")
    return run, tmp_path


def _published(tmp_path: Path) -> Path:
    return tmp_path / "out" / "reports" / "exp" / "tables" / "table_a.csv"


@pytest.mark.parametrize("where, force", [("report", False), ("report_sections/a", True)],
                         ids=["report entry", "section entry, force=[report]"])
def test_a_truncated_table_in_the_report_is_repaired_never_published(report_run, caplog, where, force):
    run, tmp = report_run
    first = run()
    good = _published(tmp).read_bytes()
    (entry,) = [p for p in (tmp / "data" / where).iterdir() if (p / MANIFEST).is_file()]
    _truncate(entry / "tables" / "table_a.csv")
    store_mod._VERIFIED.clear()  # the next run is a new process
    again = run(**({"force": ["report"]} if force else {}))
    assert not again["report"].cached and again["report"].key == first["report"].key
    assert _published(tmp).read_bytes() == good
    if not force:  # forced, the section is re-rendered without being looked at
        assert f"{entry}/tables/table_a.csv: " in caplog.text and "moved the entry to" in caplog.text
    namespace, key = entry.relative_to(tmp / "data").as_posix().rsplit("/", 1)
    assert Store(tmp / "data").problem(namespace, key, "full") is None


def test_a_damaged_published_table_is_replaced_by_the_next_run(report_run):
    run, tmp = report_run
    run()
    good = _published(tmp).read_bytes()
    _truncate(_published(tmp))
    assert run()["report"].cached
    assert _published(tmp).read_bytes() == good
