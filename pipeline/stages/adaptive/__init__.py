"""Stage ``adaptive``: the multi-timescale DNN adaptive tracking loop of chapter 4.

Cases A, B, C x seeds in one batched closed loop with Levenberg-Marquardt retraining on
measured data (``compute``); its report section carries chapter 4: the seed-aware
Table 4-1, the retraining table, the audit rows and Figures 4-3 to 4-9 (``present``).
``python -m pipeline.stages.adaptive.tune`` regenerates the held-out-seed comparison that
chose the retraining design. Importing this package loads only the schema.
"""

from pipeline.stage import Stage, register
from pipeline.stages.adaptive.schema import AdaptiveConfig

STAGE = register(
    Stage(
        name="adaptive",
        schema=AdaptiveConfig,
        run="pipeline.stages.adaptive.compute:run",
        inputs=("drift_pretrain",),
        version="3",
        report="pipeline.stages.adaptive.present:report",
        report_version="2",
        description="ch. 4 closed loop, cases A/B/C x seeds, with retraining",
    )
)
