"""What the history hands out and takes in: frozen records of versions, files and parts.

Light on purpose (no numpy, no SQLAlchemy): ``station history`` builds its
records from here without loading either (:mod:`station.history.listing`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from station.errors import HistoryError

if TYPE_CHECKING:
    import numpy as np

    from drivers.base import DeviceIdentity

#: The columns of the ``versions`` table, as :meth:`Version.from_columns` reads them
#: (``tests/test_history_listing.py`` holds them to :class:`station.history.models.VersionRow`).
VERSION_COLUMNS = (
    "id", "part_id", "station", "parent_id", "created", "trigger", "trigger_detail", "device_driver",
    "device_model", "device_serial", "device_firmware", "device_profile", "device_calibration_hash",
    "scan_units", "scan_points", "transform", "rmse", "fitness", "ambiguous", "level_of_detection",
    "regions", "model_format", "summary",
)
#: The columns of ``version_files`` a :class:`VersionFile` is made of, after ``version_id``.
FILE_COLUMNS = ("role", "sha256", "suffix", "size_bytes")


class UnknownPartError(HistoryError, LookupError):
    """No part has that name."""

    def __init__(self, name: str) -> None:
        self.name = name
        super().__init__(f"no part {name} (see `station part list`; `station part new {name}`)")


@dataclass(frozen=True)
class VersionFile:
    """One stored file of a version.

    ``cache_path`` is where the blob lives locally; with a shared database
    it is fetched there the first time :attr:`path` is read (``fetch``).
    """

    role: str
    sha256: str
    suffix: str
    size_bytes: int
    cache_path: Path
    fetch: Callable[[], Path] | None = field(default=None, compare=False, repr=False)

    @property
    def path(self) -> Path:
        """The blob as a local file (fetched from the database if needed)."""
        return self.fetch() if self.fetch is not None else self.cache_path


@dataclass(frozen=True)
class Part:
    """A workpiece with its own version tree and head."""

    id: int
    name: str
    created: datetime
    station: str
    head: int | None
    versions: int
    model: VersionFile | None

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "name": self.name, "created": self.created.isoformat(),
                "station": self.station, "head": self.head, "versions": self.versions,
                "model": None if self.model is None else {"sha256": self.model.sha256,
                                                          "suffix": self.model.suffix,
                                                          "size_bytes": self.model.size_bytes}}


@dataclass(frozen=True)
class Version:
    """A committed version, as read back from the history.

    ``transform`` is the ``(4, 4)`` scan-to-parent-model transform as nested
    lists (``None`` for version 1 without an initial model); ``regions`` are
    the change regions with the fields of ``changes.json``.
    """

    id: int
    parent: int | None
    created: datetime
    trigger: str
    trigger_detail: Mapping[str, Any]
    device: Mapping[str, str]
    units: str
    points: int
    transform: list[list[float]] | None
    rmse: float | None
    fitness: float | None
    ambiguous: bool
    level_of_detection: float | None
    regions: list[dict[str, Any]]
    model_format: str
    summary: Mapping[str, Any]
    files: Mapping[str, VersionFile]
    part: str = "default"
    station: str = ""

    def file(self, role: str) -> Path:
        """The blob path of a file role (``scan``, ``model``, ``deviation``...)."""
        try:
            return self.files[role].path
        except KeyError:
            raise HistoryError(f"version {self.id} has no {role} file "
                               f"(it has: {', '.join(sorted(self.files)) or 'none'})") from None

    def to_dict(self) -> dict[str, Any]:
        """The JSON form printed by ``history --json`` and ``show --json``."""
        return {
            "id": self.id, "parent": self.parent, "part": self.part, "station": self.station,
            "created": self.created.isoformat(),
            "trigger": self.trigger, "trigger_detail": dict(self.trigger_detail),
            "device": dict(self.device), "units": self.units, "points": self.points,
            "registration": {"transform": self.transform, "rmse": self.rmse,
                             "fitness": self.fitness, "ambiguous": self.ambiguous},
            "rmse": self.rmse, "fitness": self.fitness,
            "level_of_detection": self.level_of_detection,
            "regions": self.regions, "model_format": self.model_format,
            "summary": dict(self.summary),
            "files": {role: {"sha256": f.sha256, "path": str(f.cache_path), "size_bytes": f.size_bytes}
                      for role, f in sorted(self.files.items())},
        }

    @classmethod
    def from_columns(cls, row: Mapping[str, Any], files: Mapping[str, VersionFile], part: str) -> Version:
        """A version from its ``versions`` row (:data:`VERSION_COLUMNS` to values), file records
        by role and its part's name; the one reading of a row, whatever read it."""
        transform = None if row["transform"] is None else [list(r) for r in row["transform"]]
        return cls(
            id=row["id"], parent=row["parent_id"], created=utc(row["created"]), trigger=row["trigger"],
            trigger_detail=row["trigger_detail"] or {},
            device={"driver": row["device_driver"], "model": row["device_model"],
                    "serial": row["device_serial"], "firmware": row["device_firmware"],
                    "profile": row["device_profile"], "calibration_hash": row["device_calibration_hash"]},
            units=row["scan_units"], points=row["scan_points"], transform=transform, rmse=row["rmse"],
            fitness=row["fitness"], ambiguous=row["ambiguous"], level_of_detection=row["level_of_detection"],
            regions=list(row["regions"] or []), model_format=row["model_format"], summary=row["summary"] or {},
            files=files, part=part, station=row["station"],
        )


@dataclass
class NewVersion:
    """What the pipeline hands to :meth:`History.commit`.

    ``files`` maps a role to a finished file anywhere on disk (the pipeline's
    work dir); the history copies it into the blob store. ``identity`` is a
    :class:`drivers.base.DeviceIdentity` or a dict of its fields. ``parent``
    is the version the scan was compared with: head moves to the new
    version only if it is still ``parent`` (compare-and-set), otherwise the
    version is a branch. ``part`` is the part's name (None: the station's
    current part).
    """

    parent: int | None
    trigger: str
    files: Mapping[str, Path]
    identity: DeviceIdentity | Mapping[str, str] | None = None
    trigger_detail: Mapping[str, Any] = field(default_factory=dict)
    units: str = "mm"
    points: int = 0
    transform: np.ndarray | Sequence[Sequence[float]] | None = None   # (4, 4)
    rmse: float | None = None
    fitness: float | None = None
    ambiguous: bool = False
    level_of_detection: float | None = None
    regions: list[dict[str, Any]] = field(default_factory=list)
    model_format: str = ""
    summary: Mapping[str, Any] = field(default_factory=dict)
    part: str | None = None


@dataclass(frozen=True)
class Committed:
    """The outcome of a commit: the version, and whether head moved to it.

    ``moved_head`` is False when head had moved away from the version's
    parent meanwhile (another station's scan, a check-out): the version is
    then a branch beside ``head``.
    """

    version: Version
    moved_head: bool
    head: int | None

    @property
    def branch_note(self) -> str:
        """One line for the station's status and ``station scan --wait``; empty when head moved."""
        if self.moved_head:
            return ""
        return (f"version {self.version.id} of part {self.version.part} is a branch: head moved to "
                f"{self.head} while it was scanned (its parent is {self.version.parent}); "
                f"`station checkout {self.version.id}` to continue from it")


@dataclass(frozen=True)
class RecoveryReport:
    """What the start-up check found (and removed)."""

    integrity: str
    versions: int
    missing: list[str]
    corrupt: list[str]
    orphans_removed: list[Path]

    @property
    def ok(self) -> bool:
        return self.integrity == "ok" and not self.missing and not self.corrupt


def identity_dict(identity: DeviceIdentity | Mapping[str, str] | None) -> dict[str, str]:
    if identity is None:
        return {}
    fields = identity if isinstance(identity, Mapping) else asdict(identity)
    return {str(k): str(v) for k, v in fields.items()}


def finite_float(value: float | None) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def utc(value: datetime) -> datetime:
    """A database time as an aware UTC time (SQLite gives them back without a zone)."""
    return value if value.tzinfo else value.replace(tzinfo=UTC)


def plain(value: Any) -> Any:
    """JSON-safe copy (numpy values become Python numbers; NaN becomes None)."""
    from station.output import to_jsonable

    return to_jsonable(value)
