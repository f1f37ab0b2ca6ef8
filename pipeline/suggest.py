"""The closest valid name for a mistyped key or option ("did you mean k_r?")."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


def did_you_mean(word: object, options: Iterable[object]) -> str:
    """`` (did you mean x?)`` for the option closest to ``word``, or ``""``."""
    close = difflib.get_close_matches(str(word), [str(o) for o in options], n=1)
    return f" (did you mean {close[0]}?)" if close else ""


def unknown_key_hint(err: Exception) -> str:
    """For an OmegaConf error about an unknown key (its ``key`` and ``parent_node``): the
    closest key of that node, or ``""``."""
    parent, key = getattr(err, "parent_node", None), getattr(err, "key", None)
    if key is None or not hasattr(parent, "keys"):
        return ""
    return did_you_mean(key, [k for k in parent.keys() if k != key])
