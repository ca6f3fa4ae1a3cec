"""Random streams: one numpy SeedSequence per component, derived from the scenario seed.

A component's stream is ``SeedSequence(seed, spawn_key=(crc32(name), index))``:
it depends only on the root seed, the component's name and its index, so
adding, removing or reordering other components never reshuffles it
(sensor 3's noise is the same whether there are 4 sensors or 40).

Names in use: ``"sensor"`` (index = sensor number), ``"uplink.fading"``,
``"uplink.errors"``, ``"uplink.service"``, the same for ``"downlink"``, and
``"arrivals"`` (Poisson verification arrivals).
"""

from __future__ import annotations

import zlib

import numpy as np


def component_seed(seed: int, name: str, index: int = 0) -> np.random.SeedSequence:
    """The SeedSequence of component ``name`` (number ``index``) under root ``seed``."""
    return np.random.SeedSequence(int(seed), spawn_key=(zlib.crc32(name.encode()), int(index)))


def component_rng(seed: int, name: str, index: int = 0) -> np.random.Generator:
    """A PCG64 Generator on :func:`component_seed` (for sequentially drawn streams)."""
    return np.random.Generator(np.random.PCG64(component_seed(seed, name, index)))
