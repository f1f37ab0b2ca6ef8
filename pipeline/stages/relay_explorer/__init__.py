"""Stage ``relay_explorer``: the chapter-2 relay-explorer simulation (Section 2.4).

Registration only (imports the schema, nothing heavy): the runs live in
:mod:`.compute`, the report section in :mod:`.present`, and the calibration search of the
three design values the paper omits in :mod:`.calibrate`.
"""

from pipeline.stage import Stage, register
from pipeline.stages.relay_explorer.schema import RelayExplorerConfig

STAGE = register(Stage(name="relay_explorer", schema=RelayExplorerConfig,
                       run="pipeline.stages.relay_explorer.compute:run",
                       report="pipeline.stages.relay_explorer.present:report",
                       version="4", report_version="5",
                       description="chapter 2: relay-explorer simulation, bounds, calibration, Monte Carlo"))
