"""The bench display's HTTP API against a real history, over real HTTP (no browser).

Checks numbers and pictures against the history's known dent, the rules of
issue 9 (bad requests get clear 4xx JSON and change nothing; actions need
the CSRF header and a same-origin Origin; a token when bound beyond
loopback; downloads only by version id) and both backends: in-process
(the daemon's bus) and ``station web`` as its own process polling a
control socket.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from PIL import Image
from test_web_common import DENT_DEPTH_MM, http, make_station

from station.control import ControlServer
from station.errors import ConfigError
from station.state import StateBus
from station.web.render import parse_cloud_payload, read_labels
from station.web.security import CSRF_HEADER
from station.web.server import start_web_server
from station.web.threemf import read_3mf_mesh

TOKEN = "a-long-enough-test-token-1234"


class Control:
    """The daemon's control handler, as the page sees it: records the scans it was asked for."""

    def __init__(self) -> None:
        self.scans: list[dict[str, Any]] = []
        self.state: dict[str, Any] = {}

    def __call__(self, request: dict[str, Any], send: Any) -> None:
        if request.get("op") == "scan":
            self.scans.append(request)
            send({"ok": True, "accepted": True, "queued": False, "ticket": len(self.scans)})
        elif request.get("op") == "status":
            send({"ok": True, "state": {**self.state, "seq": len(self.scans) + 1}})
        else:
            send({"ok": False, "error": "unknown op"})


@pytest.fixture
def station(tmp_path: Path) -> Iterator[dict[str, Any]]:
    config, history = make_station(tmp_path, web={"port": 0})
    bus = StateBus()
    bus.update("state:changed", state="idle", status="waiting for pedal",
               scanner={"connected": True, "identity": {"model": "sim"}, "problem": None})
    control = Control()
    handle = start_web_server(config, history, bus, control)
    token = handle.settings.token
    yield {"config": config, "history": history, "bus": bus, "control": control, "handle": handle,
           "port": handle.port, "token": token,
           "csrf": http(handle.port, "GET", "/api/session", token=token).json()["csrf"]}
    handle.stop()
    history.close()


def post(station: dict[str, Any], path: str, body: Any = None, **headers: str) -> Any:
    base = {CSRF_HEADER: station["csrf"], "Origin": f"http://127.0.0.1:{station['port']}"}
    return http(station["port"], "POST", path, body=body if body is not None else {},
                headers={**base, **headers}, token=station["token"])


def test_versions_tree_and_detail(station: dict[str, Any]) -> None:
    data = http(station["port"], "GET", "/api/versions", token=station["token"]).json()
    assert data["head"] == 4
    by_id = {v["id"]: v for v in data["versions"]}
    assert by_id[2]["children"] == [3, 4]  # the branch after the undo
    assert by_id[4]["is_head"] and not by_id[3]["is_head"]
    assert by_id[3]["ambiguous"] is True
    detail = http(station["port"], "GET", "/api/versions/2", token=station["token"]).json()
    assert detail["regions"][0]["kind"] == "removed"
    assert detail["registration"]["rmse"] == pytest.approx(0.05)
    body = http(station["port"], "GET", "/api/versions/2", token=station["token"]).body.decode()
    assert str(station["config"].data_dir) not in body  # blob paths stay private


def test_deviation_map_is_drawn_blue_where_material_was_removed(station: dict[str, Any]) -> None:
    reply = http(station["port"], "GET", "/api/versions/2/deviation.png", token=station["token"])
    assert reply.status == 200 and reply.headers["Content-Type"] == "image/png"
    image = np.asarray(Image.open(io.BytesIO(reply.body)).convert("RGB")).astype(int)

    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    blue = int(((b > r + 80) & (b > g + 40)).sum())
    red = int(((r > b + 80) & (r > g + 80)).sum())
    # A dent was removed: plenty of blue, hardly any red (the colour key's swatch is one small square).
    assert blue > 500
    assert red < 0.002 * image.shape[0] * image.shape[1] < blue
    for name in ("histogram.png", "thumb.png"):
        assert http(station["port"], "GET", f"/api/versions/2/{name}", token=station["token"]).body[:8] == b"\x89PNG\r\n\x1a\n"
    # Version 1 has no labels: its thumbnail is the model, and it has no histogram.
    assert http(station["port"], "GET", "/api/versions/1/thumb.png", token=station["token"]).status == 200
    assert http(station["port"], "GET", "/api/versions/1/histogram.png", token=station["token"]).status == 404


def test_cloud_payload_carries_every_point_with_its_region(station: dict[str, Any]) -> None:
    history = station["history"]
    labels = read_labels(history.get(2).file("labels"))
    points, colours, region, scale = parse_cloud_payload(
        http(station["port"], "GET", "/api/versions/2/cloud.bin", token=station["token"]).body)
    np.testing.assert_allclose(points, labels.points, atol=1e-4)
    np.testing.assert_array_equal(region, labels.region)
    # Colour saturates at the dent's depth (95th percentile of the changed points' depth).
    assert 0.5 * DENT_DEPTH_MM < scale <= DENT_DEPTH_MM
    dent = colours[region == 0].astype(int)
    assert (dent[:, 2] > dent[:, 0] + 40).all()  # every dent point is blue, none red
    grey = colours[labels.no_data]
    assert (np.ptp(grey, axis=1) == 0).all()  # no-data points are grey


def test_downloads_are_the_stored_files(station: dict[str, Any]) -> None:
    history = station["history"]
    for vid in (1, 3):
        version = history.get(vid)
        model = http(station["port"], "GET", f"/api/versions/{vid}/download/model", token=station["token"])
        assert model.status == 200
        assert hashlib.sha256(model.body).hexdigest() == version.files["model"].sha256
        assert model.headers["Content-Disposition"] == f'attachment; filename="v{vid}-model.stl"'
        scan = http(station["port"], "GET", f"/api/versions/{vid}/download/scan", token=station["token"])
        assert hashlib.sha256(scan.body).hexdigest() == version.files["scan"].sha256
    three_mf = http(station["port"], "GET", "/api/versions/3/download/model.3mf", token=station["token"])
    assert three_mf.status == 200
    vertices, faces, unit = read_3mf_mesh(three_mf.body)
    stl = trimesh.load(history.get(3).file("model"), force="mesh")
    assert unit == "millimeter"
    assert trimesh.Trimesh(vertices, faces).volume == pytest.approx(stl.volume, rel=1e-6)
    # No STEP form of a mesh model exists: a clear 404, not a wrong file.
    reply = http(station["port"], "GET", "/api/versions/3/download/model.step", token=station["token"])
    assert reply.status == 404 and "STL" in reply.json()["error"]


@pytest.mark.parametrize("path, status", [
    ("/api/versions/99", 404),
    ("/api/versions/0", 400),
    ("/api/versions/v2", 400),
    ("/api/versions/..%2f..%2fhistory.sqlite3", 400),
    ("/api/versions/../../etc/passwd", 400),
    ("/api/versions/2/download/../../../etc/passwd", 404),
    ("/api/versions/2/download/labels", 404),
    ("/api/versions/99/download/model", 404),
    ("/vendor/three/../../package.json", 404),
    ("/vendor/three/build/../../../api.py", 404),
    ("/vendor/three/package.json", 404),
    ("/static/../api.py", 404),
    ("/api/nothing", 404),
])
def test_bad_requests_get_json_4xx(station: dict[str, Any], path: str, status: int) -> None:
    reply = http(station["port"], "GET", path, token=station["token"])
    assert reply.status == status, reply.body
    assert reply.headers["Content-Type"] == "application/json"
    assert reply.json()["error"]


def test_checkout_moves_head_and_tells_the_page(station: dict[str, Any]) -> None:
    events = station["bus"].subscribe()
    reply = post(station, "/api/checkout", {"version": 3})
    assert reply.status == 200, reply.body
    assert reply.json() == {"head": 3, "branches_beside": []}
    assert station["history"].head_id() == 3
    while (state := events.get(timeout=5))["event"] != "history:checkout":
        pass
    assert state["head"] == 3


@pytest.mark.parametrize("body, headers, status", [
    ({"version": 3}, {CSRF_HEADER: ""}, 403),                     # no CSRF token
    ({"version": 3}, {CSRF_HEADER: "guess"}, 403),                # wrong CSRF token
    ({"version": 3}, {"Origin": "http://evil.example"}, 403),     # cross-site
    ({"version": 3}, {"Origin": "null"}, 403),                    # sandboxed frame
    ({"version": 99}, {}, 404),                                   # unknown version
    ({"version": "../1"}, {}, 400),
    ({"version": True}, {}, 400),
    (b"not json", {}, 400),
    ([3], {}, 400),
])
def test_bad_actions_change_nothing(station: dict[str, Any], body: Any, headers: dict[str, str],
                                    status: int) -> None:
    reply = post(station, "/api/checkout", body, **headers)
    assert reply.status == status, reply.body
    assert reply.json()["error"]
    assert station["history"].head_id() == 4


def test_rebinding_host_is_refused(station: dict[str, Any]) -> None:
    reply = http(station["port"], "GET", "/api/versions", host="evil.example", token=station["token"])
    assert reply.status == 421
    reply = post(station, "/api/scan", Host="evil.example")
    assert reply.status in (403, 421) and station["control"].scans == []


def test_scan_now_and_busy_checkout(station: dict[str, Any]) -> None:
    reply = post(station, "/api/scan")
    assert reply.status == 202 and reply.json()["accepted"] is True
    assert len(station["control"].scans) == 1
    station["bus"].update("state:changed", state="capturing", status="scanning 3/8")
    reply = post(station, "/api/checkout", {"version": 1})
    assert reply.status == 409 and "scan is running" in reply.json()["error"]
    assert station["history"].head_id() == 4


def test_events_stream_pushes_each_state(station: dict[str, Any]) -> None:
    import http.client as httplib

    conn = httplib.HTTPConnection("127.0.0.1", station["port"], timeout=10)
    conn.request("GET", "/api/events", headers={"Authorization": f"Bearer {station['token']}"})
    response = conn.getresponse()
    assert response.status == 200 and response.getheader("Content-Type") == "text/event-stream"

    def next_state() -> dict[str, Any]:
        while True:
            line = response.fp.readline().decode()
            if line.startswith("data: "):
                return json.loads(line[6:])

    assert next_state()["status"] == "waiting for pedal"
    station["bus"].update("scan:progress", state="capturing", status="scanning 2/8",
                          progress={"done": 2, "total": 8})
    state = next_state()
    assert state["progress"] == {"done": 2, "total": 8} and state["triggers"] == []
    conn.close()


def test_token_required_off_loopback(tmp_path: Path) -> None:
    config, history = make_station(tmp_path, web={"host": "0.0.0.0", "port": 0})
    with pytest.raises(ConfigError, match=r"station.toml: \[web\] host: .* requires \[web\] token"):
        start_web_server(config, history, StateBus())
    with pytest.raises(ConfigError, match=r"\[web\] tokn: unknown key"):
        start_web_server(config.__class__(**{**config.__dict__, "web": {"tokn": "x"}}), history, StateBus())
    config = config.__class__(**{**config.__dict__, "web": {"host": "0.0.0.0", "port": 0, "token": TOKEN}})
    handle = start_web_server(config, history, StateBus())
    try:
        port = handle.port
        assert http(port, "GET", "/api/versions").status == 401
        assert http(port, "GET", "/api/versions", headers={"Authorization": "Bearer wrong"}).status == 401
        assert http(port, "GET", "/api/versions", headers={"Authorization": f"Bearer {TOKEN}"}).status == 200
        assert http(port, "GET", "/?token=wrong").status == 401
        login = http(port, "GET", f"/?token={TOKEN}")
        assert login.status == 303
        cookie = login.headers["Set-Cookie"].split(";")[0]
        assert "HttpOnly" in login.headers["Set-Cookie"] and "SameSite=Strict" in login.headers["Set-Cookie"]
        page = http(port, "GET", "/", headers={"Cookie": cookie})
        assert page.status == 200 and b"importmap" in page.body
        # The token alone is not enough for an action: the CSRF header is still needed.
        reply = http(port, "POST", "/api/checkout", body={"version": 1}, headers={"Cookie": cookie})
        assert reply.status == 403 and history.head_id() == 4
    finally:
        handle.stop()
        history.close()


def test_station_web_process_polls_the_daemon(tmp_path: Path) -> None:
    config, history = make_station(tmp_path, web={"port": 0})
    history.close()
    (tmp_path / "station.toml").write_text(
        f'[station]\ndata_dir = "{config.data_dir}"\n[control]\nsocket = "{config.control_socket}"\n'
        "[web]\nport = 0\n")
    proc = subprocess.Popen([sys.executable, "-m", "station.cli", "--config", str(tmp_path / "station.toml"),
                             "web"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    server = None
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        # Printed as Jupyter prints it: the address with the token, which is in the token file.
        address, token = url.split("?token=")
        port = int(address.rsplit(":", 1)[1].strip("/"))
        token_file = config.control_socket.parent / "web-token"
        assert token_file.read_text().strip() == token and token_file.stat().st_mode & 0o777 == 0o640
        assert http(port, "GET", "/api/state").status == 401
        state = http(port, "GET", "/api/state", token=token).json()
        assert state["state"] == "offline" and "daemon not answering" in state["status"]
        assert http(port, "GET", "/api/versions", token=token).json()["head"] == 4
        control = Control()
        control.state = {"state": "idle", "status": "waiting for pedal", "head": 4,
                         "scanner": {"connected": True, "identity": None, "problem": None}}
        server = ControlServer(config.control_socket, control)
        server.start()
        deadline = time.monotonic() + 10
        while http(port, "GET", "/api/state", token=token).json()["state"] != "idle":
            assert time.monotonic() < deadline, "station web never saw the daemon"
            time.sleep(0.1)
        csrf = http(port, "GET", "/api/session", token=token).json()["csrf"]
        reply = http(port, "POST", "/api/scan", body={}, headers={CSRF_HEADER: csrf}, token=token)
        assert reply.status == 202 and len(control.scans) == 1
        reply = http(port, "POST", "/api/checkout", body={"version": 1}, headers={CSRF_HEADER: csrf},
                     token=token)
        assert reply.status == 200 and reply.json()["branches_beside"] == [2]
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        assert proc.stdout is not None
        proc.stdout.close()
        if server is not None:
            server.stop()
    from station.history import History

    with History.from_config(config) as reopened:
        assert reopened.head_id() == 1


def test_served_inside_the_daemon_degraded_start(tmp_path: Path) -> None:
    """start_web_server with the real Daemon's bus and handler: scanner missing, trigger health, refusal."""
    from drivers.errors import DeviceNotFoundError
    from station.config import config_from_dict
    from station.daemon import Daemon

    (tmp_path / "drop").mkdir()
    config = config_from_dict({
        "station": {"data_dir": str(tmp_path / "data"), "scanner_retry_s": 60.0},
        "control": {"socket": str(tmp_path / "control.sock")},
        "trigger": {"drop": {"type": "drop-folder", "path": str(tmp_path / "drop")}},
        "web": {"port": 0}}, tmp_path / "station.toml")

    def no_scanner() -> Any:
        raise DeviceNotFoundError("bench scanner: no device on the bus")

    daemon = Daemon(config, scanner_factory=no_scanner)
    daemon.start()
    handle = None
    try:
        handle = start_web_server(config, daemon.history, daemon.bus, daemon.handle, triggers=daemon.triggers)
        token = handle.settings.token
        state = http(handle.port, "GET", "/api/state", token=token).json()
        assert state["state"] == "scanner-missing"
        assert "no device on the bus" in state["scanner"]["problem"]
        assert state["triggers"] == [{"name": "drop", "type": "dropfolder", "ok": True,
                                      "status": f"waiting for files in {tmp_path / 'drop'}", "problem": None}]
        csrf = http(handle.port, "GET", "/api/session", token=token).json()["csrf"]
        reply = http(handle.port, "POST", "/api/scan", body={}, headers={CSRF_HEADER: csrf}, token=token)
        assert reply.status == 409 and "scanner missing" in reply.json()["error"]
        listed = http(handle.port, "GET", "/api/versions", token=token).json()
        assert (listed["head"], listed["versions"], listed["total"]) == (None, [], 0)
    finally:
        if handle is not None:
            handle.stop()
        daemon.shutdown()
