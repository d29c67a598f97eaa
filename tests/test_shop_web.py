"""The bench page's API for a shop: parts, the station of each version, filters, pages.

Over real HTTP against a real history on SQLite and on PostgreSQL (files
downloaded from the database), as ``test_web_api.py`` does for one part.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_web_common import http

from station.config import config_from_dict
from station.history import History, NewVersion
from station.state import StateBus
from station.web.security import CSRF_HEADER
from station.web.server import start_web_server

VERSIONS = 7


@pytest.fixture(params=["sqlite", "postgresql"])
def shop(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[dict[str, Any]]:
    url = (f"sqlite:///{tmp_path / 'data' / 'history.sqlite3'}" if request.param == "sqlite"
           else request.getfixturevalue("pg_url"))
    raw = {"station": {"data_dir": str(tmp_path / "data"), "database_url": url, "name": "bench-1"},
           "control": {"socket": str(tmp_path / "control.sock")}, "web": {"port": 0}}
    config = config_from_dict(raw, tmp_path / "station.toml")
    history = History.from_config(config)
    history.new_part("bracket")
    ids: dict[str, list[int]] = {"default": [], "bracket": []}
    # SQLite's files sit beside the database: its stations share the data dir; PostgreSQL's do not.
    other_dir = tmp_path / ("data" if request.param == "sqlite" else "other")
    with History(url, other_dir, station="bench-2") as other:
        for i in range(VERSIONS):
            for part, h in (("default", history), ("bracket", other)):
                scan = tmp_path / f"scan-{part}-{i}.ply"
                scan.write_bytes(f"ply {part} {i}".encode())
                parent = ids[part][-1] if ids[part] else None
                ids[part].append(h.commit(NewVersion(parent=parent, trigger="pedal", files={"scan": scan},
                                                     part=part)).id)
    bus = StateBus()
    bus.update("state:changed", state="idle", status="waiting",
               scanner={"connected": True, "identity": {"model": "sim"}, "problem": None})
    handle = start_web_server(config, history, bus, None)
    token = handle.settings.token
    yield {"history": history, "port": handle.port, "token": token, "ids": ids, "other_dir": other_dir,
           "csrf": http(handle.port, "GET", "/api/session", token=token).json()["csrf"]}
    handle.stop()
    history.close()


def get(shop: dict[str, Any], path: str) -> Any:
    reply = http(shop["port"], "GET", path, token=shop["token"])
    assert reply.status == 200, (path, reply.status, reply.body[:200])
    return reply.json()


def test_parts_and_stations_are_listed(shop: dict[str, Any]) -> None:
    data = get(shop, "/api/parts")
    assert data["current"] == "default" and data["station"] == "bench-1"
    assert {p["name"]: p["versions"] for p in data["parts"]} == {"bracket": VERSIONS, "default": VERSIONS}
    assert data["stations"] == ["bench-1", "bench-2"]


def test_versions_come_in_pages_of_a_part_newest_first(shop: dict[str, Any]) -> None:
    ids = shop["ids"]["bracket"]
    first = get(shop, "/api/versions?part=bracket&limit=3")
    assert first["part"] == "bracket" and first["total"] == VERSIONS and first["head"] == ids[-1]
    assert [v["id"] for v in first["versions"]] == ids[-3:]
    assert {(v["part"], v["station"]) for v in first["versions"]} == {("bracket", "bench-2")}
    assert first["versions"][-1]["is_head"] and first["next_before"] == ids[-3]
    seen = [v["id"] for v in first["versions"]]
    before = first["next_before"]
    while before is not None:
        more = get(shop, f"/api/versions?part=bracket&limit=3&before={before}")
        seen = [v["id"] for v in more["versions"]] + seen
        before = more["next_before"]
    assert seen == ids
    # Without a part: this station's current part.
    assert [v["id"] for v in get(shop, "/api/versions")["versions"]] == shop["ids"]["default"]
    assert get(shop, "/api/versions?part=bracket&station=bench-1")["versions"] == []
    assert http(shop["port"], "GET", "/api/versions?limit=x", token=shop["token"]).status == 400
    missing = http(shop["port"], "GET", "/api/versions?part=nope", token=shop["token"])
    assert missing.status == 404 and "sqlite" not in missing.body.decode() and "postgres" not in missing.body.decode()


def test_the_part_picker_sets_this_stations_part(shop: dict[str, Any]) -> None:
    base = {CSRF_HEADER: shop["csrf"], "Origin": f"http://127.0.0.1:{shop['port']}"}
    reply = http(shop["port"], "POST", "/api/part", body={"part": "bracket"}, headers=base, token=shop["token"])
    assert reply.status == 200 and reply.json() == {"current": "bracket", "head": shop["ids"]["bracket"][-1]}
    assert shop["history"].current_part_name() == "bracket"
    with History(shop["history"].url, shop["other_dir"], station="bench-2") as other:
        assert other.current_part_name() == "default"  # the other station's choice is its own
    assert http(shop["port"], "POST", "/api/part", body={"part": "nope"}, headers=base,
                token=shop["token"]).status == 404
    assert http(shop["port"], "POST", "/api/part", body={"part": "bracket"},
                token=shop["token"]).status == 403  # no CSRF header: refused like every action


def test_another_stations_file_downloads_with_its_hash(shop: dict[str, Any]) -> None:
    vid = shop["ids"]["bracket"][2]
    detail = get(shop, f"/api/versions/{vid}")
    assert detail["station"] == "bench-2" and detail["part"] == "bracket"
    reply = http(shop["port"], "GET", f"/api/versions/{vid}/download/scan", token=shop["token"])
    assert reply.status == 200 and hashlib.sha256(reply.body).hexdigest() == detail["files"]["scan"]["sha256"]


LONG_PART = 57  # more than a page (50)


@pytest.fixture
def long_shop(tmp_path: Path) -> Iterator[dict[str, Any]]:
    """A SQLite shop with two stations' versions: part 'gear' longer than one page."""
    raw = {"station": {"data_dir": str(tmp_path / "data"), "name": "bench-1"},
           "control": {"socket": str(tmp_path / "control.sock")}, "web": {"port": 0, "token": BROWSER_TOKEN}}
    config = config_from_dict(raw, tmp_path / "station.toml")
    history = History.from_config(config)
    history.new_part("gear")
    with History(history.url, tmp_path / "data", station="bench-2") as other:
        parent = None
        for i in range(LONG_PART):
            scan = tmp_path / f"scan-{i}.ply"
            scan.write_bytes(f"ply gear {i}".encode())
            h = history if i % 3 else other
            parent = h.commit(NewVersion(parent=parent, trigger="pedal", files={"scan": scan}, part="gear")).id
    scan = tmp_path / "scan-default.ply"
    scan.write_bytes(b"ply default")
    history.commit(NewVersion(parent=None, trigger="pedal", files={"scan": scan}))
    bus = StateBus()
    bus.update("state:changed", state="idle", status="waiting for pedal",
               scanner={"connected": True, "identity": {"model": "NX-TEST"}, "problem": None})
    handle = start_web_server(config, history, bus)
    yield {"url": handle.url, "history": history, "last": parent}
    handle.stop()
    history.close()


BROWSER_TOKEN = "shop-token-0123456789abcdef"


def test_the_page_picks_parts_filters_stations_and_pages(long_shop: dict[str, Any], artifacts_dir: Path) -> None:
    from test_web_common import CHROMIUM, CHROMIUM_ARGS, WIDE

    if not CHROMIUM.exists():
        pytest.fail(f"needs Debian's chromium at {CHROMIUM} (scripts/setup.sh --test installs it)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="needs playwright (pip install playwright)")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport=WIDE)
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"{long_shop['url']}?token={BROWSER_TOKEN}")
            page.wait_for_selector("#part-picker option", state="attached", timeout=20_000)
            assert page.locator("#part-picker").input_value() == "default"
            assert page.locator("#station-name").inner_text() == "station: bench-1"
            page.click('.tab[data-tab="history"]')
            page.wait_for_selector(".tree-row", timeout=20_000)
            assert page.locator(".tree-row").count() == 1
            # The picker: this station's next scans belong to gear; its first page of history shows.
            page.select_option("#part-picker", "gear")
            rows = page.locator(".tree-row")
            sync_api.expect(rows).to_have_count(50, timeout=20_000)
            assert long_shop["history"].current_part_name() == "gear"
            assert page.locator(f'.tree-row.head[data-version="{long_shop["last"]}"]').count() == 1
            assert "50 of 57 versions of gear" in page.locator("#history-count").inner_text()
            subs = page.locator(".tree-sub").all_inner_texts()
            assert any("bench-2" in t for t in subs) and any("bench-1" in t for t in subs)
            page.click("#older")
            sync_api.expect(rows).to_have_count(LONG_PART, timeout=20_000)
            assert page.locator("#older").is_hidden()
            # Only bench-2's versions (every third one, the first included).
            page.select_option("#station-filter", "bench-2")
            sync_api.expect(rows).to_have_count((LONG_PART + 2) // 3, timeout=20_000)
            assert all("bench-2" in t for t in page.locator(".tree-sub").all_inner_texts())
            page.screenshot(path=str(artifacts_dir / "shop-history.png"))
            assert errors == []
        finally:
            browser.close()
