"""Trigger inputs: what tells the station to scan.

Each trigger runs its own reader thread and hands :class:`TriggerEvent`
values to the daemon through a callback (the daemon puts them on its
queue). :func:`trigger_from_config` builds one from a ``[trigger.<name>]``
table.
"""

from drivers.triggers.base import Trigger, TriggerEvent, trigger_from_config

__all__ = ["Trigger", "TriggerEvent", "trigger_from_config"]
