"""The chapter-3 camera experiment's vision code (Section 3.4).

``render`` (PyBullet DIRECT / TinyRenderer helpers), ``world`` (the landmark world, the
camera mount, parallel frame rendering), ``appearance`` (per-frame appearance
randomisation), ``trajectories`` (the robot poses of each trajectory family), ``dataset``
(the on-disk pose-dataset format), ``evaluation`` (errors, baselines, statistics over
seeds) and ``training`` (Lightning training of the localizer). Kept apart from the
backbone (runner, store, config, tracking) and from the stages that use it.

This module imports nothing, so config schemas may read its constants.
"""

PILLAR_HALF_WIDTH = 0.15  # m, a landmark pillar's half width (0.3 m x 0.3 m x 0.5 m)
ROBOT_RADIUS = 0.17       # m, the Kobuki-like base: the camera never gets closer to a pillar face
