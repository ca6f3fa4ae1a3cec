"""The logged scenario values replay computes with, checked for their type once.

docs/model.md section 4.6: the metadata record ``scenario`` holds the resolved
scenario. Replay reads only a few of its keys (the rest may be of another cosim
version); an edited or damaged log may hold anything there, so those few are
checked here and a wrong one is refused as a :class:`~cosim.errors.LogError`
naming the dotted key, instead of failing deep in the arithmetic.
"""

from __future__ import annotations

from typing import Any

from cosim.errors import LogError

__all__ = ["check_logged_scenario"]


def _number(x: Any) -> bool:  # a real number [unit of the key]
    return isinstance(x, int | float) and not isinstance(x, bool)


def _count(x: Any) -> bool:  # an integer >= 0 [1]
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def _state(x: Any) -> bool:  # a list of numbers or nulls
    return isinstance(x, list) and all(v is None or _number(v) for v in x)


def _text(x: Any) -> bool:
    return isinstance(x, str)


#: dotted key -> (test, what it must be)
_KEYS = {
    "run.mode": (_text, "a string"),
    "run.duration": (_number, "a number [s]"),
    "sensing.ks": (_count, "an integer >= 0"),
    "plant.model": (_text, "a string"),
    "plant.x0": (_state, "a list of numbers"),
    "network.bandwidth_total": (_number, "a number [Hz]"),
}


def check_logged_scenario(path: str, scenario: Any) -> None:
    """:class:`LogError` naming ``path`` and the key if a value replay uses has the wrong type.

    Absent keys are fine (replay uses defaults), and so is a scenario that is not a dict.
    """
    if not isinstance(scenario, dict):
        return
    for dotted, (ok, what) in _KEYS.items():
        node: Any = scenario
        for part in dotted.split("."):
            node = node.get(part, _ABSENT) if isinstance(node, dict) else _ABSENT
        if node is not _ABSENT and node is not None and not ok(node):
            shown = ascii(node)  # control characters escaped: one line
            shown = shown if len(shown) <= 40 else shown[:37] + "..."
            raise LogError(f"{path}: scenario metadata: {dotted} must be {what}, got {shown}")


_ABSENT = object()
