"""What the ``station`` process loads only on first use.

``import open3d`` always imports its notebook helpers
``open3d.visualization.draw_plotly``, and with them dash, flask and
plotly: 0.2-0.3 s of a ``station register`` run that takes 1.5 s, for
functions the station never calls. :func:`defer_open3d_plotly` makes that
module load the first time one of its functions is called instead; until
then ``open3d.visualization.draw_plotly`` and friends are forwarding
functions, so a user who does call them gets the real thing.

This is process policy, so it belongs to the command line, not to
:mod:`core`: a program importing ``core`` gets Open3D exactly as Open3D
ships it.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import logging
import sys
import types
from collections.abc import Callable
from typing import Any

logger = logging.getLogger(__name__)

#: The module Open3D imports eagerly that pulls in dash and plotly.
PLOTLY_MODULE = "open3d.visualization.draw_plotly"


class _DeferredModule(types.ModuleType):
    """Stands in for a module: every public attribute is a function that loads it and forwards."""

    def __init__(self, name: str, load: Callable[[], types.ModuleType]) -> None:
        super().__init__(name, doc=f"{name}, loaded on first use (see station.lazy_imports)")
        self._load = load

    def __getattr__(self, attribute: str) -> Any:
        if attribute.startswith("__"):
            raise AttributeError(attribute)

        def forward(*args: Any, **kwargs: Any) -> Any:
            return getattr(self._load(), attribute)(*args, **kwargs)

        forward.__name__ = forward.__qualname__ = attribute
        forward.__doc__ = f"{self.__name__}.{attribute}, loaded on first call."
        return forward


class _DeferringFinder:
    """Answers the import of ``name`` with a :class:`_DeferredModule`, once.

    A meta path finder and loader by its methods, not by ``importlib.abc``'s
    base classes: importing those costs every ``station`` command (10-20 ms).
    """

    def __init__(self, name: str) -> None:
        self.name = name

    def find_spec(self, fullname: str, path: Any = None,
                  target: Any = None) -> importlib.machinery.ModuleSpec | None:
        if fullname != self.name:
            return None
        loader: Any = self  # a Loader by its methods (see above)
        return importlib.machinery.ModuleSpec(fullname, loader)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        return _DeferredModule(spec.name, self._load_real)

    def exec_module(self, module: types.ModuleType) -> None:
        # Only the first import is deferred; the real module loads from the
        # normal finders from now on.
        if self in sys.meta_path:
            sys.meta_path.remove(self)

    def _load_real(self) -> types.ModuleType:
        current = sys.modules.get(self.name)
        if current is not None and not isinstance(current, _DeferredModule):
            return current
        sys.modules.pop(self.name, None)
        logger.debug("loading %s on first use", self.name)
        return importlib.import_module(self.name)


def defer_open3d_plotly() -> None:
    """Make Open3D's plotly helpers load on first call, if Open3D is not imported yet.

    Without Open3D installed the finder is never asked (the module's parent
    package cannot import), so it is not looked for: that search costs a
    command that never uses Open3D.
    """
    if "open3d" in sys.modules:
        return
    if any(isinstance(f, _DeferringFinder) and f.name == PLOTLY_MODULE for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _DeferringFinder(PLOTLY_MODULE))
