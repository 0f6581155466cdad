"""One run seed derives every component's seed, so a run is reproducible."""

from __future__ import annotations

import zlib

import numpy as np


def derive_seed(run_seed: int, component: str, index: int = 0) -> int:
    """A 32-bit seed for `component` number `index`, independent of the others."""
    tag = zlib.crc32(component.encode())
    return int(np.random.SeedSequence([run_seed, tag, index]).generate_state(1)[0])
