"""The page in real headless Chromium against a prepared history (fast: no scanning).

The history of :func:`test_web_common.make_station` has a branch (v2 → v3
and v2 → v4) and an ambiguous registration (v3), which a short daemon run
does not produce; the state is driven through a real
:class:`station.state.StateBus`, so these tests check that the page follows
pushed states (progress per view, scanner missing and why) without a reload.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_web_common import CHROMIUM, CHROMIUM_ARGS, TABLET, WIDE, make_station

from station.state import StateBus
from station.web.server import start_web_server

TOKEN = "bench-token-0123456789abcdef"

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium "
                                                              "(apt-get install chromium; CI installs it)")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api", reason="needs playwright (pip install playwright)")
    with sync_api.sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture
def served(tmp_path: Path) -> Iterator[dict[str, Any]]:
    config, history = make_station(tmp_path, web={"port": 0, "token": TOKEN})
    bus = StateBus()
    bus.update("state:changed", state="idle", status="waiting for pedal", head=4,
               scanner={"connected": True, "identity": {"model": "NX-TEST", "serial": "S1"}, "problem": None})
    handle = start_web_server(config, history, bus)
    yield {"url": handle.url, "bus": bus, "history": history}
    handle.stop()
    history.close()


def test_tree_branch_ambiguity_and_live_state(served: dict[str, Any], browser: Any, artifacts_dir: Path) -> None:
    page = browser.new_page(viewport=WIDE)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    # With a token configured, the page is closed until /?token= has set the cookie.
    response = page.goto(served["url"])
    assert response is not None and response.status == 401
    page.goto(f"{served['url']}?token={TOKEN}")
    assert page.url == served["url"]  # redirected to the page, token not left in the address bar
    page.wait_for_selector("#live.ok", timeout=20_000)

    # History: newest first, the branch indented and labelled, head marked.
    page.click('.tab[data-tab="history"]')
    page.wait_for_selector('.tree-row[data-version="1"]')
    order = page.eval_on_selector_all(".tree-row", "rows => rows.map(r => [r.dataset.version, r.dataset.depth])")
    assert order == [["4", "1"], ["3", "0"], ["2", "0"], ["1", "0"]]
    assert page.inner_text('.tree-row[data-version="4"] .badge.branch') == "branch from v2"
    assert page.is_visible('.tree-row[data-version="4"] .badge.head')
    assert page.is_visible('.tree-row[data-version="3"] .badge.warn')
    page.wait_for_function("() => [...document.querySelectorAll('.thumb')].every(i => i.complete && i.naturalWidth > 0)")
    shoot = lambda name: page.screenshot(path=str(artifacts_dir / f"web-page-{name}.png"))  # noqa: E731
    shoot("tree-1280x800")

    # v3's registration was ambiguous: the warning is shown with its numbers.
    page.locator('.tree-row[data-version="3"] button', has_text="Show").click()
    page.wait_for_selector("#ambiguity:not([hidden])")
    assert "ambiguous" in page.inner_text("#ambiguity")
    page.click('.tab[data-tab="history"]')
    page.locator('.tree-row[data-version="2"] button', has_text="Show").click()
    page.wait_for_selector("#ambiguity[hidden]", state="attached")
    assert page.locator("#regions tbody tr.removed").count() == 1
    assert "201 mm³" in page.inner_text("#regions")

    # Live state, pushed: progress per turntable view, then the scanner going missing, and why.
    bus = served["bus"]
    bus.update("state:changed", state="capturing", status="scanning", progress=None)
    bus.update("scan:progress", status="scanning 3/8", progress={"done": 3, "total": 8})
    page.wait_for_function("() => document.getElementById('progress-text').textContent === 'view 3 of 8'")
    assert page.inner_text("#state-pill") == "SCANNING"
    assert page.is_disabled("#scan-now")
    shoot("scanning-1280x800")
    bus.update("scanner:missing", state="scanner-missing", status="scanner missing: USB device 04b4:1004 gone",
               progress=None, scanner={"connected": False, "identity": None, "problem": "USB device 04b4:1004 gone"})
    page.wait_for_function("() => document.getElementById('status-bar').dataset.state === 'scanner-missing'")
    assert "USB device 04b4:1004 gone" in page.inner_text("#scanner-health")
    assert page.is_hidden("#progress")
    page.set_viewport_size(TABLET)
    page.wait_for_function("() => document.getElementById('deviation-img').complete && "
                           "document.getElementById('deviation-img').naturalWidth > 0")
    shoot("scanner-missing-800x1280")
    assert errors == []
    page.close()
