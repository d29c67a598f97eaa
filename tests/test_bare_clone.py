"""A clone with nothing beside it runs ``./scripts/demo``, and nothing in it points outside it.

The demo runs once per test session (``bare_clone_demo`` in conftest.py);
the interop tests open the files it wrote.
"""

from __future__ import annotations

import json
import re
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: What would make a file of the project depend on something beside the repository.
OUTSIDE = re.compile(r"\.\./shared|/work/shared|shared/data|shared/STYLE")


def test_demo_exits_0_on_a_bare_clone(bare_clone_demo: dict[str, Any]) -> None:
    assert bare_clone_demo["returncode"] == 0, bare_clone_demo["stderr"][-3000:]
    # Its own code and its own knight: the workpiece is generated inside the clone, no data file read.
    assert "making the chess knight (simulators.figures)" in bare_clone_demo["stderr"]
    assert "loading and repairing" not in bare_clone_demo["stderr"]
    assert "step 2: glue on a handle" in bare_clone_demo["stdout"]
    assert [p.name for p in bare_clone_demo["versions"]] == ["v1", "v2"]
    for folder in bare_clone_demo["versions"]:
        assert {"model.stl", "labels.ply", "deviation.png", "changes.json"} <= {p.name for p in folder.iterdir()}


def test_the_clone_runs_its_own_code(bare_clone_demo: dict[str, Any]) -> None:
    where = subprocess.run([str(bare_clone_demo["clone"] / ".venv" / "bin" / "python"), "-c",
                            "import core, simulators, station; print(station.__file__, simulators.__file__)"],
                           cwd=bare_clone_demo["clone"], env=bare_clone_demo["env"], capture_output=True,
                           text=True, timeout=120, check=True)
    assert all(Path(p).is_relative_to(bare_clone_demo["clone"]) for p in where.stdout.split())


def test_every_file_the_demo_wrote_is_readable_by_others(bare_clone_demo: dict[str, Any]) -> None:
    written = [p for folder in bare_clone_demo["versions"] for p in folder.iterdir()]
    written += list((bare_clone_demo["demo_dir"] / "data").rglob("*.*"))
    private = [str(p) for p in written if p.is_file() and not stat.S_IMODE(p.stat().st_mode) & stat.S_IROTH]
    assert written and not private, private[:5]
    for folder in bare_clone_demo["versions"]:
        assert stat.S_IMODE((folder / "model.stl").stat().st_mode) == 0o644


def test_history_of_the_clone(bare_clone_demo: dict[str, Any]) -> None:
    listing = subprocess.run([sys.executable, "-m", "station.cli", "--config", str(bare_clone_demo["config"]),
                              "history", "--json"], cwd=bare_clone_demo["clone"], env=bare_clone_demo["env"],
                             capture_output=True, text=True, timeout=300, check=True)
    versions = json.loads(listing.stdout)
    assert [v["parent"] for v in versions] == [None, 1]
    assert versions[0]["trigger"] == "pedal"  # the demo presses the simulated pedal
    # Step 2 glues on a handle: material added, none removed.
    kinds = {r["kind"] for r in versions[1]["regions"]}
    assert "added" in kinds and "removed" not in kinds, versions[1]["regions"]


def test_nothing_the_two_commands_run_refers_outside_the_repository() -> None:
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True,
                           timeout=60).stdout.decode().split("\0")
    offenders = []
    for name in filter(None, files):
        path = ROOT / name
        # Tests and benchmarks may read the shared real data beside the clone; what the
        # two commands run (scripts, the package, its data) may not.
        if name.startswith(("tests/", "bench/")) or name == "README.md":
            continue
        if not path.is_file() or path.stat().st_size > 2_000_000:
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        offenders += [f"{name}:{i}" for i, line in enumerate(text.splitlines(), 1) if OUTSIDE.search(line)]
    assert not offenders, offenders
