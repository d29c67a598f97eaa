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
    Named pointers; ``head`` is the version the next scan is compared with.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Float, ForeignKey, Integer, String, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


class Base(DeclarativeBase):
    pass


class VersionRow(Base):
    __tablename__ = "versions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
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

    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    version_id: Mapped[int | None] = mapped_column(ForeignKey("versions.id"), nullable=True)
