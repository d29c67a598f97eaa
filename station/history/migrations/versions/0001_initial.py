"""Initial history schema: versions, version_files, refs.

Revision ID: 0001
Revises:
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "versions",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("parent_id", sa.Integer, sa.ForeignKey("versions.id"), nullable=True),
        sa.Column("created", sa.DateTime(timezone=True), nullable=False),
        sa.Column("trigger", sa.String(64), nullable=False),
        sa.Column("trigger_detail", sa.JSON, nullable=False),
        sa.Column("device_driver", sa.String(64), nullable=False),
        sa.Column("device_model", sa.String(128), nullable=False),
        sa.Column("device_serial", sa.String(128), nullable=False),
        sa.Column("device_firmware", sa.String(128), nullable=False),
        sa.Column("device_profile", sa.String(128), nullable=False),
        sa.Column("device_calibration_hash", sa.String(128), nullable=False),
        sa.Column("scan_units", sa.String(16), nullable=False),
        sa.Column("scan_points", sa.Integer, nullable=False),
        sa.Column("transform", sa.JSON, nullable=True),
        sa.Column("rmse", sa.Float, nullable=True),
        sa.Column("fitness", sa.Float, nullable=True),
        sa.Column("ambiguous", sa.Boolean, nullable=False),
        sa.Column("level_of_detection", sa.Float, nullable=True),
        sa.Column("regions", sa.JSON, nullable=False),
        sa.Column("model_format", sa.String(16), nullable=False),
        sa.Column("summary", sa.JSON, nullable=False),
    )
    op.create_index("ix_versions_parent_id", "versions", ["parent_id"])
    op.create_table(
        "version_files",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("version_id", sa.Integer, sa.ForeignKey("versions.id"), nullable=False),
        sa.Column("role", sa.String(32), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("suffix", sa.String(16), nullable=False),
        sa.Column("size_bytes", sa.Integer, nullable=False),
        sa.UniqueConstraint("version_id", "role", name="uq_version_files_role"),
    )
    op.create_index("ix_version_files_version_id", "version_files", ["version_id"])
    op.create_index("ix_version_files_sha256", "version_files", ["sha256"])
    op.create_table(
        "refs",
        sa.Column("name", sa.String(32), primary_key=True),
        sa.Column("version_id", sa.Integer, sa.ForeignKey("versions.id"), nullable=True),
    )


def downgrade() -> None:
    op.drop_table("refs")
    op.drop_index("ix_version_files_sha256", "version_files")
    op.drop_index("ix_version_files_version_id", "version_files")
    op.drop_table("version_files")
    op.drop_index("ix_versions_parent_id", "versions")
    op.drop_table("versions")
