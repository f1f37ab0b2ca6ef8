"""Stage ``nonholonomic``: the chapter-3 switched controller in simulation.

A unicycle (3-1) with bounded disturbances (Assumption 3.1) follows an exploration tour
(3-6) past the five feedback regions of ``conf/world`` under the Section 3.2 controller,
dead-reckoning with the predictor (3-11) between regions and reset by psi on arrival.
Every bound of Theorems 3.1-3.4 is evaluated along the run, for one recorded draw and
for a Monte Carlo batch of disturbance draws (one vectorised simulation). A second mode
runs the (3-80) circle tracking about one landmark (Section 3.4). With
``reference.source: planned`` the desired trajectory is the ``planner`` stage's plan.
"""

from pipeline.stage import Stage, register
from pipeline.stages.nonholonomic.schema import NonholonomicConfig


def _inputs(cfg: NonholonomicConfig) -> tuple[str, ...]:
    return ("planner",) if cfg.reference.source == "planned" else ()


STAGE = register(
    Stage(
        name="nonholonomic",
        schema=NonholonomicConfig,
        run="pipeline.stages.nonholonomic.compute:run",
        inputs=_inputs,
        version="6",
        report="pipeline.stages.nonholonomic.present:report",
        report_version="11",
        description="ch. 3 switched controller with dwell-time conditions, Monte Carlo bounds",
    )
)
