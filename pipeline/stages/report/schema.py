"""Config of stage ``report`` (light: planning a run imports nothing heavy)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pipeline.stage import registry

SECTIONS = "report_sections"  # store namespace of the rendered sections
VERSION = "2"  # manual bump of the report's output (its code is hashed into the key anyway)
DEVIATIONS = "deviations"  # docs/deviations/, copied into every published report
FIGURE_FORMATS = ("png", "pdf", "svg")  # what matplotlib writes for every figure


@dataclass
class ReportConfig:
    # stages whose sections to include; empty = every registered stage with a report
    sections: list[str] = field(default_factory=list)
    paper: dict[str, Any] = field(default_factory=dict)  # interpolated from the `paper` node
    # files written per figure; the first is the one report.md embeds
    figure_formats: list[str] = field(default_factory=lambda: ["png", "pdf"])

    def problems(self):
        if not self.figure_formats or self.figure_formats[0] != "png":
            yield "figure_formats", "must start with png (the format report.md embeds)"
        for fmt in self.figure_formats:
            if fmt not in FIGURE_FORMATS or self.figure_formats.count(fmt) > 1:
                yield "figure_formats", f"{fmt!r}: each entry once, one of {', '.join(FIGURE_FORMATS)}"
        known = registry()
        for name in self.sections:
            if name not in known or known[name].report is None:
                yield "sections", f"{name!r} is not a stage with a report section"


def inputs(cfg: ReportConfig) -> tuple[str, ...]:
    """The stages whose sections the report gathers."""
    if cfg.sections:
        return tuple(cfg.sections)
    return tuple(name for name, st in registry().items() if st.report is not None)
