"""Stage ``landmarks``: the Section 3.4 world rendered in PyBullet and its pose dataset.

Registration only (imports the schema, nothing heavy): ``compute.run`` renders the
dataset, ``present.report`` builds the report section.
"""

from pipeline.stage import Stage, register
from pipeline.stages.landmarks.schema import LandmarksConfig

STAGE = register(Stage(name="landmarks", schema=LandmarksConfig, run="pipeline.stages.landmarks.compute:run",
                       version="4", report="pipeline.stages.landmarks.present:report", report_version="4",
                       description="PyBullet landmark world and rendered pose dataset (Section 3.4)"))
