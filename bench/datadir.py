"""Where the benchmarks find the real data: the data folder beside the clone.

The same folder the tests read (``tests/conftest.py``'s ``DATA``), and the
same override: ``SCAN_STATION_DATA``. It holds the Staunton knight STL and the
Stanford bunny range scans with their notes; a user's clone does not need it.
"""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SCAN_STATION_DATA", ROOT.parent / "shared" / "data"))
#: The Staunton chess knight (MIT; its notes are beside it).
KNIGHT = DATA / "knight.stl"
