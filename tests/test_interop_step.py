"""The updated STEP keeps what a CAD tool shows of the part: product name, unit, colour, layer.

An input named ``PLATE_WITH_HOLE_REV_A`` (in inches, red, on layer
``MACHINED``) has its hole filed 2.3 mm wider; ``station reflect`` writes
the updated STEP, which must come back with the same name, unit, colour and
layer, readable by other accounts under umask 022, and with the hole moved.
"""

from __future__ import annotations

import re
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.cad import parts
from core.cad.faces import describe_faces
from core.cad.step import brep_geometry, read_step_geometry, write_step
from core.cad.step_attributes import StepAttributes
from core.io.files import write_ply
from simulators.physics import simulate_scan

ROOT = Path(__file__).resolve().parents[1]
NAME = "PLATE_WITH_HOLE_REV_A"
RED = (0.8, 0.1, 0.1)


@pytest.fixture(scope="module")
def reflected(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("step")
    model = write_step(folder / "plate.step", parts.holder(hole_radius_mm=5.0),
                       StepAttributes(product_name=NAME, length_unit="INCH", colour_rgb=RED,
                                      layers=("MACHINED",)))
    cloud, _ = simulate_scan(brep_geometry(parts.holder(hole_radius_mm=7.3)).mesh, seed=11,
                             profile="nextengine-macro")
    keep = np.sort(np.random.default_rng(11).choice(len(cloud), min(20_000, len(cloud)), replace=False))
    scan = cloud.subset(keep)
    scan_path = write_ply(folder / "scan.ply", scan.points, scan.normals)
    out = folder / "updated.step"
    done = subprocess.run([sys.executable, "-m", "station.cli", "reflect", str(model), str(scan_path),
                           "-o", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          umask=0o022)
    assert done.returncode == 0, done.stderr[-2000:]
    return {"model": model, "out": out}


def test_the_input_names_its_part(reflected: dict[str, Path]) -> None:
    attributes = read_step_geometry(reflected["model"]).meta["step_attributes"]
    assert attributes.product_name == NAME and attributes.length_unit == "INCH"


def test_updated_step_keeps_the_product_name(reflected: dict[str, Path]) -> None:
    text = reflected["out"].read_text()
    names = re.findall(r"PRODUCT\('([^']*)'", text)
    assert names == [NAME], names
    assert "Open CASCADE STEP translator" not in ",".join(names)


def test_updated_step_keeps_unit_colour_and_layer(reflected: dict[str, Path]) -> None:
    text = reflected["out"].read_text()
    assert "CONVERSION_BASED_UNIT('INCH'" in text
    assert "PRESENTATION_LAYER_ASSIGNMENT('MACHINED'" in text
    attributes = read_step_geometry(reflected["out"]).meta["step_attributes"]
    assert attributes == StepAttributes(product_name=NAME, length_unit="INCH",
                                        colour_rgb=pytest.approx(RED, abs=1e-6), layers=("MACHINED",))


def test_updated_step_has_the_filed_hole_in_millimetres(reflected: dict[str, Path]) -> None:
    holes = [f for f in describe_faces(read_step_geometry(reflected["out"]).brep) if f.kind == "cylinder"]
    assert holes and abs(holes[0].params["radius_mm"] - 7.3) < 0.05


def test_updated_step_is_readable_by_other_accounts(reflected: dict[str, Path]) -> None:
    assert stat.S_IMODE(reflected["out"].stat().st_mode) == 0o644
