"""Fixtures shared by every test package."""

from __future__ import annotations

import re
from collections.abc import Callable

import pytest

from pipeline.errors import ConfigError


def _raises_one_line_naming(build: Callable[[], object], key: str) -> None:
    """Assert that ``build()`` raises a :class:`ConfigError` of one line
    ``"<key>: <rule>"`` or ``"<key> (set by <the key interpolated into it>): <rule>"``."""
    with pytest.raises(ConfigError) as err:
        build()
    msg = str(err.value)
    assert re.match(rf"{re.escape(key)}( \(set by [\w.]+\))?: ", msg) and "\n" not in msg, msg


@pytest.fixture(scope="session")
def one_line_config_error() -> Callable[[Callable[[], object], str], None]:
    """:func:`_raises_one_line_naming`, for tests of config rules."""
    return _raises_one_line_naming
