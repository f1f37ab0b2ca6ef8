"""Stage ``planner``: dwell-time-aware exploration tours (the future work of chapter 5), each
certified by the chapter-3 Monte Carlo of the ``nonholonomic`` loop.

Registers the stage; the work is in :mod:`.compute` and the report in :mod:`.present`,
imported only when the runner calls them.
"""

from pipeline.stage import Stage, register
from pipeline.stages.planner.schema import PlannerConfig

STAGE = register(
    Stage(
        name="planner",
        schema=PlannerConfig,
        run="pipeline.stages.planner.compute:run",
        version="1",
        report="pipeline.stages.planner.present:report",
        report_version="1",
        description="dwell-time-aware exploration tours (OMPL, Dubins), certified by the ch. 3 Monte Carlo",
    )
)
