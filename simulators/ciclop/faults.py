"""The Horus firmware simulator's named faults (after OctoPrint's virtual printer)."""

from __future__ import annotations

from dataclasses import dataclass

BANNER = "Horus 0.2 ['$' for help]"


@dataclass
class HorusFaults:
    """Named faults. Command lines count from 1 after each power-up.

    Attributes
    ----------
    no_banner : bool
        Never print the banner (other firmware, or a dead board).
    banner : str
        The banner text (``"Horus 0.1 ['$' for help]"``: the old firmware).
    stall_at_move : int or None
        The board hangs half way through this move: the table stops, nothing is answered again.
    stop_answering_after : int or None
        After this many command lines, read but never answer.
    drop_after : int or None
        After this many command lines, close the port (the USB cable is pulled).
    garbage_at : int or None
        Before answering this command line, send a burst of line noise.
    """

    no_banner: bool = False
    banner: str = BANNER
    stall_at_move: int | None = None
    stop_answering_after: int | None = None
    drop_after: int | None = None
    garbage_at: int | None = None
