"""Stage ``localizer``: the AtLoc-style camera localizer and its PoseNet-style baseline
(Section 3.4, Table 3-1), scored on held-out test conditions beside a pixel lookup and the
pose-oracle floor.

Registration only (imports the schema, nothing heavy): ``compute.run`` trains and scores,
``present.report`` builds the report section.
"""

from pipeline.stage import Stage, register
from pipeline.stages.localizer.schema import LocalizerConfig

STAGE = register(Stage(name="localizer", schema=LocalizerConfig, run="pipeline.stages.localizer.compute:run",
                       inputs=("landmarks",), version="2", report="pipeline.stages.localizer.present:report",
                       report_version="5",
                       description="AtLoc-style localizer, PoseNet-style baseline, pixel kNN (Table 3-1)"))
