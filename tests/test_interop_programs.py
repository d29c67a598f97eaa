"""What the station writes opens right in the programs a workshop has.

Run on the files of one ``./scripts/demo`` session on a bare clone
(``bare_clone_demo``) and on what ``station reflect`` and ``station export``
write from it: CloudCompare's command line (under xvfb-run) lists the
labels' ``distance`` and ``region`` scalar fields, pymeshlab (MeshLab) sees
a vertex scalar, admesh counts one part per model, PrusaSlicer slices every
model without a warning. ``scripts/setup.sh --test`` installs the programs;
a missing one fails the test.
"""

from __future__ import annotations

import math
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from core.changes.labels import label_arrays
from core.io.files import read_cloud

#: Parts of the knight, the demo's real object.
REAL_PARTS = 1


def _need(program: str) -> str:
    path = shutil.which(program)
    if path is None:
        pytest.fail(f"{program} is not installed: run scripts/setup.sh --test")
    return path


@pytest.fixture(scope="module")
def written(bare_clone_demo: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The demo's version folders, plus a ``station reflect -o`` and a ``station export -o`` of them."""
    assert bare_clone_demo["returncode"] == 0, bare_clone_demo["stderr"][-3000:]
    out = tmp_path_factory.mktemp("interop")
    clone, env, config = bare_clone_demo["clone"], bare_clone_demo["env"], str(bare_clone_demo["config"])
    first, last = bare_clone_demo["versions"][0], bare_clone_demo["versions"][-1]

    def station(*args: str) -> None:
        done = subprocess.run([sys.executable, "-m", "station.cli", *args], cwd=clone, env=env,
                              capture_output=True, text=True, timeout=900, umask=0o022)
        assert done.returncode == 0, done.stderr[-3000:]

    station("--config", config, "export", last.name, "--scan", "-o", str(out / "scan.ply"))
    station("--config", config, "export", last.name, "-o", str(out / "exported.stl"))
    station("reflect", str(first / "model.stl"), str(out / "scan.ply"), "-o", str(out / "reflected.stl"))
    models = [f / "model.stl" for f in bare_clone_demo["versions"]] + [out / "reflected.stl"]
    return {"models": models, "labels": [f / "labels.ply" for f in bare_clone_demo["versions"]],
            "outputs": [out / "scan.ply", out / "exported.stl", out / "reflected.stl"], "dir": out}


def test_outputs_are_readable_by_other_accounts(written: dict[str, Any]) -> None:
    for path in written["outputs"] + written["models"] + written["labels"]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, path


def _cloudcompare_columns(labels: Path, work: Path) -> tuple[list[str], np.ndarray]:
    """The header and values CloudCompare's command line exports for a PLY (ASCII cloud)."""
    xvfb, cc = _need("xvfb-run"), _need("CloudCompare")
    work.mkdir()
    local = work / labels.name
    shutil.copyfile(labels, local)
    done = subprocess.run([xvfb, "-a", cc, "-SILENT", "-AUTO_SAVE", "OFF", "-O", local.name,
                           "-C_EXPORT_FMT", "ASC", "-ADD_HEADER", "-SAVE_CLOUDS"],
                          cwd=work, capture_output=True, text=True, timeout=300)
    exported = sorted(work.glob("*.asc"))
    assert done.returncode == 0 and exported, done.stdout[-2000:] + done.stderr[-2000:]
    header = exported[0].read_text().splitlines()[0].lstrip("/").split()
    values = np.loadtxt(exported[0], comments="//")
    return header, values


def test_cloudcompare_lists_distance_and_region(written: dict[str, Any], tmp_path: Path) -> None:
    for i, labels in enumerate(written["labels"]):
        header, values = _cloudcompare_columns(labels, tmp_path / f"cc{i}")
        assert {"distance", "region"} <= set(header), header
        cloud = read_cloud(labels)
        distance, region = label_arrays(cloud.fields, len(cloud))
        assert len(values) == len(cloud)
        np.testing.assert_array_equal(values[:, header.index("region")], region)
        np.testing.assert_allclose(values[:, header.index("distance")], distance, atol=1e-5, equal_nan=True)


def test_meshlab_sees_a_vertex_scalar(written: dict[str, Any]) -> None:
    import pymeshlab
    for labels in written["labels"]:
        meshes = pymeshlab.MeshSet()
        meshes.load_new_mesh(str(labels))
        mesh = meshes.current_mesh()
        assert mesh.has_vertex_scalar(), labels
        cloud = read_cloud(labels)
        distance, _ = label_arrays(cloud.fields, len(cloud))
        np.testing.assert_allclose(mesh.vertex_scalar_array(), distance, atol=1e-5, equal_nan=True)


def test_meshlab_reads_each_model_as_one_closed_part(written: dict[str, Any]) -> None:
    import pymeshlab

    for model in written["models"]:
        meshes = pymeshlab.MeshSet()
        meshes.load_new_mesh(str(model))
        meshes.meshing_merge_close_vertices(threshold=pymeshlab.PercentageValue(0.0))
        topology = meshes.get_topological_measures()
        assert topology["connected_components_number"] == REAL_PARTS, (model, topology)
        assert topology["boundary_edges"] == 0 and topology["is_mesh_two_manifold"], (model, topology)


def test_admesh_counts_one_part_per_model(written: dict[str, Any]) -> None:
    admesh = _need("admesh")
    for model in written["models"]:
        done = subprocess.run([admesh, str(model)], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        parts = re.search(r"Number of parts\s*:\s*(\d+)", done.stdout)
        disconnected = re.search(r"Total disconnected facets\s*:\s*(\d+)", done.stdout)
        assert parts and int(parts.group(1)) == REAL_PARTS, (model, done.stdout)
        assert disconnected and int(disconnected.group(1)) == 0, (model, done.stdout)


def _prusa_lines(output: str) -> list[str]:
    # PrusaSlicer's CLI logs every config default at [trace]; those say nothing about the model.
    return [line for line in output.splitlines() if "[trace]" not in line and line.strip()]


def test_prusaslicer_slices_every_model_without_a_warning(written: dict[str, Any]) -> None:
    slicer = _need("prusa-slicer")
    for i, model in enumerate(written["models"]):
        info = subprocess.run([slicer, "--info", str(model)], capture_output=True, text=True, timeout=300)
        assert info.returncode == 0, info.stderr[-2000:]
        facts = dict(re.findall(r"^(\w+) = (.+)$", info.stdout, re.M))
        assert facts.get("manifold") == "yes" and int(facts["number_of_parts"]) == REAL_PARTS, (model, facts)
        gcode = written["dir"] / f"model{i}.gcode"
        done = subprocess.run([slicer, "--export-gcode", "--layer-height", "0.3", str(model),
                               "--output", str(gcode)], capture_output=True, text=True, timeout=900)
        lines = _prusa_lines(done.stdout + done.stderr)
        assert done.returncode == 0 and gcode.stat().st_size > 0, lines[-20:]
        warnings = [line for line in lines if re.search(r"warn|error|repair", line, re.I)]
        assert not warnings, (model, warnings)
        assert math.isfinite(float(facts["volume"])) and float(facts["volume"]) > 0
