"""Errors raised by the station layer.

::

    StationError
     ├── ConfigError        a bad or unknown value in the station's TOML
     ├── HistoryError       the version store cannot do what was asked
     │    └── UnknownVersionError
     └── DaemonError        the running daemon could not be reached or refused
"""

from __future__ import annotations


class StationError(Exception):
    """Base of the station layer's errors."""


class ConfigError(StationError):
    """A configuration value is missing, wrong or unknown."""


class HistoryError(StationError):
    """The version history cannot do what was asked."""


class UnknownVersionError(HistoryError, LookupError):
    """No version has that id."""


class DaemonError(StationError):
    """No daemon answered on the control socket, or it refused the request."""
