import json
import math

import pandas as pd
import pytest

from pipeline import plotting
from pipeline.stage import Section
from pipeline.stages.report import assemble, relative_diff, render_section


def _section(chapter, table="t", figure="f", holds=True, order=0):
    fig, ax = plotting.figure()
    ax.plot([0, 1], [0, 1])
    return Section(
        chapter=chapter, order=order, title=f"chapter {chapter} part {order}", markdown="narrative",
        tables={table: pd.DataFrame({"a": [1.0, 2.0]})}, figures={figure: fig},
        audit=pd.DataFrame([{"check": f"c{chapter}", "equation": "(2-31)", "value": 1.0,
                             "requirement": "> 0", "holds": holds, "note": ""}]),
        paper_vs_ours=pd.DataFrame([{"quantity": f"q{chapter}", "paper": 2.0, "ours": 1.5}]),
        summary={"x": chapter}, deviations=(f"ch{chapter}.md",))


def write_report(sections, out):
    dirs = []
    for stage, sec in sections:
        render_section(stage, sec, out.parent / f"{out.name}-{stage}")
        dirs.append(out.parent / f"{out.name}-{stage}")
    return assemble(dirs, out)


def test_report_tree_and_comparisons(tmp_path):
    out = tmp_path / "report"
    sections = [("s4", _section(4, "t4", "f4", holds=False)), ("s3b", _section(3, "t3b", "f3b", order=1)),
                ("s3a", _section(3, "t3a", "f3a")), ("s2", _section(2))]
    summary = write_report(sections, out)
    for rel in ("report.md", "summary.json", "theory_audit.csv", "paper_vs_ours.csv", "tables/t.csv",
                "tables/t.md", "tables/t4.csv", "figures/f.png", "figures/f.pdf", "figures/f4.png"):
        assert (out / rel).is_file(), rel
    md = (out / "report.md").read_text()
    headings = [line for line in md.splitlines() if line.startswith("## Chapter")]
    assert headings == ["## Chapter 2: chapter 2 part 0", "## Chapter 3: chapter 3 part 0",
                        "## Chapter 3: chapter 3 part 1", "## Chapter 4: chapter 4 part 0"]
    assert "docs/deviations/ch2.md" in md
    pvo = pd.read_csv(out / "paper_vs_ours.csv")
    assert pvo["abs_diff"].tolist() == [0.5] * 4 and pvo["rel_diff"].tolist() == [0.25] * 4
    assert summary["theory_audit"] == {"checks": 4, "failing": ["c4"]}
    assert json.loads((out / "summary.json").read_text())["s2"] == {"x": 2}


def test_duplicate_names_and_missing_columns_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="used twice"):
        write_report([("a", _section(2)), ("b", _section(3))], tmp_path / "dup")
    bad = _section(2)
    bad.audit = bad.audit.drop(columns=["requirement"])
    with pytest.raises(ValueError, match="lacks columns"):
        write_report([("a", bad)], tmp_path / "cols")


def test_relative_diff_guards_zero_and_missing():
    assert relative_diff(2.0, 1.0) == 0.5
    assert math.isnan(relative_diff(0.0, 1.0)) and math.isnan(relative_diff(float("nan"), 1.0))
