"""SQLAlchemy 2.0 models of the version history.

Portable types only (Integer, String, Float, Boolean, DateTime, JSON), so
the same schema runs on SQLite and PostgreSQL. The schema itself is made by
the Alembic migrations in :mod:`station.history.migrations`; these classes
must match the latest migration (``tests/test_history.py`` checks it).

Tables
------
versions
    One row per committed scan. ``parent_id`` makes history a tree.
version_files
    The content-addressed files of a version, one row per ``role``
    (``scan``, ``model``, ``deviation``, ``histogram``, ``changes``,
    ``labels``); ``sha256`` names the blob under ``<data_dir>/blobs``.
refs
    Named pointers of a part; ``head`` is the version its next scan is compared with.
parts
    One row per part (a workpiece with its own version tree); its starting
    model is a blob (``model_sha256``), the part ``default`` holds the
    history of a station from before parts existed.
stations
    Each station's name and the part its next scan belongs to.
blobs, blob_chunks
    The files themselves when the database is shared (PostgreSQL): each
    blob's bytes in ordered chunks, so files are streamed, never held whole.
    On SQLite files stay in ``<data_dir>/blobs`` and these tables stay empty.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


class Base(DeclarativeBase):
    pass


class PartRow(Base):
    __tablename__ = "parts"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(128), nullable=False, unique=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
    station: Mapped[str] = mapped_column(String(128), nullable=False, default="")
    model_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    model_suffix: Mapped[str] = mapped_column(String(16), nullable=False, default="")


class StationRow(Base):
    __tablename__ = "stations"

    name: Mapped[str] = mapped_column(String(128), primary_key=True)
    part_id: Mapped[int] = mapped_column(ForeignKey("parts.id"), nullable=False)


class VersionRow(Base):
    __tablename__ = "versions"
    __table_args__ = (Index("ix_versions_part_id_id", "part_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    part_id: Mapped[int] = mapped_column(ForeignKey("parts.id"), nullable=False)
    station: Mapped[str] = mapped_column(String(128), nullable=False, default="")
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("versions.id"), nullable=True, index=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
    trigger: Mapped[str] = mapped_column(String(64), nullable=False)
    trigger_detail: Mapped[dict[str, Any]] = mapped_column(JSON, nullable=False, default=dict)
    device_driver: Mapped[str] = mapped_column(String(64), nullable=False, default="")
    device_model: Mapped[str] = mapped_column(String(128), nullable=False, default="")
    device_serial: Mapped[str] = mapped_column(String(128), nullable=False, default="")
    device_firmware: Mapped[str] = mapped_column(String(128), nullable=False, default="")
    device_profile: Mapped[str] = mapped_column(String(128), nullable=False, default="")
    device_calibration_hash: Mapped[str] = mapped_column(String(128), nullable=False, default="")
    scan_units: Mapped[str] = mapped_column(String(16), nullable=False, default="mm")
    scan_points: Mapped[int] = mapped_column(Integer, nullable=False, default=0)
    transform: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    rmse: Mapped[float | None] = mapped_column(Float, nullable=True)
    fitness: Mapped[float | None] = mapped_column(Float, nullable=True)
    ambiguous: Mapped[bool] = mapped_column(Boolean, nullable=False, default=False)
    level_of_detection: Mapped[float | None] = mapped_column(Float, nullable=True)
    regions: Mapped[list[dict[str, Any]]] = mapped_column(JSON, nullable=False, default=list)
    model_format: Mapped[str] = mapped_column(String(16), nullable=False, default="")
    summary: Mapped[dict[str, Any]] = mapped_column(JSON, nullable=False, default=dict)

    files: Mapped[list[VersionFileRow]] = relationship(
        back_populates="version", cascade="all, delete-orphan", lazy="selectin")


class VersionFileRow(Base):
    __tablename__ = "version_files"
    __table_args__ = (UniqueConstraint("version_id", "role", name="uq_version_files_role"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    version_id: Mapped[int] = mapped_column(ForeignKey("versions.id"), nullable=False, index=True)
    role: Mapped[str] = mapped_column(String(32), nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False, index=True)
    suffix: Mapped[str] = mapped_column(String(16), nullable=False, default="")
    size_bytes: Mapped[int] = mapped_column(Integer, nullable=False, default=0)

    version: Mapped[VersionRow] = relationship(back_populates="files")


class RefRow(Base):
    __tablename__ = "refs"

    part_id: Mapped[int] = mapped_column(ForeignKey("parts.id"), primary_key=True)
    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    version_id: Mapped[int | None] = mapped_column(ForeignKey("versions.id"), nullable=True)


class BlobRow(Base):
    __tablename__ = "blobs"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    chunks: Mapped[int] = mapped_column(Integer, nullable=False)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)


class BlobChunkRow(Base):
    __tablename__ = "blob_chunks"

    sha256: Mapped[str] = mapped_column(ForeignKey("blobs.sha256", ondelete="CASCADE"), primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    data: Mapped[bytes] = mapped_column(LargeBinary, nullable=False)
