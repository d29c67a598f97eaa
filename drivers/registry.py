"""Named plug-ins (scanner drivers, trigger types) imported when first configured.

A registry maps the name a config file uses (``driver = "ciclop"``,
``type = "pedal"``) to a ``"module:attribute"`` target. The target is
imported only when a config names it, so the module that lists the plug-ins
imports none of them (no import circle with the plug-ins' base classes) and
a station without a NextEngine never loads pyusb.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from drivers.errors import DriverConfigError


class Registry:
    """Plug-ins by name.

    Parameters
    ----------
    what : str
        What a name names, for messages (``"driver"``, ``"trigger type"``).
    key : str
        The config key that holds the name (``"driver"``, ``"type"``).
    targets : mapping
        name -> ``"package.module:Attribute"`` (dotted attributes allowed:
        ``"m:Class.from_config"``).
    """

    def __init__(self, what: str, key: str, targets: Mapping[str, str]) -> None:
        self.what = what
        self.key = key
        self.targets = dict(targets)

    def names(self) -> tuple[str, ...]:
        """The registered names, sorted."""
        return tuple(sorted(self.targets))

    def load(self, name: object) -> Any:
        """The object registered as ``name``, imported now.

        Raises
        ------
        DriverConfigError
            ``name`` is missing (``None``) or not registered; names :attr:`key`.
        """
        known = ", ".join(self.names())
        if name is None:
            raise DriverConfigError(self.key, f"missing (one of: {known})")
        target = self.targets.get(str(name))
        if target is None:
            raise DriverConfigError(self.key, f"unknown {self.what} {name!r} (one of: {known})")
        module_name, _, attr = target.partition(":")
        obj: Any = importlib.import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj
