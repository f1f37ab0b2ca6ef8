"""Stage ``vision_loop``: chapter 3 closed by the camera (the dissertation's future work).

The ``nonholonomic`` stage's switched loop runs the exploration tour in the ``landmarks``
world with the onboard camera as its feedback: at each measurement instant where the
robot is in a feedback region with the landmark in view, a frame is rendered at the true
pose and the ``localizer``'s checkpoint gives the measured pose, which resets (psi) or
corrects (gated filter) the predictor (3-11). Feedback variants truth, atloc, posenet and
noisy_truth run side by side on the same disturbance draws; the chapter-3 bounds are
evaluated with the measured post-reset error, and an error budget eps* is derived.
"""

from pipeline.stage import Stage, register
from pipeline.stages.vision_loop.schema import VisionLoopConfig


def _inputs(cfg: VisionLoopConfig) -> tuple[str, ...]:
    planned = ("planner",) if cfg.loop.reference.source == "planned" else ()
    return ("landmarks", "localizer", *planned)


STAGE = register(
    Stage(
        name="vision_loop",
        schema=VisionLoopConfig,
        run="pipeline.stages.vision_loop.compute:run",
        inputs=_inputs,
        version="1",
        report="pipeline.stages.vision_loop.present:report",
        report_version="2",
        description="ch. 3 switched loop with the camera localizer as feedback, error budget",
    )
)
