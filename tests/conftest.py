"""Shared fixtures: where the real data lives (``tests/data``), hardware opt-in."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from pg import pg_url, postgres_server  # noqa: F401  (a real PostgreSQL for the shop tests)

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SCAN_STATION_DATA", ROOT / "tests" / "data"))
ARTIFACTS = ROOT / "tests" / "artifacts"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hw-url", default=None,
                     help="run the driver contract tests against a real device at this URL "
                          "(usb:VID:PID[:serial] for the NextEngine-style scanner, a serial port for the Digitizer-style board)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hw-url"):
        return
    skip = pytest.mark.skip(reason="needs real hardware: pass --hw-url")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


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
