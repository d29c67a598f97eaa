"""The geometry steps a scan cycle runs, and the flag that cancels it between them.

* :class:`PipelineSteps`: the core's register / detect / reflect functions,
  typed by the :class:`typing.Protocol` of each signature; a test or a bench
  passes its own (a real step wrapped, e.g. to raise) the way a driver is
  given a transport.
* Cancellation: a :class:`threading.Event` (the daemon's stop flag) checked
  at each stage boundary by :func:`check_cancelled`, which raises
  :class:`ScanAbandoned` there; :func:`at_boundaries` makes every stage start
  such a boundary. Nothing raises into a stage from outside (no exception
  from a signal handler), so a stage's own cleanup always runs.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from core.registration.result import Registration
from core.types import Geometry, PointCloud

if TYPE_CHECKING:  # the stages' result types; their modules are imported when a stage first runs
    import trimesh

    from core.cad.reflect import CadReflection
    from core.changes.detect import ChangeResult
    from core.changes.witness import EarlierScan
    from core.reflect.mesh import MeshReflection

#: ``stage(name)``: called as each step starts ("registering", "detecting", "reflecting", "rendering").
StageCallback = Callable[[str], None]


class ScanAbandoned(BaseException):
    """The cycle was cancelled (the station is stopping); raised only at a stage boundary.

    A BaseException, like KeyboardInterrupt: raised from a capture's progress
    callback too, it must pass through a driver's ``except Exception``.
    """


def check_cancelled(cancel: threading.Event | None) -> None:
    """Raise :class:`ScanAbandoned` at this boundary if ``cancel`` is set."""
    if cancel is not None and cancel.is_set():
        raise ScanAbandoned("station stopping")


def at_boundaries(stage: StageCallback, cancel: threading.Event | None) -> StageCallback:
    """``stage`` that first checks ``cancel``: every stage start is a boundary."""
    def boundary(name: str) -> None:
        check_cancelled(cancel)
        stage(name)

    return boundary


class RegisterStep(Protocol):
    """:func:`core.registration.align.register_geometry`."""

    def __call__(self, source: Geometry, target: Geometry, *, seed: int = 0) -> Registration: ...


class DetectStep(Protocol):
    """:func:`core.changes.detect.detect_changes`."""

    def __call__(self, reference: Geometry, scan: PointCloud, *, tolerance: float | None = None,
                 seed: int = 0, registration: Registration | None = None,
                 transform: np.ndarray | None = None,
                 provenance: np.ndarray | None = None,
                 witness: EarlierScan | None = None) -> ChangeResult: ...


class ReflectMeshStep(Protocol):
    """:func:`core.reflect.mesh.reflect_mesh`."""

    def __call__(self, model: trimesh.Trimesh, scan: PointCloud, *, changes: ChangeResult | None = None,
                 seed: int = 0, tolerance: float | None = None,
                 provenance: np.ndarray | None = None) -> MeshReflection: ...


class ReflectStepStep(Protocol):
    """:func:`core.cad.reflect.reflect_step`."""

    def __call__(self, model: Geometry, scan: PointCloud, *, seed: int = 0, tolerance: float | None = None,
                 transform: np.ndarray | None = None,
                 changes: ChangeResult | None = None) -> CadReflection: ...


@dataclass(frozen=True)
class PipelineSteps:
    """The geometry steps a cycle runs; None takes the core's own (imported when first used).

    A seam like a driver's transport: the daemon passes these through, so a
    caller (a test, a bench) can wrap a real step, e.g. to make it raise.
    Signatures are those of :func:`core.registration.align.register_geometry`,
    :func:`core.changes.detect.detect_changes`, :func:`core.reflect.mesh.reflect_mesh`
    and :func:`core.cad.reflect.reflect_step`.
    """

    register: RegisterStep | None = None
    detect: DetectStep | None = None
    reflect_mesh: ReflectMeshStep | None = None
    reflect_step: ReflectStepStep | None = None

    def resolved(self) -> PipelineSteps:
        """These steps with the core's filled in (the STEP one stays lazy: OCP is slow to import)."""
        register, detect, reflect_mesh = self.register, self.detect, self.reflect_mesh
        if register is None:
            from core.registration.align import register_geometry as register
        if detect is None:
            from core.changes.detect import detect_changes as detect
        if reflect_mesh is None:
            from core.reflect.mesh import reflect_mesh
        return PipelineSteps(register, detect, reflect_mesh, self.reflect_step)
