"""Random streams: one numpy SeedSequence per component, derived from the scenario seed.

A component's stream is ``SeedSequence(seed, spawn_key=(crc32(name), index))``:
it depends only on the root seed, the component's name and its index, so
adding, removing or reordering other components never reshuffles it
(sensor 3's noise is the same whether there are 4 sensors or 40).

Names in use (:data:`COMPONENTS`): ``"sensor"`` (index = sensor number),
``"uplink.fading"``, ``"uplink.errors"``, ``"uplink.service"``, the same for
``"downlink"``, and ``"arrivals"`` (Poisson verification arrivals); a loop of
several other than the first prefixes them with ``loop/<name>/``
(:func:`stream_name`). Two names with the same CRC-32 would draw the same
numbers, so a scenario whose loops' names collide is refused
(:func:`first_collision`; docs/model.md section 3.4).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

COMPONENTS = ("sensor", "arrivals", "uplink.fading", "uplink.errors", "uplink.service",
              "downlink.fading", "downlink.errors", "downlink.service")
"""The components of a loop that draw random numbers (their stream names)."""


def stream_name(loop: str, component: str) -> str:
    """The random-stream name of a component of the loop whose streams are keyed ``loop``.

    ``""`` (the loop of a scenario without ``[[loops]]``, and the first loop of one
    with them): the component's own name, today's streams; any other loop:
    ``loop/<name>/<component>``. So a loop's draws depend on its name only, never on
    the other loops, and adding a loop changes no draw of the loops already there.
    """
    return component if not loop else f"loop/{loop}/{component}"


def first_collision(loops: Sequence[str]) -> tuple[str, str] | None:
    """Two of the loops (stream keys, as :func:`stream_name` takes them) some of whose
    components' stream names have the same CRC-32, so the same draws; None if none do."""
    seen: dict[int, str] = {}
    for loop in loops:
        for c in COMPONENTS:
            h = name_key(stream_name(loop, c))
            other = seen.setdefault(h, loop)
            if other != loop:
                return other, loop
    return None


def name_key(name: str) -> int:
    """The spawn-key word of stream ``name``: its CRC-32 (equal keys, equal draws)."""
    return zlib.crc32(name.encode())


def component_seed(seed: int, name: str, index: int = 0) -> np.random.SeedSequence:
    """The SeedSequence of component ``name`` (number ``index``) under root ``seed``."""
    return np.random.SeedSequence(int(seed), spawn_key=(name_key(name), int(index)))


def component_rng(seed: int, name: str, index: int = 0) -> np.random.Generator:
    """A PCG64 Generator on :func:`component_seed` (for sequentially drawn streams)."""
    return np.random.Generator(np.random.PCG64(component_seed(seed, name, index)))
