"""Alembic environment: always run from :func:`station.history.store.migrate` with a live connection."""

from __future__ import annotations

from alembic import context

from station.history.models import Base

connection = context.config.attributes.get("connection")
if connection is None:  # pragma: no cover - only the station drives these migrations
    raise RuntimeError("station history migrations run through station.history.store.migrate()")

context.configure(connection=connection, target_metadata=Base.metadata,
                  render_as_batch=True, transaction_per_migration=True)
with context.begin_transaction():
    context.run_migrations()
