"""Every file command on every bad file: exit 2, one line naming the file, nothing written, no traceback.

The corpus (:mod:`tests.fuzz_corpus`, seeded) holds empty files, wrong
magic, random bytes under each suffix, truncated and miscounted binary STL
and PLY, headers declaring negative or impossible counts, NaN, inf, 1e30
and past-physical coordinates, non-UTF-8 text, directories and symlink
loops named like files, STEP without a solid, zero-area meshes, coincident,
duplicated, collinear and planar clouds. Each is given to every command
that reads a file, in each role it can take (registration source and
target, diff reference and scan, reflect model and scan, sample's model,
calibrate's intrinsics, the config of show, export and vdiff). The CLI
runs in-process (it imports Open3D: a process per run would take minutes);
a few cases run as real processes too. A file the user may not read is
read as ``nobody`` (the tests run as root, who may read anything).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import trimesh
from fuzz_corpus import CORPUS_NAMES, write_corpus

from core.io.files import write_mesh, write_ply
from station.cli import main

ROOT = Path(__file__).resolve().parents[1]

#: What the line must say for the cases issue 16 names (beyond naming the file).
PROBLEMS = {
    "truncated.stl": "binary STL cut short",
    "count_too_big.stl": "binary STL cut short: it declares 1000 triangles",
    "count_too_small.stl": "binary STL triangle count is wrong: it declares 3",
    "ply_negative_count.ply": "negative count",
    "ply_negative_count_bin.ply": "negative count",
    "ply_huge_count_bin.ply": "binary PLY cut short",
    "ply_truncated_bin.ply": "binary PLY cut short",
    "huge_count.pcd": "PCD header declares 10000000000 points",
    "zero_area.stl": "zero surface area",
    "sliver.stl": "zero surface area",
    "zero_area.obj": "zero surface area",
    "huge_coords.stl": "beyond any physical size",
    "huge_coords.xyz": "beyond any physical size",
    "beyond_physical.xyz": "beyond any physical size",
    "ply_huge_coords.ply": "beyond any physical size",
    "coincident.xyz": "coincide",
    "ply_coincident.ply": "coincide",
    "symlink_loop.ply": "symbolic link loop",
    "directory.ply": "is a directory",
}
#: Problems of the point layout, found where a command registers (sample and reflect refuse a cloud first).
LAYOUT = {"collinear.xyz": "lie on a line", "duplicated.csv": "lie on a line", "planar.xyz": "lie in a plane"}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_corpus(tmp_path_factory.mktemp("bad"))


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A sampled asymmetric part (mm), its scan, and an offline digitizer config."""
    folder = tmp_path_factory.mktemp("good")
    mesh = trimesh.creation.box([40.0, 20.0, 10.0]).union(
        trimesh.creation.cylinder(radius=4.0, height=30.0).apply_translation([14.0, 5.0, 10.0]))
    write_mesh(folder / "part.stl", mesh)
    points, _ = trimesh.sample.sample_surface(mesh, 3000, seed=1)
    write_ply(folder / "scan.ply", np.asarray(points))
    config = folder / "station.toml"
    scanner = {"driver": "digitizer", "port": str(folder / "no-such-tty"),
               "camera": f"sim://{folder / 'no-such.sock'}", "calibration": str(folder / "cal.json")}
    config.write_text(f"[station]\ndata_dir = {json.dumps(str(folder / 'data'))}\n\n[scanner]\n"
                      + "".join(f"{k} = {json.dumps(v)}\n" for k, v in scanner.items()))
    return {"model": folder / "part.stl", "scan": folder / "scan.ply", "config": config}


Argv = Callable[[str, dict[str, Path], Path], list[str]]

#: Each command and role a bad file can take: (argv for bad file, good files, output folder).
FILE_COMMANDS: dict[str, Argv] = {
    "register-source": lambda bad, g, out: ["register", bad, str(g["model"]), "--json", "-o",
                                            str(out / "aligned.ply")],
    "register-target": lambda bad, g, out: ["register", str(g["scan"]), bad, "-o", str(out / "aligned.ply")],
    "sample": lambda bad, g, out: ["sample", bad, "--count", "500", "-o", str(out / "points.ply")],
    "diff-reference": lambda bad, g, out: ["diff", bad, str(g["scan"]), "--out", str(out / "diff")],
    "diff-scan": lambda bad, g, out: ["diff", str(g["model"]), bad, "--json", "--out", str(out / "diff")],
    "reflect-model": lambda bad, g, out: ["reflect", bad, str(g["scan"]), "-o",
                                          str(out / ("updated.step" if bad.endswith(".step") else "updated.stl"))],
    "reflect-scan": lambda bad, g, out: ["reflect", str(g["model"]), bad, "-o", str(out / "updated.stl")],
    "calibrate-intrinsics": lambda bad, g, out: ["--config", str(g["config"]), "calibrate", "--intrinsics", bad,
                                                 "-o", str(out / "cal.json")],
}
#: Commands whose bad file is the station config.
CONFIG_COMMANDS: dict[str, Argv] = {
    "show": lambda bad, g, out: ["--config", bad, "show", "head", "--json"],
    "export": lambda bad, g, out: ["--config", bad, "export", "head", "-o", str(out / "model.stl")],
    "vdiff": lambda bad, g, out: ["--config", bad, "vdiff", "1", "2", "--out", str(out / "vdiff")],
}
#: Corpus files that are valid TOML (an empty file is): as a config they are no bad input.
_TOML_OK = {"empty", "whitespace"}


def _snapshot(folder: Path) -> list[tuple[str, int]]:
    return sorted((str(p.relative_to(folder)), p.lstat().st_size) for p in folder.rglob("*"))


def _run(argv: list[str], capfd: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    capfd.readouterr()
    code = main(argv)
    out, err = capfd.readouterr()
    return code, out, err


def _assert_one_line_refusal(code: int, out: str, err: str, named: Path, output: Path) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {err!r}"
    assert code == 2, lines[0]
    assert lines[0].startswith("station: error: ") and str(named) in lines[0], lines[0]
    assert out == "", out
    assert list(output.iterdir()) == [], f"wrote {list(output.iterdir())}"
    return lines[0]


@pytest.mark.parametrize("command", FILE_COMMANDS)
@pytest.mark.parametrize("name", CORPUS_NAMES)
def test_a_bad_file_is_one_line_exit_2_nothing_written(
        corpus: dict[str, Path], good: dict[str, Path], tmp_path: Path, name: str, command: str,
        capfd: pytest.CaptureFixture[str]) -> None:
    bad, output = corpus[name], tmp_path / "out"
    output.mkdir()
    before = _snapshot(bad.parent), _snapshot(good["model"].parent)
    code, out, err = _run(FILE_COMMANDS[command](str(bad), good, output), capfd)
    line = _assert_one_line_refusal(code, out, err, bad, output)
    if command != "calibrate-intrinsics" and name in PROBLEMS:
        assert PROBLEMS[name] in line, line
    if command.startswith(("register", "diff")) or command == "reflect-scan":
        assert LAYOUT.get(name, "") in line, line
    assert (_snapshot(bad.parent), _snapshot(good["model"].parent)) == before


@pytest.mark.parametrize("command", CONFIG_COMMANDS)
@pytest.mark.parametrize("name", [n for n in CORPUS_NAMES if n.split(".")[0] not in _TOML_OK])
def test_a_bad_config_is_one_line_exit_2_nothing_written(
        corpus: dict[str, Path], good: dict[str, Path], tmp_path: Path, name: str, command: str,
        capfd: pytest.CaptureFixture[str]) -> None:
    bad, output = corpus[name], tmp_path / "out"
    if bad.is_file():
        try:
            tomllib.loads(bad.read_text(encoding="utf-8"))
            pytest.fail(f"{name} is valid TOML: list it in _TOML_OK")
        except (tomllib.TOMLDecodeError, UnicodeDecodeError):
            pass
    output.mkdir()
    code, out, err = _run(CONFIG_COMMANDS[command](str(bad), good, output), capfd)
    _assert_one_line_refusal(code, out, err, bad, output)


# -- output paths, checked before any work ---------------------------------------------------

@pytest.fixture
def blocker(tmp_path: Path) -> Path:
    """A regular file where an output's directory would have to be."""
    path = tmp_path / "blocker.txt"
    path.write_text("a regular file\n")
    return path


def _output_cases(good: dict[str, Path], tmp: Path, blocker: Path) -> dict[str, tuple[list[str], Path, str]]:
    """argv, the path the message must name, and what it must say."""
    model, scan, nowhere = str(good["model"]), str(good["scan"]), str(tmp / "no-such.toml")
    inside = blocker / "out.ply"
    a_dir = tmp / "a-directory.ply"
    a_dir.mkdir()
    return {
        "register -o inside a file": (["register", scan, model, "-o", str(inside)], inside, "is a file"),
        "register -o a directory": (["register", scan, model, "-o", str(a_dir)], a_dir, "is a directory"),
        "register -o of a cloud as .stl": (["register", scan, model, "-o", str(tmp / "a.stl")], tmp / "a.stl",
                                           "use .ply"),
        "register -o .xyz": (["register", model, scan, "-o", str(tmp / "a.xyz")], tmp / "a.xyz", "suffix"),
        "sample -o pts.stl": (["sample", model, "--count", "100", "-o", str(tmp / "pts.stl")], tmp / "pts.stl",
                              "use .ply"),
        "sample -o inside a file": (["sample", model, "--count", "100", "-o", str(inside)], inside, "is a file"),
        "sample -o a directory": (["sample", model, "--count", "100", "-o", str(a_dir)], a_dir, "is a directory"),
        "diff --out a file": (["diff", model, scan, "--out", str(blocker)], blocker, "is a file"),
        "diff --out inside a file": (["diff", model, scan, "--out", str(blocker / "d")], blocker / "d",
                                     "is a file"),
        "reflect -o inside a file": (["reflect", model, scan, "-o", str(blocker / "m.stl")], blocker / "m.stl",
                                     "is a file"),
        "reflect -o .xyz": (["reflect", model, scan, "-o", str(tmp / "m.xyz")], tmp / "m.xyz", "suffix"),
        "export -o inside a file": (["--config", nowhere, "export", "head", "-o", str(inside)], inside,
                                    "is a file"),
        "vdiff --out a file": (["--config", nowhere, "vdiff", "1", "2", "--out", str(blocker)], blocker,
                               "is a file"),
        "calibrate -o inside a file": (["--config", str(good["config"]), "calibrate", "-o", str(inside)], inside,
                                       "not a directory"),
    }


OUTPUT_CASES = ("register -o inside a file", "register -o a directory", "register -o of a cloud as .stl",
                "register -o .xyz", "sample -o pts.stl", "sample -o inside a file", "sample -o a directory",
                "diff --out a file", "diff --out inside a file", "reflect -o inside a file", "reflect -o .xyz",
                "export -o inside a file", "vdiff --out a file", "calibrate -o inside a file")


@pytest.mark.parametrize("case", OUTPUT_CASES)
def test_a_bad_output_path_is_refused_before_work(good: dict[str, Path], tmp_path: Path, blocker: Path,
                                                  case: str, capfd: pytest.CaptureFixture[str]) -> None:
    argv, named, problem = _output_cases(good, tmp_path, blocker)[case]
    before = _snapshot(tmp_path)
    code, out, err = _run(argv, capfd)
    assert "Traceback" not in err
    lines = err.splitlines()
    assert code == 2 and len(lines) == 1, err
    assert str(named) in lines[0] and problem in lines[0], lines[0]
    assert out == ""
    assert _snapshot(tmp_path) == before
    assert blocker.read_text() == "a regular file\n"


def test_sample_refuses_a_count_beyond_memory(good: dict[str, Path], tmp_path: Path,
                                              capfd: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(["sample", str(good["model"]), "--count", "5000000000", "-o", str(tmp_path / "p.ply")],
                        capfd)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "--count 5000000000 refused" in err and "GiB" in err
    assert list(tmp_path.iterdir()) == []


# -- real processes ----------------------------------------------------------------------------

def _station(argv: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "station.cli", *argv], capture_output=True, text=True,
                          env=env, timeout=300, check=False, **kwargs)  # type: ignore[call-overload]


# What a real process adds to the in-process runs above is the exit status, stderr and no
# traceback from the interpreter's own exit: the same for every reader. One refusal while
# reading (a binary STL cut short) and one after (text coordinates past any physical size)
# cover that; each reader's own message is checked in-process for every command.
@pytest.mark.parametrize("name", ["truncated.stl", "huge_coords.xyz"])
def test_a_bad_file_in_a_real_process(corpus: dict[str, Path], good: dict[str, Path], tmp_path: Path,
                                      name: str) -> None:
    done = _station(["diff", str(good["model"]), str(corpus[name]), "--out", str(tmp_path / "d")])
    assert done.returncode == 2, done.stderr
    assert done.stdout == "" and len(done.stderr.splitlines()) == 1, done.stderr
    assert str(corpus[name]) in done.stderr and PROBLEMS[name] in done.stderr
    assert list(tmp_path.iterdir()) == []


def test_sample_count_in_a_real_process(good: dict[str, Path], tmp_path: Path) -> None:
    done = _station(["sample", str(good["model"]), "--count", "5000000000", "-o", str(tmp_path / "p.ply")])
    assert done.returncode == 2 and len(done.stderr.splitlines()) == 1, done.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def shared_folder() -> Iterator[Path]:
    """A folder another user can enter (pytest's own are private to their owner)."""
    folder = Path(tempfile.mkdtemp(prefix="scan-station-fuzz-"))
    folder.chmod(0o755)
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@contextlib.contextmanager
def unprivileged() -> Iterator[None]:
    """Run the body as ``nobody`` when root (root reads every file whatever its mode)."""
    if os.geteuid() != 0:
        yield
        return
    os.setegid(65534)
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)
        os.setegid(0)


def test_a_file_the_user_may_not_read(good: dict[str, Path], shared_folder: Path,
                                      capfd: pytest.CaptureFixture[str]) -> None:
    secret = shared_folder / "secret.ply"
    shutil.copyfile(good["scan"], secret)
    secret.chmod(0o000)
    model = shared_folder / "part.stl"
    shutil.copyfile(good["model"], model)
    model.chmod(0o644)
    out = shared_folder / "out"
    out.mkdir()
    out.chmod(0o777)
    capfd.readouterr()
    with unprivileged():
        code = main(["register", str(secret), str(model), "-o", str(out / "a.ply")])
    _, err = capfd.readouterr()
    assert code == 2, err
    assert err.strip() == f"station: error: {secret}: not readable (permission denied)"
    assert list(out.iterdir()) == []
