"""Errors the shell reports as one line and a non-zero exit (no traceback)."""


class DwellError(RuntimeError):
    """Base class: ``str(err)`` is a complete one-line message for the user."""


class ConfigError(DwellError, ValueError):
    """A config value breaks its schema; the message names the full dotted key."""


class DataError(DwellError):
    """An input file is missing, truncated or corrupt; the message names the file."""


class TrainingDiverged(DwellError):
    """A training's loss, step or data became NaN or infinite; the message names the stage
    and the key most likely responsible (a learning rate, a damping, a gain)."""
