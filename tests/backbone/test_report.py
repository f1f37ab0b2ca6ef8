import json
import math
import re
from html.parser import HTMLParser

import cmarkgfm
import pandas as pd
import pytest

from pipeline import plotting
from pipeline.stage import Section
from pipeline.stages.report import assemble, relative_diff, render_section
from pipeline.stages.report.markdown import frame
from pipeline.stages.report.publish import finalize
from pipeline.stages.report.schema import ReportConfig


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


def write_report(sections, out, formats=("png", "pdf")):
    dirs = []
    for stage, sec in sections:
        render_section(stage, sec, out.parent / f"{out.name}-{stage}", formats)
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
    assert "[ch2.md](deviations/ch2.md)" in md  # relative to the report: works from a CI artifact
    pvo = pd.read_csv(out / "paper_vs_ours.csv")
    assert pvo["abs_diff"].tolist() == [0.5] * 4 and pvo["rel_diff"].tolist() == [0.25] * 4
    assert summary["theory_audit"] == {"checks": 4, "failing": ["c4"]}
    assert json.loads((out / "summary.json").read_text())["s2"] == {"x": 2}


def test_figures_are_written_in_the_configured_formats_only(tmp_path):
    write_report([("s2", _section(2))], tmp_path / "report", formats=["png"])
    assert sorted(p.name for p in (tmp_path / "report" / "figures").iterdir()) == ["f.png"]
    problems = dict(ReportConfig(figure_formats=["pdf", "png"]).problems())
    assert "png" in problems["figure_formats"]
    assert "'eps'" in dict(ReportConfig(figure_formats=["png", "eps"]).problems())["figure_formats"]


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


class _Cells(HTMLParser):
    """Rows of <td>/<th> texts in rendered HTML."""

    def __init__(self):
        super().__init__()
        self.rows, self._cell = [], None

    def handle_starttag(self, tag, attrs):
        if tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self._cell = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.rows[-1].append(self._cell)
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


def _render(md: str) -> list[list[str]]:
    parser = _Cells()
    parser.feed(cmarkgfm.github_flavored_markdown_to_html(md))
    return parser.rows


def test_tables_render_on_github_with_norms_line_breaks_and_missing_values():
    df = pd.DataFrame({"quantity": ["`||e||` max", "|x_r - x_0|", "two\nlines", "plain"],
                       "bound": [1.5, float("nan"), None, 2e-7], "n": [1, 2, 3, 4],
                       "holds": [True, False, None, pd.NA]})
    rows = _render(frame(df))
    assert rows[0] == ["quantity", "bound", "n", "holds"]
    assert all(len(r) == 4 for r in rows), rows
    assert [r[0] for r in rows[1:]] == ["||e|| max", "|x_r - x_0|", "twolines", "plain"]
    assert [r[1] for r in rows[1:]] == ["1.5", "", "", "2e-07"]  # missing: blank, never "nan"
    assert [r[3] for r in rows[1:]] == ["True", "False", "", ""]


def test_published_report_opens_with_provenance_and_carries_the_deviations(tmp_path):
    out = tmp_path / "report"
    write_report([("s2", _section(2))], out)
    facts = {"commit": "abc123", "dirty": True, "date": "2026-01-01T00:00:00+00:00", "experiment": "smoke",
             "report": "smoke+1234abcd", "overrides": ["relay_explorer.k_r=0.5", "runtime.workers=1"],
             "result_overrides": ["relay_explorer.k_r=0.5"], "run_dir": "/runs/x",
             "stages": [{"stage": "s2", "key": "k" * 16, "status": "cached", "wall_s": 1.5,
                         "computed_at": "2026-01-01T00:00:00+00:00"}],
             "versions": {"python": "3.11"}, "machine": {"cpu": "cpu", "cpus": 2, "os": "linux", "gpus": []},
             "runtime": {"workers": 1, "threads": 1, "device": "auto", "inference_batch": 256}}
    finalize(out, facts)
    md = (out / "report.md").read_text()
    assert md.index("## Provenance") < md.index("## Chapter 2")
    rows = {r[0]: r[1] for r in _render(md[:md.index("Stages of this run")]) if len(r) == 2}
    assert rows["commit"] == "abc123, with uncommitted changes"
    assert rows["overrides that change results"] == "relay_explorer.k_r=0.5"
    stage_rows = _render(md[md.index("Stages of this run"):md.index("## Chapter 2")])
    assert stage_rows[1] == ["s2", "k" * 16, "cached", "1.5", "2026-01-01T00:00:00+00:00"]
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary)[0] == "provenance" and summary["provenance"]["report"] == "smoke+1234abcd"
    for link in re.findall(r"\]\(((?!https?:)[^)]+\.md)\)", md):  # every relative link resolves
        assert (out / link).is_file(), link
