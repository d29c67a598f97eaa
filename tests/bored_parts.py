"""The bored procedural parts and scan settings the M3C2 and evidence tests share.

A bored part (a bracket's bore, a block's boss) is where scan-to-scan
comparison went wrong on held-out parts; both tests draw theirs the same way.
"""

from __future__ import annotations

import os

from bench.generate.parts import Part, make_part

#: Default seed of the bored-part tests (``SCAN_STATION_TEST_SEED`` draws another).
SEED = int(os.environ.get("SCAN_STATION_TEST_SEED", "48213977"))
POINTS = 30_000
PROFILE = "nextengine-macro"  # 0.1 mm noise
SIGMA_MM = 0.1


def bored_part(seed: int) -> Part:
    """The first prismatic part from ``seed`` on that has a bore or a boss."""
    for k in range(200):
        part = make_part(seed + k, "prismatic")
        if "bore" in part.name or "boss" in part.name:
            return part
    raise AssertionError(f"no bored part from seed {seed}")
