"""Alembic environment: always run from :func:`station.history.store.migrate` with a live connection."""

from __future__ import annotations

import logging

from alembic import context

from station.history.models import Base

connection = context.config.attributes.get("connection")
if connection is None:  # pragma: no cover - only the station drives these migrations
    raise RuntimeError("station history migrations run through station.history.store.migrate()")

# Alembic's INFO lines ("Context impl SQLiteImpl.", "Running upgrade ...") are
# our debug detail: shown with -vv, not on every `station web` start.
logging.getLogger("alembic").setLevel(
    logging.DEBUG if logging.getLogger().isEnabledFor(logging.DEBUG) else logging.WARNING)
context.configure(connection=connection, target_metadata=Base.metadata,
                  render_as_batch=True, transaction_per_migration=True)
with context.begin_transaction():
    context.run_migrations()
