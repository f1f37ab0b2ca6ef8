"""Value overrides applied without Hydra (pipeline.overrides): read as Hydra's grammar
reads them, or left to Hydra."""

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser

from pipeline import overrides
from pipeline.config import PROJECT_ROOT

# values of every kind Hydra's grammar has, and near misses of each
VALUES = ["0", "-0", "+3", "12", "007", "1_000", "1.5", "-1.5e-3", "1.", "1.e5", ".5", "-.5", "1e5", "1E+5",
          "00.5", "0.0", "1.5_0", "1.5.2", "1e5x", "0x10", "1j", "1e", "1e+", "0e0", "-0.0", "inf", "-inf",
          "nan", "NaN", "Inf", "true", "True", "TRUE", "false", "null", "NULL", "none", "None", "abc", "a-b",
          "x-1", "a.b", "a.5e3", "/tmp/x_y", "/tmp/a.b-c", "_x", "True_x", "truex", "inf/x", "nan_value",
          "null/x", "a..b", "a/", "-", "/", "a.", "_", "x/1.5", "-a", "1-2", "1a", "e5", "_1e5", "./x", "..",
          "é", "٣", "'a'", '"a"', "[1,2]", "{a:1}", "${x}", "a b", "a,b", "a:b", "a=b", "a\\,b", "", "1,2"]


@pytest.mark.parametrize("text", VALUES)
def test_a_value_is_read_as_hydra_reads_it_or_left_to_hydra(text):
    try:
        ours = overrides.value(text)
    except ValueError:
        return  # left to Hydra
    theirs = OverridesParser.create().parse_override(f"k={text}").value()
    assert (ours, type(ours)) == (theirs, type(theirs))


def test_the_shipped_values_of_each_kind_are_taken():
    assert [overrides.value(v) for v in ("-1", "0.25", "1e-3", "True", "null", "/tmp/run-1/data")] == [
        -1, 0.25, 0.001, True, None, "/tmp/run-1/data"]


GROUPS = overrides.groups(PROJECT_ROOT / "conf")


def test_config_groups_and_anything_but_a_plain_key_are_left_to_hydra():
    assert {"experiment", "tracking", "localizer", "hydra/help"} <= GROUPS
    taken = ["a.b=1", "seed=3", "x_y-z.w=abc"]
    left = ["tracking=none", "experiment=smoke", "+a=1", "~a", "a", "a[0]=1", "a/b=1", "hydra/help=x",
            "a=[1,2]", "a=1,2", "a@b=1", "a.b=${x}", ".a=1"]
    assert all(overrides.leaf(o, GROUPS) is not None for o in taken)
    assert all(overrides.leaf(o, GROUPS) is None for o in left)


def test_a_command_line_splits_into_one_run_before_and_its_trailing_value_overrides():
    cuts = list(overrides.split(["experiment=smoke", "a.x=1", "b=2", "c.y=z"], PROJECT_ROOT / "conf"))
    assert [(base, [k for k, _ in leaves]) for base, leaves in cuts] == [
        (("experiment=smoke", "a.x=1", "b=2"), [("c", "y")]),
        (("experiment=smoke", "a.x=1"), [("b",), ("c", "y")]),
        (("experiment=smoke",), [("a", "x"), ("b",), ("c", "y")]),
    ]
    # not only at the end: all value overrides out, the rest kept in order
    assert list(overrides.split(["a.x=1", "tracking=none", "b=[1]"], PROJECT_ROOT / "conf")) == [
        (("tracking=none", "b=[1]"), [(("a", "x"), 1)])]
    # moved after an override that sets the same key: their order would change, so Hydra's
    assert list(overrides.split(["a.x=2", "a.x=[1]"], PROJECT_ROOT / "conf")) == []
    assert list(overrides.split(["a.x=2", "a=[1]"], PROJECT_ROOT / "conf")) == []
    # at the end they stay last, in order: the last one wins, as in Hydra
    assert list(overrides.split(["a.x=[1]", "a.x=2", "a.x=3"], PROJECT_ROOT / "conf")) == [
        (("a.x=[1]", "a.x=2"), [(("a", "x"), 3)]), (("a.x=[1]",), [(("a", "x"), 2), (("a", "x"), 3)])]
    assert list(overrides.split(["tracking=none", "tracking.uri=x"], PROJECT_ROOT / "conf")) == [
        (("tracking=none",), [(("tracking", "uri"), "x")])]


def test_only_existing_leaves_are_set_and_the_kept_copy_is_not_changed():
    plain = {"a": {"x": 1, "l": [1], "d": {"k": 1}, "i": "${b}"}, "b": 2}
    assert overrides.apply(plain, [(("a", "x"), 4), (("a", "i"), "w"), (("a", "x"), 5)]) == {
        "a": {"x": 5, "l": [1], "d": {"k": 1}, "i": "w"}, "b": 2}
    assert plain["a"]["x"] == 1
    for path in (("a", "new"), ("a", "l"), ("a", "d"), ("c", "x"), ("b", "x")):
        assert overrides.apply(plain, [(path, 1)]) is None
