"""One scan cycle after capture: register → detect → reflect → (files for) commit.

The geometry is all in :mod:`core`; this module only decides what is
compared with what, writes the results into a scratch work dir and
describes them as a :class:`station.history.NewVersion`. The daemon then
commits it. Nothing here touches the history's blobs, so abandoning a cycle
at any point (SIGTERM, a failed registration) leaves no trace but the
scratch dir, which the daemon removes.

Cancellation is a flag (``cancel``, a :class:`threading.Event`), checked at
each stage boundary (:mod:`station.steps`): before registering, detecting,
reflecting and rendering, and each time the wait for the renderer wakes. Once
it is set the next boundary raises :class:`station.steps.ScanAbandoned`, so a
stop never lands inside a stage's code; a stage already running (seconds on a
bench scan) finishes first.

What each version is compared with:

Each cycle belongs to the station's current part (``station part use``),
read once at its start:

* the part's head exists → its model (mesh): the scan is registered to it,
  changes are detected against it and carried into it
  (:func:`core.reflect.mesh.reflect_mesh`); the version's parent is that head;
* no head, the part has a starting model (``station part new --model``), or
  for part ``default`` the ``[model] path`` → that model, the same way;
* no head, no model → version 1's model is reconstructed from the scan
  (:func:`core.mesh.reconstruct.reconstruct_watertight`) and has no regions.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Sequence
from concurrent.futures import BrokenExecutor, Executor, Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from core.errors import InputError, RegistrationError
from core.io.files import read_geometry, write_mesh, write_ply
from core.types import Geometry, PointCloud
from station.change_outputs import change_outputs, settle
from station.change_outputs import render_worker as render_worker  # where the daemon imports it
from station.errors import StationError
from station.history import History, NewVersion, Part, Version
from station.history.store import DEFAULT_PART
from station.scans import CapturedScan as CapturedScan  # where callers import them
from station.scans import scan_from_file as scan_from_file
from station.steps import PipelineSteps, StageCallback, at_boundaries
from station.version_regions import volumes, with_model_change

if TYPE_CHECKING:  # the stages' result types; their modules are imported when a stage first runs
    from core.changes.detect import ChangeResult
    from core.changes.witness import EarlierScan
    from core.reflect.mesh import RegionAction
    from core.registration.result import Registration

logger = logging.getLogger(__name__)

MODEL_SUFFIX = ".stl"
#: While the renderer draws, the stage is re-entered this often (progress for the watchdog).
RENDER_POLL_S = 1.0


class Pipeline:
    """Turns a :class:`CapturedScan` into a :class:`NewVersion` (files in ``work_dir``).

    Parameters
    ----------
    history : History
        Read for the head version's model.
    initial_model : Path, optional
        ``[model] path``: what version 1 is compared with.
    tolerance : float, optional
        Fixed change threshold (scan units); None lets the core derive it.
    seed : int
    steps : PipelineSteps, optional
        The geometry steps (default: the core's).
    renderer : Executor, optional
        Where the change outputs (changes.json, labels, the two PNGs) are
        written: given one (the daemon's worker process), they are drawn
        while the model is reflected, which does not need them; None
        writes them inline after the reflection.
    """

    def __init__(self, history: History, *, initial_model: Path | None = None,
                 tolerance: float | None = None, seed: int = 0, steps: PipelineSteps | None = None,
                 renderer: Executor | None = None) -> None:
        self.history = history
        self.initial_model = initial_model
        self.tolerance = tolerance
        self.seed = seed
        self.steps = steps or PipelineSteps()
        self.renderer = renderer

    def process(self, scan: CapturedScan | Sequence[CapturedScan], work_dir: Path,
                stage: StageCallback, cancel: threading.Event | None = None) -> NewVersion:
        """Register, detect, reflect; write every file of the version into ``work_dir``.

        ``stage(name)`` is called as each stage starts; ``cancel`` is checked
        just before (:class:`ScanAbandoned` once it is set), never inside a stage.

        Several scans are several placements of the part (``[station]
        placements``): each is aligned to the reference on its own and the
        change is found and reflected from all of them together. The
        version keeps each one (files ``scan``, ``scan_2``, ...); its
        transform is the first scan's.
        """
        scans = [scan] if isinstance(scan, CapturedScan) else list(scan)
        if not scans:
            raise ValueError("process needs at least one scan")
        stage = at_boundaries(stage, cancel)
        scan = scans[0]
        work_dir.mkdir(parents=True, exist_ok=True)
        part = self.history.part()  # the station's current part, fixed for the whole cycle
        head = None if part.head is None else self.history.get(part.head)
        files = _write_scans(scans, work_dir)
        starting_model = self._starting_model(part)
        reference = self._reference(head, starting_model)
        if reference is None:
            return self._first_from_scan(scans, work_dir, files, stage, part.name)
        # What of the head's model was measured (None: all of it, e.g. a CAD model).
        provenance = _head_provenance(head, reference)
        steps = self.steps.resolved()
        stage("registering")
        registration, first_pose, cloud = self._register(steps, scans, reference, provenance)
        stage("detecting")
        changes = self._detect(steps, scans, reference, cloud, registration, provenance,
                               _head_witness(head) if provenance is not None else None)
        # Detection may have taken another of the registration's poses (and says why).
        registration = changes.registration or registration
        title = (f"new scan vs version {head.id}'s model" if head is not None
                 else f"first scan vs the initial model {starting_model.name if starting_model else ''}")
        outputs = self._start_outputs(changes, work_dir, reference, title)
        try:
            stage("reflecting")
            reflection_dict, actions, refined, model_format = self._reflect(
                steps, reference, cloud, changes, work_dir, files, provenance)
            stage("rendering")
            files.update(self._finish_outputs(outputs, changes, work_dir, reference, title, stage))
        except BaseException:
            settle(outputs)  # the worker must not write into a work dir the daemon is removing
            raise
        changes_dict = changes.to_dict()
        regions = with_model_change(changes_dict["regions"], actions, cad=model_format == "step")
        # Differences from surface the model had only inferred: carried in, never a region.
        refinements = with_model_change(changes_dict.get("refinements", []), refined,
                                        cad=model_format == "step")
        summary = {"reflection": reflection_dict, "compared_with": "head" if head else "initial model",
                   "registration": registration.to_dict(), **volumes(regions),
                   "refinements": refinements}
        return NewVersion(
            parent=None if head is None else head.id, trigger=scan.trigger, files=files,
            identity=scan.identity, trigger_detail=scan.trigger_detail, units=scan.units,
            points=len(cloud), transform=np.asarray(changes.transform) @ first_pose, rmse=changes.rmse,
            fitness=changes.fitness, ambiguous=bool(registration.ambiguous),
            level_of_detection=changes.level_of_detection, regions=regions,
            model_format=model_format, summary=summary, part=part.name)

    @staticmethod
    def _measured(reference: Geometry, provenance: np.ndarray | None) -> Geometry:
        """What of ``reference`` a scan is registered on: a mesh's measured faces, when it knows them."""
        if reference.kind != "mesh" or reference.mesh is None:
            return reference
        from core.mesh.provenance import measured_surface

        measured = measured_surface(reference.mesh, provenance)
        return reference if measured is None else Geometry(path=reference.path, mesh=measured,
                                                           meta=reference.meta)

    def _register(self, steps: PipelineSteps, scans: list[CapturedScan], reference: Geometry,
                  provenance: np.ndarray | None = None) -> tuple[Registration, np.ndarray, PointCloud]:
        """The scans aligned to ``reference``: (registration, first scan's pose, the cloud to compare).

        One scan keeps its own frame (the pose is the identity); several are
        merged into the reference's frame, the pose being the first one's.
        """
        assert steps.register is not None
        cloud = scans[0].cloud
        first_pose = np.eye(4)
        # A reconstruction's guessed underside must not pull a scan round (a
        # turned part's round fits the guess turned the wrong way): scans are
        # registered on what was measured.
        register_on = self._measured(reference, provenance)
        if len(scans) == 1:
            registration = self._registered(steps, cloud, reference, register_on)
        else:
            from core.reflect.placements import merge_placements

            # Without provenance each placement's detection registers as it always has.
            initial = None if register_on is reference else [
                self._registered(steps, s.cloud, reference, register_on) for s in scans]
            merged = merge_placements(reference, [s.cloud for s in scans], seed=self.seed,
                                      tolerance=self.tolerance, initial=initial,
                                      provenance=provenance)
            registration, first_pose, cloud = merged.registrations[0], merged.transforms[0], merged.cloud
        return registration, first_pose, cloud

    def _registered(self, steps: PipelineSteps, cloud: PointCloud, reference: Geometry,
                    register_on: Geometry) -> Registration:
        """One scan registered on ``register_on``; on a reconstruction's measured faces, with a rival."""
        assert steps.register is not None
        registration = steps.register(Geometry(path=None, cloud=cloud), register_on, seed=self.seed)
        if register_on is reference:
            return registration
        return self._with_whole_model(steps, cloud, reference, registration)

    def _with_whole_model(self, steps: PipelineSteps, cloud: PointCloud, reference: Geometry,
                          registration: Registration) -> Registration:
        """The registration on the measured faces, with the whole model's pose as a rival.

        Either can be wrong: on the measured faces alone a part turned over
        lays its newly seen face onto the old measured top (its old top is
        on the table now, so the overlap is larger the wrong way); on the
        whole model a turned part's round fits the guessed underside turned
        about its axis. Detection keeps whichever contradicts less of what
        was measured (:func:`core.changes.detect.detect_changes`).
        """
        from core.registration.result import with_rival

        assert steps.register is not None
        try:
            whole = steps.register(Geometry(path=None, cloud=cloud), reference, seed=self.seed)
        except (InputError, RegistrationError) as exc:
            logger.info("no rival pose on the whole model: %s", exc)
            return registration
        return with_rival(registration, whole, "whole model")

    def _detect(self, steps: PipelineSteps, scans: list[CapturedScan], reference: Geometry,
                cloud: PointCloud, registration: Registration, provenance: np.ndarray | None,
                witness: EarlierScan | None = None) -> ChangeResult:
        """The change between ``reference`` and the (registered or merged) ``cloud``.

        ``witness``: the head's scan placed in the model's frame (an
        addition where it saw empty space is a change even on inferred surface).
        """
        assert steps.detect is not None
        scan = scans[0]
        if len(scans) == 1:
            changes = steps.detect(reference, cloud, tolerance=self.tolerance, seed=self.seed,
                                   registration=registration, provenance=provenance, witness=witness)
        else:
            # The merged points are in the reference's frame already.
            changes = steps.detect(reference, cloud, tolerance=self.tolerance, seed=self.seed,
                                   transform=np.eye(4), provenance=provenance, witness=witness)
        if changes.units is None and scan.units:
            # Model files rarely say their units; the scanner does.
            changes = dataclasses.replace(changes, units=scan.units)
        return changes

    def _reflect(self, steps: PipelineSteps, reference: Geometry, cloud: PointCloud, changes: ChangeResult,
                 work_dir: Path, files: dict[str, Path], provenance: np.ndarray | None,
                 ) -> tuple[dict[str, Any], Sequence[RegionAction], Sequence[RegionAction], str]:
        """The change carried into the model, written as ``files["model"]``.

        Returns (report, region actions, refinement actions, format); the
        model's provenance goes into ``files["provenance"]``.
        """
        if reference.kind == "brep":
            # A STEP model stays a STEP model: the change becomes face offsets.
            reflect_step = steps.reflect_step
            if reflect_step is None:
                from core.cad.reflect import reflect_step as core_reflect_step

                reflect_step = core_reflect_step
            cad = reflect_step(reference, cloud, changes=changes, seed=self.seed, tolerance=self.tolerance)
            files["model"] = cad.write(work_dir / "model.step")
            return dict(cad.report), (), (), "step"
        assert steps.reflect_mesh is not None and reference.mesh is not None
        reflection = steps.reflect_mesh(reference.mesh, cloud, changes=changes, seed=self.seed,
                                        tolerance=self.tolerance, provenance=provenance)
        files["model"] = write_mesh(work_dir / f"model{MODEL_SUFFIX}", reflection.mesh)
        if reflection.changed:
            _check_written_model(files["model"])
        flags = reflection.provenance
        if flags is not None:
            from core.mesh.provenance import PROVENANCE_FILE, save

            files["provenance"] = save(work_dir / PROVENANCE_FILE, flags)
        return (reflection.to_dict(), reflection.regions, reflection.refinements,
                MODEL_SUFFIX.lstrip("."))

    def _start_outputs(self, changes: ChangeResult, work_dir: Path, reference: Geometry,
                       title: str) -> Future[dict[str, Path]] | None:
        """Hand the change outputs to the renderer, if there is one (they need only ``changes``)."""
        if self.renderer is None:
            return None
        try:
            return self.renderer.submit(change_outputs, changes, work_dir, None, title)
        except (BrokenExecutor, RuntimeError) as exc:  # a dead or shut-down worker: draw them inline
            logger.warning("change outputs drawn inline: the render worker is gone (%s)", exc)
            return None

    def _finish_outputs(self, outputs: Future[dict[str, Path]] | None, changes: ChangeResult, work_dir: Path,
                        reference: Geometry, title: str, stage: StageCallback) -> dict[str, Path]:
        """The change outputs' files, waiting for the renderer (re-entering the stage shows progress)."""
        if outputs is not None:
            while True:
                try:
                    return outputs.result(timeout=RENDER_POLL_S)
                except FutureTimeout:
                    stage("rendering")  # the watchdog's progress, and a stop request is seen here
                except BrokenExecutor as exc:
                    logger.warning("change outputs drawn inline: the render worker died (%s)", exc)
                    break
        return change_outputs(changes, work_dir, reference, title)

    def _starting_model(self, part: Part) -> Path | None:
        """A part's own model (``station part new --model``); part ``default`` falls back to [model] path."""
        if part.model is not None:
            return part.model.path
        return self.initial_model if part.name == DEFAULT_PART else None

    def _reference(self, head: Version | None, starting_model: Path | None) -> Geometry | None:
        if head is not None:
            path = head.file("model")
            return read_geometry(path)
        if starting_model is not None:
            geometry = read_geometry(starting_model)
            if geometry.mesh is None:
                raise StationError(f"{starting_model}: [model] path must be a mesh or STEP model, "
                                   "not a point cloud")
            if geometry.kind == "brep":
                return geometry
            from core.mesh.repair import repair_mesh

            # Shipped models are often not closed volumes; every version's model must be.
            return Geometry(path=geometry.path, mesh=repair_mesh(geometry.mesh).mesh, meta=geometry.meta)
        return None

    def _first_from_scan(self, scans: list[CapturedScan], work_dir: Path, files: dict[str, Path],
                         stage: StageCallback, part: str) -> NewVersion:
        try:
            from core.mesh.reconstruct import reconstruct_watertight
        except ImportError as exc:
            raise StationError("no [model] path is configured and this build cannot reconstruct "
                               "a model from the first scan (core.mesh.reconstruct missing)") from exc
        scan = scans[0]
        cloud = scan.cloud
        if len(scans) > 1:
            # No model yet: the other placements are aligned to the first scan.
            from core.registration.align import register_geometry

            stage("registering")
            first = Geometry(path=None, cloud=cloud)
            from core.reflect.placements import merge_clouds

            cloud = merge_clouds([cloud] + [
                s.cloud.transformed(register_geometry(Geometry(path=None, cloud=s.cloud), first,
                                                      seed=self.seed).transform) for s in scans[1:]])
        stage("reflecting")
        mesh = reconstruct_watertight(cloud)
        files["model"] = write_mesh(work_dir / f"model{MODEL_SUFFIX}", mesh)
        from core.mesh.provenance import PROVENANCE_FILE, measured_faces, save

        # Poisson closed what the scan did not see (the face on the table):
        # a later scan that finds it elsewhere refines the model, it is no change.
        values = measured_faces(mesh, cloud.points, normals=cloud.normals)
        files["provenance"] = save(work_dir / PROVENANCE_FILE, values)
        return NewVersion(parent=None, trigger=scan.trigger, files=files, identity=scan.identity,
                          trigger_detail=scan.trigger_detail, units=scan.units, points=len(cloud),
                          model_format=MODEL_SUFFIX.lstrip("."),
                          summary={"compared_with": "nothing: model reconstructed from this scan"}, part=part)


def _head_provenance(head: Version | None, reference: Geometry) -> np.ndarray | None:
    """The head model's per-face provenance (:mod:`core.mesh.provenance`), None without one."""
    if head is None or reference.mesh is None or "provenance" not in head.files:
        return None
    from core.mesh.provenance import load

    return load(head.file("provenance"), reference.mesh)


def _head_witness(head: Version | None) -> EarlierScan | None:
    """The head's scan placed in its model's frame (:mod:`core.changes.witness`), None without one.

    Every version's model shares the first one's frame, and a version's
    transform takes its scan there (none for a model reconstructed from it).
    """
    if head is None or "scan" not in head.files:
        return None
    from core.changes.witness import EarlierScan
    from core.io.files import read_cloud

    try:
        cloud = read_cloud(head.file("scan"))
    except (InputError, OSError) as exc:
        logger.warning("version %s's scan cannot be read for what it saw: %s", head.id, exc)
        return None
    pose = np.eye(4) if head.transform is None else np.asarray(head.transform, dtype=np.float64)
    return EarlierScan.of(cloud, pose)


def _write_scans(scans: list[CapturedScan], work_dir: Path) -> dict[str, Path]:
    """Each scan as a PLY in ``work_dir``, by version file role (``scan``, ``scan_2``, ...)."""
    files: dict[str, Path] = {}
    for i, each in enumerate(scans):
        role = "scan" if i == 0 else f"scan_{i + 1}"
        files[role] = work_dir / f"{role}.ply"
        write_ply(files[role], each.cloud.points, each.cloud.normals, _point_fields(each.cloud))
    return files


def _point_fields(cloud: PointCloud) -> dict[str, np.ndarray]:
    return {name: np.asarray(values) for name, values in cloud.fields.items()
            if np.asarray(values).ndim == 1 and len(values) == len(cloud)}


def _check_written_model(path: Path) -> None:
    """Refuse a model that is no longer a closed volume once read back from its file.

    A slicer sees the file, not our in-memory mesh: formats such as STL keep
    no vertex identity, so two sheets that only touch at a point or an edge
    become one non-manifold surface when read back.
    """
    import trimesh

    from core.io.files import read_mesh
    from core.mesh.checks import mesh_checks

    raw = read_mesh(path)
    # Vertices shared by position, as a slicer joins the triangles of an STL.
    checks = mesh_checks(trimesh.Trimesh(raw.vertices, raw.faces, process=True))
    if not checks.closed_volume:
        raise StationError(f"{path.name}: the updated model is not a closed volume when read back "
                           f"({checks.problem}); version not committed")
