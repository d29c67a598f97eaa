"""The station: daemon, CLI, configuration, version history, systemd glue."""
