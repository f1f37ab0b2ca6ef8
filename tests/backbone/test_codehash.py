"""Keys follow the code: the stale-code test on a temporary copy of the project."""

import os
import shutil
from pathlib import Path

import pytest

from pipeline import codehash
from pipeline.stage import registry

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def project(tmp_path):
    """A copy of the project's packages, as if it were another checkout."""
    for pkg in codehash.PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def _stage_hash(name: str, root: Path) -> str:
    stage = registry()[name]
    return codehash.code_hash([stage.run, stage.schema.__module__], root=root)


def test_editing_a_function_body_in_an_imported_module_changes_the_stage_key(project):
    """ch. 4: the adaptive stage imports the LM trainer (models/lm.py); relay_explorer does not."""
    before = {name: _stage_hash(name, project) for name in ("adaptive", "relay_explorer")}
    assert _stage_hash("adaptive", project) == before["adaptive"]  # deterministic
    lm = project / "models" / "lm.py"
    _edit(lm, "\n    return ", "\n    return  ")  # formatting only
    _edit(lm, '"""', '"""Docstrings and ', )  # docstring only
    lm.write_text(lm.read_text() + "\n# a comment\n")
    assert _stage_hash("adaptive", project) == before["adaptive"]
    text = lm.read_text()
    body = text.index("\n    return ", text.index("\ndef "))  # the first function's first return
    lm.write_text(text[:body] + "\n    pass" + text[body:])
    assert _stage_hash("adaptive", project) != before["adaptive"]
    assert _stage_hash("relay_explorer", project) == before["relay_explorer"]


def test_closure_follows_imports_inside_functions_and_relative_imports(tmp_path):
    pkg = tmp_path / "pipeline"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from . import helper\n")
    (pkg / "sub" / "helper.py").write_text("X = 1\n")
    (pkg / "lazy.py").write_text("Y = 2\n")
    (pkg / "unrelated.py").write_text("Z = 3\n")
    (pkg / "stage.py").write_text("import numpy\n\ndef run():\n    from pipeline import lazy\n"
                                  "    from .sub import helper\n    return lazy.Y\n")
    files = {p.relative_to(tmp_path).as_posix() for p in codehash.closure("pipeline.stage", tmp_path)}
    assert files == {"pipeline/__init__.py", "pipeline/stage.py", "pipeline/lazy.py",
                     "pipeline/sub/__init__.py", "pipeline/sub/helper.py"}
    before = codehash.code_hash(["pipeline.stage"], root=tmp_path)
    (pkg / "unrelated.py").write_text("Z = 4\n")
    assert codehash.code_hash(["pipeline.stage:run"], root=tmp_path) == before
    (pkg / "sub" / "helper.py").write_text("X = 2\n")
    assert codehash.code_hash(["pipeline.stage:run"], root=tmp_path) != before


def test_the_parse_cache_kept_across_processes_serves_unchanged_files_and_reparses_edited_ones(
        tmp_path, monkeypatch):
    pkg = tmp_path / "pipeline"
    pkg.mkdir()
    stage = pkg / "stage.py"

    def write(path: Path, text: str, age_s: int) -> None:  # older than the racy window: its stamp decides
        path.write_text(text)
        t = path.stat().st_mtime - age_s
        os.utime(path, (t, t))

    write(pkg / "__init__.py", "", 3600)
    write(stage, "def run():\n    return 1\n", 3600)
    monkeypatch.setattr(codehash, "_CACHE", codehash._ParseCache())
    before = codehash.code_hash(["pipeline.stage"], root=tmp_path)
    assert codehash._ParseCache.file(tmp_path).is_file()

    def unparsable(path):
        raise AssertionError(f"parsed {path} again")

    monkeypatch.setattr(codehash, "_CACHE", codehash._ParseCache())  # as a new process
    with monkeypatch.context() as m:
        m.setattr(codehash, "_parse_file", unparsable)
        assert codehash.code_hash(["pipeline.stage"], root=tmp_path) == before
    write(stage, "def run():\n    return 2\n", 1800)  # same size, another body and stamp
    monkeypatch.setattr(codehash, "_CACHE", codehash._ParseCache())
    assert codehash.code_hash(["pipeline.stage"], root=tmp_path) != before
