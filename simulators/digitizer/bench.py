"""The whole simulated Digitizer bench in one process: board on a pty, camera on a socket.

:class:`DigitizerSimulator` puts a workpiece on the turntable in a seeded
random rest pose, serves the DGZ firmware on a pty (:class:`PtyBoard`) and
the camera's frames on a Unix socket (:class:`CameraServer`); each frame is
rendered from the board's current angle and laser state. The workpiece file
is watched: when it changes (the designer carved it), it is re-read and
put down again in a new pose.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from core.capture.calibration import ScannerCalibration
from core.errors import InputError
from simulators.clock import Clock
from simulators.digitizer.camera import CameraServer
from simulators.digitizer.firmware import FirmwareFaults, PtyBoard
from simulators.digitizer.scene import (
    BenchOptics,
    Renderer,
    Scene,
    SceneObject,
    constant_albedo,
    table_mesh,
)
from simulators.physics import random_rest_pose
from simulators.workpiece import Workpiece, WorkpieceFile

logger = logging.getLogger(__name__)

#: Albedo (red channel) of the workpiece and of the platter.
WORKPIECE_ALBEDO = 0.8
TABLE_ALBEDO = 0.3


@dataclass
class SimulatorFaults:
    """Every fault knob of the bench: the board's and the camera's."""

    board: FirmwareFaults = field(default_factory=FirmwareFaults)
    camera_stop_after_frames: int | None = None


def load_workpiece(path: str | Path) -> trimesh.Trimesh:
    """Read a workpiece mesh (mm), repaired into a closed volume (the knight ships broken)."""
    return Workpiece.from_file(path).mesh


class DigitizerSimulator:
    """Board, camera and workpiece of a simulated Digitizer-style scanner.

    Parameters
    ----------
    workpiece : path or trimesh.Trimesh
        A path is watched and re-read when it changes.
    socket_path : path
        Where the camera serves frames.
    seed : int
        Poses, optics imperfections, sensor noise.
    optics : BenchOptics, optional
        Defaults to :meth:`BenchOptics.default` with ``seed``.
    faults : SimulatorFaults
    reset_delay_s : float
        Board reset time on port open (a real board: ~2 s).
    supersample : int
        Rays per pixel side (anti-aliasing; 2-3 for sharp chessboard corners).
    extra_objects : list of SceneObject
        More things on the table (a calibration plate); with ``workpiece=None``
        only these (and the table) are in the scene.
    """

    def __init__(self, workpiece: str | Path | trimesh.Trimesh | None, socket_path: str | Path, *,
                 seed: int = 0, optics: BenchOptics | None = None, faults: SimulatorFaults | None = None,
                 reset_delay_s: float = 0.05, clock: Clock | None = None,
                 extra_objects: list[SceneObject] | None = None, watch_interval_s: float = 0.5,
                 supersample: int = 1) -> None:
        self.seed = seed
        self.supersample = supersample
        self.optics = optics or BenchOptics.default(seed=seed)
        self.faults = faults or SimulatorFaults()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._extra = list(extra_objects or [])
        self.workpiece_path = None if workpiece is None or isinstance(workpiece, trimesh.Trimesh) else Path(workpiece)
        self.model: trimesh.Trimesh | None = None
        self.pose = np.eye(4)
        self.generation = 0   # how many workpieces have been put on the table
        self._file = None if self.workpiece_path is None else WorkpieceFile(self.workpiece_path)
        if isinstance(workpiece, trimesh.Trimesh):
            self._place(workpiece)
        elif self._file is not None:
            self._place(self._file.current().mesh)
        else:
            self._build_scene(None)
        self.board = self._make_board(reset_delay_s, clock, seed)
        self.camera = CameraServer(socket_path, self._frame,
                                   stop_after_frames=self.faults.camera_stop_after_frames)
        self.watch_interval_s = watch_interval_s
        self._stop = threading.Event()
        self._watcher = threading.Thread(target=self._watch, name="digitizer-workpiece", daemon=True)

    def _make_board(self, reset_delay_s: float, clock: Clock | None, seed: int) -> PtyBoard:
        """The board's far end on a pty; a bench with another board dialect overrides this."""
        return PtyBoard(self.faults.board, reset_delay_s=reset_delay_s, clock=clock, seed=seed)

    # -- the scene ---------------------------------------------------------------------

    def _place(self, model: trimesh.Trimesh) -> None:
        pose = random_rest_pose(model, self._rng)
        posed = model.copy()
        posed.apply_transform(pose)
        with self._lock:
            self.model, self.pose = model, pose
            self._build_scene(posed)
            self.generation += 1
        logger.info("simulated digitizer: workpiece placed (%d faces)", len(model.faces))

    def _build_scene(self, posed: trimesh.Trimesh | None) -> None:
        objects = [SceneObject(table_mesh(), constant_albedo(TABLE_ALBEDO))]
        if posed is not None:
            objects.append(SceneObject(posed, constant_albedo(WORKPIECE_ALBEDO)))
        objects += self._extra
        self.renderer = Renderer(self.optics, Scene(objects), seed=self.seed, supersample=self.supersample)

    @property
    def posed_model(self) -> trimesh.Trimesh | None:
        """The workpiece as it stands on the table (turntable frame, mm)."""
        with self._lock:
            if self.model is None:
                return None
            posed = self.model.copy()
            posed.apply_transform(self.pose)
            return posed

    def true_calibration(self) -> ScannerCalibration:
        return self.optics.true_calibration()

    def _frame(self) -> np.ndarray:
        state = self.board.firmware.snapshot()
        with self._lock:
            return self.renderer.render(state.angle_deg, state.lasers)

    # -- running -----------------------------------------------------------------------

    @property
    def port(self) -> str:
        return self.board.path

    @property
    def camera_url(self) -> str:
        return f"sim://{self.camera.path}"

    def start(self) -> DigitizerSimulator:
        self.board.start()
        self.camera.start()
        if self.workpiece_path is not None:
            self._watcher.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._watcher.is_alive():
            self._watcher.join(timeout=2.0)
        self.camera.stop()
        self.board.stop()

    def __enter__(self) -> DigitizerSimulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def reload_if_changed(self) -> bool:
        """Re-read and re-pose the workpiece if its file changed; True if it did."""
        if self._file is None:
            return False
        try:
            workpiece = self._file.current()
        except InputError as exc:
            logger.warning("simulated digitizer: %s", exc)
            return False
        if not self._file.changed:
            return False
        self._place(workpiece.mesh)
        return True

    def _watch(self) -> None:
        while not self._stop.wait(self.watch_interval_s):
            self.reload_if_changed()
