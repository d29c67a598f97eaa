"""The station process defers Open3D's plotly helpers, and they still work when called."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

PROBE = """
import json, sys
from station.lazy_imports import defer_open3d_plotly
defer_open3d_plotly()
import open3d as o3d
before = "dash" in sys.modules
cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]))
figure = o3d.visualization.get_plotly_fig([cloud])
print(json.dumps({"dash_before": before, "dash_after": "dash" in sys.modules,
                  "figure": type(figure).__name__, "points": len(figure.data[0].x),
                  "module": type(sys.modules["open3d.visualization.draw_plotly"]).__name__}))
"""


def test_plotly_helpers_load_on_first_call():
    out = subprocess.run([sys.executable, "-c", PROBE], check=True, capture_output=True, text=True)
    probe = json.loads(out.stdout.strip().splitlines()[-1])
    assert probe == {"dash_before": False, "dash_after": True, "figure": "Figure", "points": 2,
                     "module": "module"}


def test_station_register_does_not_import_dash(tmp_path):
    probe = ("import sys; from station.cli import main; code = main(sys.argv[1:]); "
             "assert 'dash' not in sys.modules, 'dash was imported'; sys.exit(code)")
    import numpy as np

    from core.io.files import write_ply

    rng = np.random.default_rng(0)
    # A surface (an ellipsoid with a bump, so the pose is unique), not a blob of points:
    # registration refuses a cloud that fills space as scatter.
    directions = rng.normal(size=(3000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    bump = 1.0 + 0.5 * np.exp(-np.sum((directions - [0.6, 0.6, 0.53]) ** 2, axis=1) / 0.05)
    points = directions * bump[:, None] * np.array([3.0, 2.0, 1.0])
    write_ply(tmp_path / "a.ply", points)
    write_ply(tmp_path / "b.ply", points + np.array([0.1, 0.0, 0.0]))
    out = subprocess.run([sys.executable, "-c", probe, "register", str(tmp_path / "a.ply"),
                          str(tmp_path / "b.ply"), "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert np.allclose(np.asarray(json.loads(out.stdout)["transform"])[:3, 3], [0.1, 0.0, 0.0], atol=0.02)


#: What ``station history`` must not load: the ORM and migrations, the geometry stack, the web server.
NOT_FOR_HISTORY = ("sqlalchemy", "alembic", "numpy", "open3d", "trimesh", "scipy", "station.web",
                   "station.history.store", "station.history.models", "station.pipeline")

HISTORY_PROBE = """
import json, sys
from station.cli import main
code = main(sys.argv[1:])
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in ("psycopg", "sqlite3")
                        or any(m == n or m.startswith(n + ".") for n in {not_for}))), file=sys.stderr)
sys.exit(code)
"""


@pytest.mark.parametrize("engine", ["sqlite", "postgresql"])
def test_station_history_loads_neither_the_orm_nor_numpy(engine: str, tmp_path, request) -> None:
    from station.history import History, NewVersion

    url = (f"sqlite:///{tmp_path / 'data' / 'history.sqlite3'}" if engine == "sqlite"
           else request.getfixturevalue("pg_url"))
    scan = tmp_path / "scan.ply"
    scan.write_bytes(b"ply")
    with History(url, tmp_path / "data", station="bench-1") as history:
        history.new_part("bracket")
        first = history.commit(NewVersion(parent=None, trigger="pedal", files={"scan": scan}, part="bracket"))
    config = tmp_path / "station.toml"
    database = f'database_url = "{url}"\n' if engine == "postgresql" else ""
    config.write_text(f'[station]\ndata_dir = "{tmp_path / "data"}"\nname = "bench-1"\n{database}')
    out = subprocess.run([sys.executable, "-c", HISTORY_PROBE.format(not_for=repr(NOT_FOR_HISTORY)),
                          "--config", str(config), "history", "--part", "bracket", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert [e["id"] for e in json.loads(out.stdout)] == [first.id]
    loaded = json.loads(out.stderr.strip().splitlines()[-1])
    driver = "sqlite3" if engine == "sqlite" else "psycopg"
    # It read the database through the engine's driver alone.
    assert {m.split(".")[0] for m in loaded} == {driver}, loaded
