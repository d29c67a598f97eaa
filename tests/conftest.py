"""Shared fixtures: where the real data lives (``../shared/data``, or SCAN_STATION_DATA), hardware opt-in."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pg import pg_url, postgres_server  # noqa: F401  (a real PostgreSQL for the shop tests)

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SCAN_STATION_DATA", ROOT.parent / "shared" / "data"))
ARTIFACTS = ROOT / "tests" / "artifacts"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hw-url", default=None,
                     help="run the driver contract tests against a real device at this URL "
                          "(usb:VID:PID[:serial] for the NextEngine-style scanner, a serial port for the Digitizer-style board)")


#: The run's fresh random seed for tests that draw their cases (set once by the
#: controlling process, so every pytest-xdist worker collects the same test ids;
#: export it to replay a run).
RUN_SEED_VARIABLE = "SCAN_STATION_RUN_SEED"


def run_seed() -> int:
    """This run's random seed: fresh each run, the same in every worker, printed in the header."""
    return int(os.environ[RUN_SEED_VARIABLE])


def pytest_report_header(config: pytest.Config) -> str:
    return f"random cases drawn with {RUN_SEED_VARIABLE}={os.environ.get(RUN_SEED_VARIABLE)}"


@pytest.hookimpl(tryfirst=True)  # before the tmp_path plugin reads the option
def pytest_configure(config: pytest.Config) -> None:
    # Workers inherit the controller's environment, so the seed is drawn once per run.
    os.environ.setdefault(RUN_SEED_VARIABLE, str(np.random.SeedSequence().entropy % 2**32))
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker and config.option.basetemp:
        # pytest-xdist gives each worker ``<basetemp>/popen-gwN``; ``gwN`` keeps Unix socket
        # paths under tmp_path (a simulator's, the control socket) within sun_path's 108 bytes.
        config.option.basetemp = str(Path(config.option.basetemp).with_name(worker))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("PYTEST_XDIST_WORKER"):
        _heavy_modules_first(items)
    if config.getoption("--hw-url"):
        return
    skip = pytest.mark.skip(reason="needs real hardware: pass --hw-url")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


def _heavy_modules_first(items: list[pytest.Item]) -> None:
    """Under ``pytest -n`` (pytest-xdist, ``--dist loadscope --no-loadscope-reorder``, a module per
    worker): the modules of the bare-clone demo first, then those with end-to-end tests, so that no
    worker is left running a long one alone at the end. Every worker sorts alike (same collection).
    """
    def module(item: pytest.Item) -> str:
        return item.nodeid.split("::", 1)[0]

    demo = {module(i) for i in items if "bare_clone_demo" in getattr(i, "fixturenames", ())}
    slow = {module(i) for i in items if i.get_closest_marker("slow")}
    items.sort(key=lambda item: (module(item) not in demo, module(item) not in slow))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"test data not found at {DATA} (set SCAN_STATION_DATA)")
    return DATA


@pytest.fixture(scope="session")
def hw_url(request: pytest.FixtureRequest) -> str | None:
    return request.config.getoption("--hw-url")


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


#: The demo session every bare-clone and interop test looks at: short, so CI stays fast.
DEMO_ARGS = ("--steps", "2", "--views", "4", "--seed", "5")


@pytest.fixture(scope="session")
def bare_clone_demo(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``./scripts/demo`` run once on a fresh clone of the committed HEAD, with nothing beside it.

    The clone borrows this checkout's virtualenv and web packages (symlinks;
    installing them again would take minutes and the network) but imports
    its own code (``PYTHONPATH``), so every file the demo reads must be in
    the clone. Run under umask 022.

    Under pytest-xdist the first worker to ask runs it; the other waits on a
    lock in the run's temporary folder and reads what the first saved.

    Returns
    -------
    dict
        ``clone``, ``demo_dir``, ``config``, ``versions`` (the version folders),
        ``stdout``, ``stderr``, ``returncode``, ``env``.
    """
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return _bare_clone_demo(tmp_path_factory.mktemp("bare"))
    run_dir = tmp_path_factory.getbasetemp().parent  # this run's, above every worker's own
    with (run_dir / "bare-clone.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        saved = run_dir / "bare-clone.json"
        if saved.is_file():
            result = json.loads(saved.read_text())
            return {**result, **{k: Path(result[k]) for k in ("clone", "demo_dir", "config")},
                    "versions": [Path(p) for p in result["versions"]]}
        parent = run_dir / "bare"
        parent.mkdir()
        demo = _bare_clone_demo(parent)
        saved.write_text(json.dumps(demo, default=str))
        return demo


def _bare_clone_demo(parent: Path) -> dict[str, Any]:
    """Clone HEAD into ``parent``, borrow the installs and run the demo there (see the fixture)."""
    clone = parent / "scan-station"
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True, timeout=300,
                   capture_output=True)
    if (parent / "shared").exists() or (parent.parent / "shared").exists():
        pytest.fail(f"{parent} has a shared/ folder beside it: not a bare clone")
    _borrow_installs(clone)
    env = {k: v for k, v in os.environ.items() if k not in ("SCAN_STATION_DATA", "PYTHONPATH")}
    env["PYTHONPATH"] = str(clone)
    demo_dir = clone / "station-demo"
    done = subprocess.run(["bash", str(clone / "scripts" / "demo"), "--data-dir", str(demo_dir), *DEMO_ARGS],
                          cwd=clone, env=env, capture_output=True, text=True, timeout=1800, umask=0o022)
    versions = sorted((demo_dir / "versions").glob("v*"), key=lambda p: int(p.name[1:]))
    return {"clone": clone, "demo_dir": demo_dir, "config": demo_dir / "station.toml",
            "versions": versions, "stdout": done.stdout, "stderr": done.stderr,
            "returncode": done.returncode, "env": env}


def _borrow_installs(clone: Path) -> None:
    """Link this checkout's .venv and npm packages into ``clone``, refusing a venv for another pyproject."""
    venv = ROOT / ".venv"
    stamp = venv / ".scan-station-installed"
    # setup.sh's signature of what it installed from (pyproject.toml, then the pins).
    want = _sha256_of(clone, "pyproject.toml", "scripts/constraints.txt")
    if not stamp.is_file() or stamp.read_text().strip() != want:
        # The clone's setup would reinstall into this shared venv, pointing it at the clone.
        pytest.fail(f"{venv} was not installed from the committed pyproject.toml and "
                    "scripts/constraints.txt: commit them and run scripts/setup.sh --test")
    (clone / ".venv").symlink_to(venv)
    web = clone / "station" / "web"
    modules = ROOT / "station" / "web" / "node_modules"
    if modules.is_dir() and (web / "package.json").is_file():
        npm_stamp = modules / ".scan-station-installed"
        want = _sha256_of(web, "package.json", "package-lock.json")
        if not npm_stamp.is_file() or npm_stamp.read_text().strip() != want:
            pytest.fail(f"{modules} was not installed from the committed package.json: "
                        "commit it and run scripts/setup.sh --test")
        (web / "node_modules").symlink_to(modules)


def _sha256_of(folder: Path, *names: str) -> str:
    """SHA-256 of the named files run together, as ``cat A B | sha256sum`` (missing ones skipped)."""
    return hashlib.sha256(b"".join((folder / n).read_bytes() for n in names if (folder / n).is_file())).hexdigest()
