"""The bench display end to end, in real headless Chromium.

Two processes, as on a bench PC: ``station simulate nextengine`` (the
simulated scanner with the repaired knight on its turntable) and
``station run`` (the daemon, serving the page in-process with
``[station] serve_web = true``; ``station web`` as its own process is
tested in test_web_api.py). The browser drives the page only:

scan from the page (live state seen changing) → version 1 with its map →
carve the workpiece → scan from the page → version 2 shows the removed
region → check out version 1 from the page (undo) → downloads are the
stored files (SHA-256) → the 3D view starts (or falls back), and with
WebGL disabled the page shows the PNG map instead.

Screenshots of each view at 1280×800 and 800×1280 go to tests/artifacts/.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from test_web_common import CHROMIUM, CHROMIUM_ARGS, TABLET, WIDE, http

from simulators.workpiece import Workpiece
from station.control import request
from station.errors import DaemonError

STATION = [sys.executable, "-m", "station.cli"]
ROOT = Path(__file__).resolve().parents[1]
VIEWS = 4
START_TIMEOUT_S = 120.0
SCAN_TIMEOUT_MS = 240_000

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium "
                                                     "(apt-get install chromium; CI installs it)"),
]


class Process:
    """A ``station`` sub-command in the background; its stderr in a log file."""

    def __init__(self, name: str, args: list[str], log_dir: Path, *, stdout: bool = False) -> None:
        self.name = name
        self.log = log_dir / f"{name}.log"
        self._log_file = self.log.open("w")
        self.proc = subprocess.Popen([*STATION, *args], cwd=ROOT, stderr=self._log_file,
                                     stdout=subprocess.PIPE if stdout else subprocess.DEVNULL, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise AssertionError(f"{self.name} exited {self.proc.returncode}: {self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log_file.close()


def gouge(work: Workpiece, radius_mm: float = 8.0, outside_mm: float = 5.0) -> Workpiece:
    """A spherical gouge about 3 mm deep into the knight's side, as with a rasp."""
    mesh = work.mesh
    bounds = mesh.bounds
    aim = np.array([bounds[1][0], bounds[:, 1].mean() - 8.0, bounds[:, 2].mean()])
    point, _, face = trimesh.proximity.closest_point(mesh, aim[None])
    return work.carve_sphere(point[0] + mesh.face_normals[face[0]] * outside_mm, radius_mm=radius_mm)


def wait_until(what: str, ok: Any, timeout_s: float, *procs: Process) -> None:
    deadline = time.monotonic() + timeout_s
    while not ok():
        for proc in procs:
            proc.check_alive()
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def answers(socket_path: Path) -> bool:
    try:
        return bool(request(socket_path, {"op": "ping"}, timeout_s=1.0).get("ok"))
    except (DaemonError, OSError, ValueError):
        return False


@pytest.fixture(scope="module")
def bench(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """Simulator, daemon and ``station web`` running on the repaired knight."""
    root = tmp_path_factory.mktemp("bench")
    work = Workpiece.from_file(data_dir / "knight.stl")
    workpiece = work.save(root / "workpiece.stl")
    model = work.save(root / "model.stl")  # the designer's starting model
    config = root / "station.toml"
    procs: list[Process] = []
    try:
        sim = Process("simulator", ["simulate", "nextengine", "--workpiece", str(workpiece), "--write-config",
                                    str(config), "--seed", "3", "--views", str(VIEWS), "--exposure-s", "0.05"],
                      root)
        procs.append(sim)
        wait_until("the simulator's config", lambda: config.exists() and "[control]" in config.read_text(),
                   START_TIMEOUT_S, sim)
        text = config.read_text().replace("[station]\n", "[station]\nserve_web = true\n", 1)
        text += f'\n[model]\npath = "{model}"\n\n[web]\nport = 0\n'
        config.write_text(text)
        settings = tomllib.loads(text)
        control = Path(settings["control"]["socket"])
        daemon = Process("daemon", ["--config", str(config), "run"], root)
        procs.append(daemon)
        wait_until("the daemon's control socket", lambda: answers(control), START_TIMEOUT_S, daemon)
        # Port 0 in [web]: the daemon logs the address it got.
        wait_until("the bench display", lambda: "bench display at http" in daemon.log.read_text(), 30.0, daemon)
        found = re.search(r"bench display at (http://\S+)", daemon.log.read_text())
        assert found is not None
        url = found.group(1)
        assert url.startswith("http://127.0.0.1:"), url
        # The page lets in only who may read the token file (the control socket's group), as
        # `station web --print-url` does; the log names the file, never the token.
        token = (control.parent / "web-token").read_text().strip()
        assert token not in daemon.log.read_text()
        yield {"url": url, "login": f"{url}?token={token}", "token": token, "config": config,
               "workpiece": workpiece, "work": work, "root": root, "procs": procs,
               "data_dir": Path(settings["station"]["data_dir"])}
    finally:
        for proc in reversed(procs):
            proc.stop()


@pytest.fixture(scope="module")
def playwright() -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api", reason="needs playwright (pip install playwright)")
    with sync_api.sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser(playwright: Any) -> Iterator[Any]:
    chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
    yield chromium
    chromium.close()


def stored_history(bench: dict[str, Any]) -> tuple[int | None, dict[int, Any]]:
    from station.config import load_config
    from station.history import History

    with History.from_config(load_config(bench["config"])) as history:
        return history.head_id(), {v.id: v for v in history.versions()}


def shown_number(value: float) -> str:
    """A number as the page prints it (app.js ``fmt``: three significant digits)."""
    rounded = float(f"{value:.3g}")
    return str(int(rounded)) if rounded.is_integer() else repr(rounded)


def shoot(page: Any, artifacts_dir: Path, name: str) -> None:
    page.screenshot(path=str(artifacts_dir / f"web-{name}.png"))


RECORD_STATES = """() => {
  window.__states = [];
  window.__progress = [];
  const bar = document.getElementById("status-bar");
  new MutationObserver(() => window.__states.push(bar.dataset.state))
    .observe(bar, {attributes: true, attributeFilter: ["data-state"]});
  const text = document.getElementById("progress-text");
  new MutationObserver(() => window.__progress.push(text.textContent))
    .observe(text, {childList: true, characterData: true, subtree: true});
}"""


def scan_from_page(page: Any, version: int) -> None:
    page.evaluate(RECORD_STATES)
    page.click("#scan-now")
    page.wait_for_selector(f'.tree-row[data-version="{version}"]', state="attached", timeout=SCAN_TIMEOUT_MS)
    # The commit arrives by the event stream; the page follows it to the new version.
    page.wait_for_function(f"() => document.getElementById('deviation-img').dataset.version === '{version}' && "
                           "document.getElementById('deviation-img').complete && "
                           "document.getElementById('deviation-img').naturalWidth > 0", timeout=60_000)
    states = page.evaluate("() => window.__states")
    progress = page.evaluate("() => window.__progress")
    assert "capturing" in states and "idle" in states[states.index("capturing"):], states
    assert {"registering", "detecting"} & set(states), states
    assert any(f"of {VIEWS}" in p for p in progress), progress


def test_scan_carve_undo_download(bench: dict[str, Any], browser: Any, artifacts_dir: Path) -> None:
    context = browser.new_context(viewport=WIDE, accept_downloads=True)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    response = page.goto(bench["url"])
    assert response is not None and response.status == 401  # no token, no page
    page.goto(bench["login"])
    assert page.url == bench["url"]  # the token went into a cookie, not the address bar
    # Live state over server-sent events: the daemon is idle and its scanner connected.
    page.wait_for_selector("#live.ok", timeout=20_000)
    page.wait_for_selector('#status-bar[data-state="idle"]', timeout=30_000)
    assert "NXS-1" in page.inner_text("#scanner-health")
    # The history arrives by its own request, after the live state: wait for it.
    page.wait_for_selector("#no-versions", state="visible", timeout=20_000)
    shoot(page, artifacts_dir, "empty-1280x800")

    scan_from_page(page, 1)
    head, versions = stored_history(bench)
    assert head == 1 and versions[1].parent is None

    # The designer carves; the page's second scan finds the removed material.
    gouge(bench["work"]).save(bench["workpiece"])
    scan_from_page(page, 2)
    head, versions = stored_history(bench)
    assert head == 2 and versions[2].parent == 1
    removed = [r for r in versions[2].regions if r["kind"] == "removed"]
    assert removed, versions[2].regions
    rows = page.locator("#regions tbody tr.removed")
    assert rows.count() == len(removed)
    biggest = max(removed, key=lambda r: r["volume"])
    assert shown_number(biggest["volume"]) in page.inner_text("#regions")
    assert "Version 2" in page.inner_text("#version-title")
    shoot(page, artifacts_dir, "change-1280x800")

    # History: both versions, v2 is head; a download is exactly the stored blob.
    page.click('.tab[data-tab="history"]')
    page.wait_for_selector('.tree-row.head[data-version="2"]')
    page.wait_for_function("() => [...document.querySelectorAll('.thumb')].every(i => i.complete && i.naturalWidth > 0)",
                           timeout=60_000)
    shoot(page, artifacts_dir, "history-1280x800")
    for link, role in (("model STL", "model"), ("scan PLY", "scan")):
        with page.expect_download() as info:
            page.locator('.tree-row[data-version="2"] a.download', has_text=link).click()
        download = info.value
        digest = hashlib.sha256(Path(download.path()).read_bytes()).hexdigest()
        assert digest == versions[2].files[role].sha256, role
        assert download.suggested_filename == f"v2-{role}{versions[2].files[role].suffix}"

    # Undo: check out version 1 from the page; head moves, nothing is deleted.
    page.locator('.tree-row[data-version="1"] button', has_text="Check out").click()
    page.wait_for_selector('.tree-row.head[data-version="1"]', timeout=20_000)
    # The live event can redraw the tree before the check-out's own answer sets the message.
    page.wait_for_function("() => document.getElementById('message').innerText.includes('Head is now v1')",
                           timeout=20_000)
    head, versions = stored_history(bench)
    assert head == 1 and set(versions) == {1, 2}
    shoot(page, artifacts_dir, "undo-1280x800")

    # The 3D view (software WebGL in headless Chromium) or, if it cannot start, the map.
    page.locator('.tree-row[data-version="2"] button', has_text="Show").click()
    page.click('.tab[data-tab="view3d"]')
    page.wait_for_function("() => document.body.dataset.viewer !== undefined", timeout=30_000)
    if page.evaluate("() => document.body.dataset.viewer") == "3d":
        page.wait_for_function("() => document.getElementById('viewer').dataset.version === '2'", timeout=60_000)
        box = page.locator("#viewer canvas").bounding_box()
        assert box and box["width"] > 400 and box["height"] > 300
        # Click the biggest removed region where it is drawn: its numbers appear beside the view.
        point = page.evaluate(f"() => window.stationViewer.regionScreenPoint({biggest['id']})")
        assert point is not None, "the removed region is not in view"
        page.mouse.click(point["x"], point["y"])
        page.wait_for_function(f"() => document.getElementById('pick').dataset.region === '{biggest['id']}'",
                               timeout=60_000)  # software WebGL on a loaded CI machine is slow
        picked = page.inner_text("#pick-facts")
        assert f"#{biggest['id']} removed" in picked and shown_number(biggest["volume"]) in picked
    else:
        assert page.is_visible("#fallback-img")
    shoot(page, artifacts_dir, "3d-1280x800")

    # Tablet width: every view still fits (no sideways scrolling).
    page.set_viewport_size(TABLET)
    for tab in ("change", "view3d", "history"):
        page.click(f'.tab[data-tab="{tab}"]')
        page.wait_for_timeout(800)
        overflow = page.evaluate("() => document.documentElement.scrollWidth - document.documentElement.clientWidth")
        assert overflow <= 0, f"{tab}: {overflow} px wider than the tablet"
        shoot(page, artifacts_dir, f"{tab}-800x1280")
    assert errors == []
    context.close()


def test_page_shows_maps_without_webgl(bench: dict[str, Any], playwright: Any, artifacts_dir: Path) -> None:
    _head, versions = stored_history(bench)
    if not versions:
        pytest.skip("needs the versions the scan test made")
    # A real browser without WebGL, not a patched page.
    chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), args=[*CHROMIUM_ARGS, "--disable-3d-apis"])
    try:
        page = chromium.new_page(viewport=WIDE)
        page.goto(bench["login"])
        page.wait_for_selector("#live.ok", timeout=20_000)
        page.click('.tab[data-tab="view3d"]')
        page.wait_for_selector("#viewer-fallback:not([hidden])", timeout=20_000)
        page.wait_for_function("() => document.getElementById('fallback-img').naturalWidth > 0", timeout=30_000)
        assert "3D view unavailable" in page.inner_text("#fallback-reason")
        shoot(page, artifacts_dir, "no-webgl-1280x800")
    finally:
        chromium.close()


def test_bad_requests_from_outside_change_nothing(bench: dict[str, Any]) -> None:
    port = int(bench["url"].rsplit(":", 1)[1].strip("/"))
    head, versions = stored_history(bench)
    for path, status in (("/api/versions/999", 404), ("/api/versions/1/download/..%2f..%2fhistory.sqlite3", 404),
                         ("/vendor/three/../../../../etc/passwd", 404)):
        reply = http(port, "GET", path, token=bench["token"])
        assert reply.status == status and json.loads(reply.body)["error"]
        assert "sqlite:/" not in reply.body.decode() and str(bench["data_dir"]) not in reply.body.decode()
        assert http(port, "GET", path).status == 401
    target = min(versions) if versions else 1
    reply = http(port, "POST", "/api/checkout", body={"version": target},
                 headers={"Origin": "http://evil.example"}, token=bench["token"])
    assert reply.status == 403
    # Without the token even the CSRF token is out of reach, and so is every action.
    assert http(port, "GET", "/api/session").status == 401
    assert http(port, "POST", "/api/scan", body={}).status == 401
    assert stored_history(bench)[0] == head
