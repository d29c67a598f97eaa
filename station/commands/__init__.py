"""Sub-commands of ``station``: one module each, discovered by :mod:`station.cli`."""
