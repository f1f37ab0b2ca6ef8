"""The chapter-3 camera experiment's vision code (Section 3.4).

``render`` (PyBullet DIRECT / TinyRenderer helpers), ``world`` (the landmark world, the
camera mount, appearance draws and parallel frame rendering), ``dataset`` (the on-disk
pose-dataset format) and ``training`` (Lightning training of the localizer). Kept apart
from the backbone (runner, store, config, tracking) and from the stages that use it.
"""
