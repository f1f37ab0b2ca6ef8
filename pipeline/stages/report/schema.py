"""Config of stage ``report`` (light: planning a run imports nothing heavy)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pipeline.stage import registry

SECTIONS = "report_sections"  # store namespace of the rendered sections
VERSION = "2"  # manual bump of the report's output (its code is hashed into the key anyway)
DEVIATIONS = "deviations"  # docs/deviations/, copied into every published report


@dataclass
class ReportConfig:
    # stages whose sections to include; empty = every registered stage with a report
    sections: list[str] = field(default_factory=list)
    paper: dict[str, Any] = field(default_factory=dict)  # interpolated from the `paper` node

    def problems(self):
        known = registry()
        for name in self.sections:
            if name not in known or known[name].report is None:
                yield "sections", f"{name!r} is not a stage with a report section"


def inputs(cfg: ReportConfig) -> tuple[str, ...]:
    """The stages whose sections the report gathers."""
    if cfg.sections:
        return tuple(cfg.sections)
    return tuple(name for name, st in registry().items() if st.report is not None)
