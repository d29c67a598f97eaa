"""Errors raised by the geometry core.

::

    CoreError
     ├── InputError (also ValueError)   a file or array the core cannot use
     │    ├── UnsupportedFormatError    a suffix no reader knows
     │    └── NotManifoldError          a mesh manifold3d will not take as a solid
     ├── RegistrationError              no trustworthy alignment was found
     └── ReflectionError                a change could not be carried into a model

Each message is one line that names the file (when there is one) and the
problem, so the CLI can print ``str(exc)`` as it is.
"""

from __future__ import annotations

from pathlib import Path


class CoreError(Exception):
    """Base of every error the geometry core raises on purpose."""


class InputError(CoreError, ValueError):
    """A file or array that cannot be used as input.

    Parameters
    ----------
    problem : str
        What is wrong, in a few words (``"no points"``, ``"NaN coordinates"``).
    path : str or Path, optional
        The file it came from.
    """

    def __init__(self, problem: str, path: str | Path | None = None) -> None:
        self.problem = problem
        self.path = None if path is None else Path(path)
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


class UnsupportedFormatError(InputError):
    """A file whose suffix no reader or writer knows."""


class NotManifoldError(InputError):
    """A mesh that manifold3d refuses as a solid (open, or edges of four faces)."""


class RegistrationError(CoreError):
    """No alignment passed its quality checks."""


class ReflectionError(CoreError):
    """A detected change could not be applied to the model."""
