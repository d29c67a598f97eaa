"""Parts, stations and database-held files: one history for a shop.

Every existing version moves into part ``default`` (id 1) with its head;
versions gain ``part_id`` and ``station``; ``refs`` are per part; ``blobs``
and ``blob_chunks`` hold version files when the database is shared.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-18
"""

from __future__ import annotations

from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

DEFAULT_PART_ID = 1


def upgrade() -> None:
    parts = op.create_table(
        "parts",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("name", sa.String(128), nullable=False, unique=True),
        sa.Column("created", sa.DateTime(timezone=True), nullable=False),
        sa.Column("station", sa.String(128), nullable=False),
        sa.Column("model_sha256", sa.String(64), nullable=True),
        sa.Column("model_suffix", sa.String(16), nullable=False),
    )
    op.bulk_insert(parts, [{"id": DEFAULT_PART_ID, "name": "default", "created": datetime.now(UTC),
                            "station": "", "model_sha256": None, "model_suffix": ""}])
    if op.get_bind().dialect.name == "postgresql":
        # Explicit ids (the one above, rows copied in by hand) do not advance a serial's sequence.
        op.execute("SELECT setval(pg_get_serial_sequence('parts', 'id'), 1)")
        for table in ("versions", "version_files"):
            op.execute(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                       f"coalesce((SELECT max(id) FROM {table}), 0) + 1, false)")
    op.create_table(
        "stations",
        sa.Column("name", sa.String(128), primary_key=True),
        sa.Column("part_id", sa.Integer, sa.ForeignKey("parts.id"), nullable=False),
    )
    with op.batch_alter_table("versions") as batch:
        batch.add_column(sa.Column("part_id", sa.Integer, nullable=False,
                                   server_default=str(DEFAULT_PART_ID)))
        batch.add_column(sa.Column("station", sa.String(128), nullable=False, server_default=""))
        batch.create_foreign_key("fk_versions_part_id", "parts", ["part_id"], ["id"])
        batch.create_index("ix_versions_part_id_id", ["part_id", "id"])
    with op.batch_alter_table("versions") as batch:
        # Existing rows got the defaults; new rows always name both.
        batch.alter_column("part_id", server_default=None)
        batch.alter_column("station", server_default=None)
    old_refs = op.get_bind().execute(sa.text("SELECT name, version_id FROM refs")).all()
    op.drop_table("refs")
    refs = op.create_table(
        "refs",
        sa.Column("part_id", sa.Integer, sa.ForeignKey("parts.id"), primary_key=True),
        sa.Column("name", sa.String(32), primary_key=True),
        sa.Column("version_id", sa.Integer, sa.ForeignKey("versions.id"), nullable=True),
    )
    rows = [{"part_id": DEFAULT_PART_ID, "name": name, "version_id": version_id}
            for name, version_id in old_refs]
    if not any(row["name"] == "head" for row in rows):
        # Every part has a head row from its creation on: moving head is then always one UPDATE.
        rows.append({"part_id": DEFAULT_PART_ID, "name": "head", "version_id": None})
    op.bulk_insert(refs, rows)
    op.create_table(
        "blobs",
        sa.Column("sha256", sa.String(64), primary_key=True),
        sa.Column("size_bytes", sa.BigInteger, nullable=False),
        sa.Column("chunks", sa.Integer, nullable=False),
        sa.Column("created", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "blob_chunks",
        sa.Column("sha256", sa.String(64), sa.ForeignKey("blobs.sha256", ondelete="CASCADE"),
                  primary_key=True),
        sa.Column("seq", sa.Integer, primary_key=True),
        sa.Column("data", sa.LargeBinary, nullable=False),
    )


def downgrade() -> None:
    op.drop_table("blob_chunks")
    op.drop_table("blobs")
    old_refs = op.get_bind().execute(
        sa.text("SELECT name, version_id FROM refs WHERE part_id = :p"), {"p": DEFAULT_PART_ID}).all()
    op.drop_table("refs")
    refs = op.create_table(
        "refs",
        sa.Column("name", sa.String(32), primary_key=True),
        sa.Column("version_id", sa.Integer, sa.ForeignKey("versions.id"), nullable=True),
    )
    op.bulk_insert(refs, [{"name": n, "version_id": v} for n, v in old_refs])
    with op.batch_alter_table("versions") as batch:
        batch.drop_index("ix_versions_part_id_id")
        batch.drop_constraint("fk_versions_part_id", type_="foreignkey")
        batch.drop_column("station")
        batch.drop_column("part_id")
    op.drop_table("stations")
    op.drop_table("parts")
