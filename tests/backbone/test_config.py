from dataclasses import dataclass, field

import pytest
from omegaconf import OmegaConf

from pipeline.config import param, validate
from pipeline.errors import ConfigError


@dataclass
class Inner:
    radius: float = param(1.0, gt=0)


@dataclass
class Schema:
    k: float = param(1.0, gt=0, doc="gain")
    dt: float = param(0.01, gt=0)
    gains: list[float] = param([1.0, 2.0], ge=0)
    inner: Inner = field(default_factory=Inner)
    lo: float = 0.0
    hi: float = 1.0

    def problems(self):
        if self.lo >= self.hi:
            yield "lo", f"must be < hi ({self.hi})"


def test_valid_config_becomes_schema_object():
    obj = validate(Schema, OmegaConf.create({"k": 2, "inner": {"radius": 0.5}}), "stage")
    assert isinstance(obj, Schema) and obj.k == 2.0 and obj.inner.radius == 0.5


@pytest.mark.parametrize("node, expected", [
    ({"k": -1}, "stage.k: must be > 0"),
    ({"dt": 0}, "stage.dt: must be > 0"),
    ({"gains": [1.0, -2.0]}, "stage.gains: must be >= 0"),
    ({"inner": {"radius": -3}}, "stage.inner.radius: must be > 0"),
    ({"k": "abc"}, "stage.k:"),
    ({"typo": 1}, "stage.typo:"),
    ({"lo": 2.0}, "stage.lo: must be < hi"),
])
def test_invalid_config_is_one_line_naming_the_key(node, expected):
    with pytest.raises(ConfigError) as err:
        validate(Schema, OmegaConf.create(node), "stage")
    message = str(err.value)
    assert message.startswith(expected)
    assert "\n" not in message


def test_missing_node_is_reported():
    with pytest.raises(ConfigError, match="^stage: missing config node"):
        validate(Schema, None, "stage")
