"""Config tables read Klipper-style: every value checked where it is read.

One helper for every TOML table of the station's config, used by the
drivers (``[scanner]``, ``[trigger.<name>]``) and by the station itself
(``[station]``, ``[control]``, ``[web]`` ...). A module declares its keys as
:class:`Setting` rows (name, type, default, range, meaning) and reads a table
through a :class:`Section`, either all at once (:meth:`Section.read`) or key
by key as Klipper's ``configfile.py`` does::

    section = Section(table, owner="digitizer driver")
    views = section.getint("views", 90, minval=1, maxval=6400)
    speed = section.getfloat("speed_deg_s", 90.0, above=0)
    section.check_unknown()

Every refusal is one :class:`drivers.errors.DriverConfigError` naming the key
and the value (``views: must be 1..6400, got 0``). Drivers do not know which
file they were configured from: the station prefixes file and table
(``station.toml: [scanner] views: must be 1..6400, got 0``) and re-raises it
as its own ``ConfigError`` (:func:`station.config.table_errors`).

Types follow TOML: an integer is accepted where a float is wanted (``5`` for
``5.0``), ``true`` is never a number, a float is never an integer.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from drivers.errors import DriverConfigError


class _Required:
    """The default of a key that must be given."""

    def __repr__(self) -> str:
        return "REQUIRED"


#: Default of a key the table must set.
REQUIRED: Any = _Required()

#: TOML's names for the Python types a value may have.
_TYPE_NAMES: dict[type, str] = {str: "string", int: "integer", float: "float or integer",
                                bool: "boolean (true or false)", list: "array of strings"}


@dataclass(frozen=True)
class Setting:
    """One documented key of a table: its type, default, range and meaning.

    Attributes
    ----------
    name : str
        As written in the config file.
    kind : type
        ``str``, ``int``, ``float``, ``bool`` or ``list`` (of strings).
    default
        :data:`REQUIRED` when the key must be given; ``None`` for "not set".
    doc : str
        One line for the defaults table and the "required" message.
    minval, maxval, above, below : float, optional
        Inclusive (``minval``/``maxval``) or strict (``above``/``below``) bounds of a number.
    choices : tuple of str
        For a string: the values allowed.
    path : bool
        A string that is a path, resolved against the config file's folder.
    note : str
        Said after a range refusal (``"0: keep the device's own"``).
    """

    name: str
    kind: type
    default: Any = REQUIRED
    doc: str = ""
    minval: float | None = None
    maxval: float | None = None
    above: float | None = None
    below: float | None = None
    choices: tuple[str, ...] = ()
    path: bool = False
    note: str = ""

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    def read(self, section: Section) -> Any:
        """This key's value from ``section``, checked, default filled in."""
        s = section
        if self.kind is bool:
            return s.getboolean(self.name, self.default)
        if self.kind is int:
            return s.getint(self.name, self.default, minval=self.minval, maxval=self.maxval,
                            above=self.above, below=self.below, note=self.note, doc=self.doc)
        if self.kind is float:
            return s.getfloat(self.name, self.default, minval=self.minval, maxval=self.maxval,
                              above=self.above, below=self.below, note=self.note, doc=self.doc)
        if self.kind is list:
            return s.getlist(self.name, self.default, doc=self.doc)
        if self.choices:
            return s.getchoice(self.name, self.choices, self.default, doc=self.doc)
        if self.path:
            return s.getpath(self.name, self.default, doc=self.doc)
        return s.get(self.name, self.default, doc=self.doc)

    def check(self, value: Any, owner: str = "") -> Any:
        """``value`` checked as this key's (for constructors called without a config table)."""
        return self.read(Section({self.name: value}, owner=owner))


class Section:
    """One table of the config, read through range-checked getters.

    Parameters
    ----------
    values : mapping
        The table as parsed from TOML.
    owner : str
        Who reads it, for messages (``"ciclop driver"``: "unknown setting for
        the ciclop driver", "required by the ciclop driver"). Empty for the
        station's own tables ("unknown key").
    base_dir : Path, optional
        Relative paths (:meth:`getpath`) are resolved against it (the config
        file's folder); without it they are kept as written.
    """

    def __init__(self, values: Mapping[str, Any], *, owner: str = "", base_dir: Path | None = None) -> None:
        if not isinstance(values, Mapping):
            raise DriverConfigError("table", f"must be a table, got {_toml(values)}")
        self.values = values
        self.owner = owner
        self.base_dir = base_dir
        self._read: set[str] = set()

    def __contains__(self, key: object) -> bool:
        return key in self.values

    # -- getters ------------------------------------------------------------------------

    def get(self, key: str, default: Any = REQUIRED, *, doc: str = "") -> Any:
        """A string (``default`` when absent; may be ``None``)."""
        return self._typed(key, default, str, doc)

    def getint(self, key: str, default: Any = REQUIRED, *, minval: float | None = None,
               maxval: float | None = None, above: float | None = None, below: float | None = None,
               note: str = "", doc: str = "") -> Any:
        """An integer within the bounds given."""
        value = self._typed(key, default, int, doc)
        if value is not None and key in self.values:
            self._check_range(key, value, minval, maxval, above, below, note)
        return value

    def getfloat(self, key: str, default: Any = REQUIRED, *, minval: float | None = None,
                 maxval: float | None = None, above: float | None = None, below: float | None = None,
                 note: str = "", doc: str = "") -> Any:
        """A number (an integer is accepted) within the bounds given, as a float."""
        written = self._typed(key, default, float, doc)
        if written is None:
            return None
        value = float(written)
        if key in self.values:
            if math.isnan(value):
                raise DriverConfigError(key, "must be a number, got nan")
            self._check_range(key, written, minval, maxval, above, below, note)
        return value

    def getboolean(self, key: str, default: Any = REQUIRED, *, doc: str = "") -> Any:
        """``true`` or ``false``."""
        return self._typed(key, default, bool, doc)

    def getchoice(self, key: str, choices: Iterable[str], default: Any = REQUIRED, *, doc: str = "") -> Any:
        """A string that is one of ``choices``."""
        allowed = tuple(choices)
        value = self._typed(key, default, str, doc)
        if key in self.values and value not in allowed:
            raise DriverConfigError(key, f"must be one of {', '.join(allowed)}, got {_toml(value)}")
        return value

    def getpath(self, key: str, default: Any = REQUIRED, *, doc: str = "") -> Any:
        """A path as a string, resolved against ``base_dir`` when given and not empty."""
        value = self._typed(key, default, str, doc)
        if key in self.values and value and self.base_dir is not None:
            value = str((self.base_dir / Path(value).expanduser()).resolve())
        return value

    def getlist(self, key: str, default: Any = REQUIRED, *, doc: str = "") -> Any:
        """An array of strings (a new list: the default is never shared)."""
        value = self._typed(key, default, list, doc)
        if value is None:
            return None
        if key in self.values and not all(isinstance(item, str) for item in value):
            raise DriverConfigError(key, f"must be {_TYPE_NAMES[list]}, got {_toml(value)}")
        return list(value)

    # -- the whole table ----------------------------------------------------------------

    def read(self, settings: Sequence[Setting]) -> dict[str, Any]:
        """Every key of ``settings``, checked and defaulted; a key not among them is refused first."""
        self.check_unknown(s.name for s in settings)
        return {s.name: s.read(self) for s in settings}

    def check_unknown(self, known: Iterable[str] | None = None) -> None:
        """Refuse a key that is not in ``known`` (default: that no getter has read)."""
        names = set(self._read if known is None else known)
        for key in self.values:
            if key not in names:
                what = f"unknown setting for the {self.owner}" if self.owner else "unknown key"
                raise DriverConfigError(str(key), f"{what} (known: {', '.join(sorted(names))})")

    def fail(self, key: str, problem: str) -> NoReturn:
        """Refuse ``key`` for a reason the getters cannot check (the value is not repeated)."""
        raise DriverConfigError(key, problem)

    # -- checks -------------------------------------------------------------------------

    def _typed(self, key: str, default: Any, kind: type, doc: str) -> Any:
        self._read.add(key)
        if key not in self.values:
            if default is REQUIRED:
                by = f" by the {self.owner}" if self.owner else ""
                raise DriverConfigError(key, f"required{by}" + (f" ({doc})" if doc else ""))
            return list(default) if isinstance(default, list) else default
        value = self.values[key]
        wanted: tuple[type, ...] = (int, float) if kind is float else (kind,)
        # bool is an int in Python; `true` is not a number in TOML.
        if not isinstance(value, wanted) or (isinstance(value, bool) and kind is not bool):
            raise DriverConfigError(key, f"must be {_TYPE_NAMES[kind]}, got {_toml(value)}")
        return value

    @staticmethod
    def _check_range(key: str, value: float, minval: float | None, maxval: float | None,
                     above: float | None, below: float | None, note: str) -> None:
        ok = ((minval is None or value >= minval) and (maxval is None or value <= maxval)
              and (above is None or value > above) and (below is None or value < below))
        if not ok:
            hint = f" ({note})" if note else ""
            raise DriverConfigError(key, f"must be {range_text(minval, maxval, above, below)}{hint}, "
                                         f"got {_toml(value)}")


def range_text(minval: float | None = None, maxval: float | None = None, above: float | None = None,
               below: float | None = None) -> str:
    """``"1..6400"``, ``"positive"``, ``">= 0"``, ``"> 0 and <= 10"``: the bounds in words."""
    if minval is not None and maxval is not None and above is None and below is None:
        return f"{_number(minval)}..{_number(maxval)}"
    if above == 0 and minval is None and maxval is None and below is None:
        return "positive"
    parts = [f"{op} {_number(bound)}" for op, bound in
             ((">=", minval), (">", above), ("<=", maxval), ("<", below)) if bound is not None]
    return " and ".join(parts)


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def _toml(value: object) -> str:
    """A value as it would be written in the config file (``"fast"``, ``true``, ``-3``)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return repr(value)
