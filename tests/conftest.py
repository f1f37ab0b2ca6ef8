"""Fixtures shared by every test package, and how ``make test`` spreads the suite over
processes (pytest-xdist: ``-n auto --dist loadgroup``)."""

from __future__ import annotations

import re
from collections.abc import Callable

import pytest

from pipeline.errors import ConfigError
from pipeline.runtime import available_cpus

# the tests that share the reliability suite's session-scoped reference store
# (tests/reliability/conftest.py): one worker computes it once for all of them
REFERENCE_GROUP = "reliability-reference"


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: one worker per CPU this process may use (affinity mask, SLURM's grant),
    the count a run's ``runtime`` defaults to."""
    return available_cpus()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Keep each test file on one xdist worker (``--dist loadgroup``), as a serial run
    has it: module fixtures (a smoke store, an MLflow DB) are built once, and the tests of
    a module that run in order on one store keep their order. The tests that use the
    reliability reference store form one group across files. Every test still works in
    its own temporary directories; the caches shared on disk (compositions, code hashes,
    held stage rules under ``pipeline/__pycache__``) are replaced atomically, so workers
    may write them at once."""
    for item in items:
        group = REFERENCE_GROUP if "reference" in getattr(item, "fixturenames", ()) \
            else item.path.relative_to(config.rootpath).as_posix()
        item.add_marker(pytest.mark.xdist_group(group))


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
