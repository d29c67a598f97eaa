"""``station web`` keeps Alembic's INFO lines off the terminal unless asked with -v."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: A log line of Alembic's loggers, as the CLI formats them ("INFO alembic.runtime...: ...").
ALEMBIC_LINE = re.compile(r"^[A-Z]+ alembic\.", re.M)


def _serve_once(tmp_path: Path, *verbose: str) -> str:
    """Start ``station web`` on a fresh history, stop it once it serves; its stderr."""
    config = tmp_path / "station.toml"
    config.write_text(f'[station]\ndata_dir = "{tmp_path / "data"}"\n\n'
                      f'[control]\nsocket = "{tmp_path / "control.sock"}"\n')
    err = tmp_path / "web.err"
    with err.open("w") as sink:
        proc = subprocess.Popen([sys.executable, "-m", "station.cli", *verbose, "--config", str(config),
                                 "web", "--port", "0"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=sink, text=True)
    try:
        deadline = time.monotonic() + 120
        while "bench display at" not in err.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"station web did not start: {err.read_text()[-2000:]}")
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
    return err.read_text()


def test_no_alembic_lines_by_default(tmp_path: Path) -> None:
    text = _serve_once(tmp_path)
    assert not ALEMBIC_LINE.search(text), text
    assert "bench display at http://127.0.0.1:" in text


def test_alembic_speaks_with_verbose(tmp_path: Path) -> None:
    assert ALEMBIC_LINE.search(_serve_once(tmp_path, "-v"))
