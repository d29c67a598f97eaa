"""Copy a station's history (parts, versions, files, refs) into another database: ``station migrate``.

Order, so that an interruption leaves the target as it was (but for
unreferenced blobs, which its recovery removes):

1. parts are matched by name (an empty target part, such as every shop
   database's ``default``, is filled; one that has versions is refused
   unless renamed) and missing ones created;
2. every file is stored in the target (streamed into its database) and its
   hash checked against the source row;
3. one transaction inserts every version with new ids (the target's ids are
   the shop's), parents mapped, file rows, and sets each part's head;
4. every copied file is read back from the target and hashed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select, update

from station.errors import HistoryError
from station.history.models import PartRow, RefRow, VersionFileRow, VersionRow
from station.history.store import HEAD, History

logger = logging.getLogger(__name__)

_COPIED_COLUMNS = tuple(c.key for c in VersionRow.__table__.columns
                        if c.key not in ("id", "part_id", "parent_id", "station"))


@dataclass
class TransferReport:
    """What was copied: ``ids`` maps each source version id to its id in the target."""

    parts: dict[str, str] = field(default_factory=dict)
    ids: dict[int, int] = field(default_factory=dict)
    files: int = 0
    bytes: int = 0
    verified: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"parts": self.parts, "ids": {str(k): v for k, v in self.ids.items()}, "files": self.files,
                "bytes": self.bytes, "verified": self.verified}


def copy_history(source: History, target: History, renames: dict[str, str] | None = None) -> TransferReport:
    """Copy every part of ``source`` into ``target``; see the module docstring for the order.

    Raises
    ------
    HistoryError
        A target part of the same name already has versions, or a hash does not match.
    """
    renames = renames or {}
    report = TransferReport()
    source_parts = source.parts()
    target_parts = {p.name: p for p in target.parts()}
    taken = [p.name for p in source_parts
             if target_parts.get(renames.get(p.name, p.name)) and target_parts[renames.get(p.name, p.name)].versions]
    if taken:  # checked for every part before anything is written
        raise HistoryError(f"the target already has versions of part(s) {', '.join(taken)}: copy this station's "
                           f"under other names ({' '.join(f'--rename {n}=NEW' for n in taken)})")
    for part in source_parts:
        name = renames.get(part.name, part.name)
        existing = target_parts.get(name)
        if existing is None:
            target.new_part(name, None if part.model is None else part.model.path)
        elif part.model is not None and existing.model is None:
            _set_part_model(target, name, part.model.path)
        report.parts[part.name] = name
    with source._sessions() as session:
        rows = session.scalars(select(VersionRow).order_by(VersionRow.id)).all()
        part_names = dict(session.execute(select(PartRow.id, PartRow.name)).all())
        heads = dict(session.execute(select(RefRow.part_id, RefRow.version_id).where(RefRow.name == HEAD)).all())
        files = {row.id: [(f.role, f.sha256, f.suffix, f.size_bytes) for f in row.files] for row in rows}
        values = [{key: getattr(row, key) for key in _COPIED_COLUMNS} | {
            "id": row.id, "parent_id": row.parent_id, "part_id": row.part_id,
            "station": row.station or source.station} for row in rows]
    for version_files in files.values():
        for _role, sha, suffix, _size in version_files:
            path = (source.blobs.path_for(sha, suffix) if source.db_blobs is None
                    else source.db_blobs.fetch(sha, suffix))
            stored_sha, stored_size = target.put_file(path)
            if stored_sha != sha:
                raise HistoryError(f"{path}: its content hash is {stored_sha[:12]}..., the history says "
                                   f"{sha[:12]}...: run `station run`'s recovery check on the source first")
            report.files += 1
            report.bytes += stored_size
    with target._sessions.begin() as session:
        target_ids = dict(session.execute(select(PartRow.name, PartRow.id)).all())
        for value in values:
            part_id = target_ids[report.parts[part_names[value["part_id"]]]]
            row = VersionRow(**{key: value[key] for key in _COPIED_COLUMNS}, station=value["station"],
                             part_id=part_id, parent_id=report.ids.get(value["parent_id"]),
                             files=[VersionFileRow(role=r, sha256=s, suffix=x, size_bytes=n)
                                    for r, s, x, n in files[value["id"]]])
            session.add(row)
            session.flush()
            report.ids[value["id"]] = row.id
        for source_part_id, head in heads.items():
            if head is None:
                continue
            part_id = target_ids[report.parts[part_names[source_part_id]]]
            session.execute(update(RefRow).where(RefRow.part_id == part_id, RefRow.name == HEAD)
                            .values(version_id=report.ids[head]))
    report.verified = _verify(target, files)
    logger.info("copied %d versions (%d files) into %s", len(report.ids), report.files, target.url)
    return report


def _set_part_model(target: History, name: str, path: Any) -> None:
    sha, _ = target.put_file(path)
    with target._sessions.begin() as session:
        session.execute(update(PartRow).where(PartRow.name == name)
                        .values(model_sha256=sha, model_suffix=path.suffix.lower()))


def _verify(target: History, files: dict[int, list[tuple[str, str, str, int]]]) -> int:
    """Hash every copied file as the target stores it; the count checked."""
    checked = 0
    for version_files in files.values():
        for role, sha, suffix, _size in version_files:
            problem = (target.db_blobs.verify(sha) if target.db_blobs is not None
                       else target.blobs.verify(sha, suffix))
            if problem is not None:
                raise HistoryError(f"copied {role} file does not verify in the target: {problem}")
            checked += 1
    return checked
