"""``station demo``: a two-step session end to end (baseline scan, glued-on handle), two placements."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from station.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_refuses_a_folder_it_did_not_make(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "precious.txt").write_text("keep me")
    assert main(["demo", "--data-dir", str(tmp_path), "--steps", "2"]) == 2
    assert "not a station demo dir" in capsys.readouterr().err
    assert (tmp_path / "precious.txt").exists()
    assert main(["demo", "--data-dir", str(tmp_path / "new"), "--steps", "1"]) == 2


@pytest.mark.slow
def test_two_step_session(bare_clone_demo: dict[str, Any]) -> None:
    # The two-step session is the bare clone's (``--steps 2 --views 4``, conftest's DEMO_ARGS):
    # the same ``station demo`` on the same knight, run once for both files. Its history
    # (pedal trigger, a handle added and nothing removed) is checked in test_bare_clone.py.
    assert bare_clone_demo["returncode"] == 0, bare_clone_demo["stderr"][-3000:]
    out = bare_clone_demo["stdout"]
    assert "step 1: scan the untouched part" in out and "step 2: glue on a handle" in out
    assert "[########################] 4/4 views" in bare_clone_demo["stderr"]  # the progress bar
    demo_dir = bare_clone_demo["demo_dir"]
    for v in (1, 2):
        assert (demo_dir / "versions" / f"v{v}" / "model.stl").stat().st_size > 0
        assert (demo_dir / "versions" / f"v{v}" / "deviation.png").stat().st_size > 0


def test_two_placements_per_version(tmp_path: Path, data_dir: Path) -> None:
    demo_dir = tmp_path / "demo"
    result = subprocess.run([sys.executable, "-m", "station.cli", "demo", "--data-dir", str(demo_dir),
                             "--steps", "2", "--views", "4", "--seed", "4", "--placements", "2",
                             "--workpiece", str(data_dir / "knight.stl")],
                            cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stderr.count("laying the part another way for placement 2 of 2") == 2  # once per step
    listing = subprocess.run([sys.executable, "-m", "station.cli", "--config", str(demo_dir / "station.toml"),
                              "history", "--json"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                             check=True)
    versions = json.loads(listing.stdout)
    assert [v["parent"] for v in versions] == [None, 1]
    assert [r for r in versions[1]["regions"] if r["kind"] == "added"]
    shown = subprocess.run([sys.executable, "-m", "station.cli", "--config", str(demo_dir / "station.toml"),
                            "show", "2", "--json"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                           check=True)
    assert {"scan", "scan_2"} <= set(json.loads(shown.stdout)["files"])
