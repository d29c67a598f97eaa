"""Shared by the web tests: a small real history with a branch, and an HTTP client.

The history is built through :meth:`History.commit` from files made here
with a known change (a dent of known depth on a box's top face), so the
tests can check the page's numbers and colours against the truth.
"""

from __future__ import annotations

import http.client as httplib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from core.io.files import write_mesh, write_ply
from station.config import config_from_dict
from station.history import History, NewVersion

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
WIDE = {"width": 1280, "height": 800}
TABLET = {"width": 800, "height": 1280}
BOX_MM = 40.0
DENT_DEPTH_MM = 2.0
DENT_RADIUS_MM = 8.0


@dataclass
class Reply:
    status: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


def http(port: int, method: str, path: str, *, body: Any = None, headers: dict[str, str] | None = None,
         host: str | None = None, timeout_s: float = 30.0, token: str | None = None) -> Reply:
    """One request with a raw path (no normalisation, so path tricks reach the server as sent).

    ``token``: the station's access token, sent as ``Authorization: Bearer``.
    """
    conn = httplib.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
    try:
        data = None if body is None else (body if isinstance(body, bytes) else json.dumps(body).encode())
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", host if host is not None else f"127.0.0.1:{port}")
        if token is not None:
            conn.putheader("Authorization", f"Bearer {token}")
        for key, value in (headers or {}).items():
            conn.putheader(key, value)
        if data is not None:
            conn.putheader("Content-Type", "application/json")
        conn.putheader("Content-Length", str(len(data or b"")))
        conn.endheaders(data)
        response = conn.getresponse()
        return Reply(response.status, {k: v for k, v in response.getheaders()}, response.read())
    finally:
        conn.close()


def box_scan(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points (and normals) on the surface of the box, with 0.05 mm noise."""
    box = trimesh.creation.box(extents=(BOX_MM, BOX_MM, BOX_MM))
    points, faces = trimesh.sample.sample_surface(box, n, seed=int(rng.integers(1 << 30)))
    return points + rng.normal(0, 0.05, points.shape), box.face_normals[faces]


def dent_labels(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances and regions of a dent of :data:`DENT_DEPTH_MM` on the top face; some points without data."""
    top = points[:, 2] > BOX_MM / 2 - 0.5
    radial = np.linalg.norm(points[:, :2], axis=1)
    in_dent = top & (radial < DENT_RADIUS_MM)
    distance = np.where(in_dent, -DENT_DEPTH_MM * (1 - (radial / DENT_RADIUS_MM) ** 2), 0.01)
    region = np.where(in_dent, 0, -1)
    no_data = points[:, 2] < -BOX_MM / 2 + 0.5  # the face on the table: never seen
    return distance, region, no_data


def make_station(tmp_path: Path, web: dict[str, Any] | None = None) -> tuple[Any, History]:
    """A config and a history: v1 → v2 (dent) → v3, then head back to v2 and v4 (a branch)."""
    raw: dict[str, Any] = {"station": {"data_dir": str(tmp_path / "data")},
                           "control": {"socket": str(tmp_path / "control.sock")}}
    if web is not None:
        raw["web"] = web
    config = config_from_dict(raw, tmp_path / "station.toml")
    history = History.from_config(config)
    rng = np.random.default_rng(7)
    work = tmp_path / "work"
    work.mkdir()
    model = write_mesh(work / "model.stl", trimesh.creation.box(extents=(BOX_MM, BOX_MM, BOX_MM)))
    points, normals = box_scan(rng, 3000)
    scan = write_ply(work / "scan1.ply", points, normals)
    history.commit(NewVersion(parent=None, trigger="pedal", files={"scan": scan, "model": model}, units="mm",
                              points=len(points), model_format="stl"))
    for i, parent in ((2, 1), (3, 2), (4, 2)):
        if i == 4:
            history.checkout(2)
        points, normals = box_scan(rng, 3000)
        distance, region, no_data = dent_labels(points) if i == 2 else (
            np.full(len(points), 0.01), np.full(len(points), -1), np.zeros(len(points), bool))
        scan = write_ply(work / f"scan{i}.ply", points, normals)
        labels = write_ply(work / f"labels{i}.ply", points, normals,
                           {"region": region, "distance": distance, "no_data": no_data})
        regions = [] if i != 2 else [{
            "id": 0, "kind": "removed", "points": int((region == 0).sum()), "area": 201.0,
            "volume": 201.0, "max_depth": DENT_DEPTH_MM, "centroid": [0.0, 0.0, BOX_MM / 2],
            "bbox": [[-8, -8, 18], [8, 8, 20]]}]
        # Each version's model differs a little, so hashes tell the downloads apart.
        mesh = trimesh.creation.box(extents=(BOX_MM, BOX_MM, BOX_MM + i * 0.1))
        model = write_mesh(work / f"model{i}.stl", mesh)
        history.commit(NewVersion(parent=parent, trigger="pedal" if i != 3 else "cli",
                                  files={"scan": scan, "model": model, "labels": labels}, units="mm",
                                  points=len(points), transform=np.eye(4), rmse=0.05, fitness=0.93,
                                  ambiguous=i == 3, level_of_detection=0.2, regions=regions,
                                  model_format="stl"))
    return config, history


def test_fixture_history_has_a_branch(tmp_path: Path) -> None:
    _config, history = make_station(tmp_path)
    with history:
        versions = {v.id: v for v in history.versions()}
        assert [versions[i].parent for i in (1, 2, 3, 4)] == [None, 1, 2, 2]
        assert history.head_id() == 4
        assert versions[2].regions[0]["kind"] == "removed"
