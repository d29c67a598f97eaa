"""Alembic migrations of the history schema, run programmatically by :func:`station.history.schema.migrate_engine`."""
