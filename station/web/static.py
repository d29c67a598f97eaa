"""The page's static files and the installed three.js modules, served by fixed URL lists.

No request path is ever joined to a directory: the page's files are a fixed
table and a three.js path is checked part by part against the installed package.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import mimetypes
import re
from pathlib import Path

from station.web.responses import Response, error

WEB_DIR = Path(__file__).resolve().parent
STATIC_DIR = WEB_DIR / "static"
THREE_DIR = WEB_DIR / "node_modules" / "three"
#: The page's files by URL: a fixed list, so no request path is ever joined to a directory.
STATIC_FILES = {"/": "index.html", "/index.html": "index.html", "/app.js": "app.js",
                "/viewer.js": "viewer.js", "/style.css": "style.css"}
#: Only these parts of the three package are served (the module build and the add-ons).
THREE_PREFIXES = ("build/", "examples/jsm/")


def static_response(path: str) -> Response:
    """A page file or a file of the three package by URL path, or a 404."""
    name = STATIC_FILES.get(path)
    if name is not None:
        file = STATIC_DIR / name
    elif path.startswith("/vendor/three/"):
        three = three_file(path.removeprefix("/vendor/three/"))
        if three is None:
            return error(404, f"{path}: not a file of the three package (is it installed?)")
        file = three
    else:
        return error(404, f"no such page: {path}")
    try:
        data = file.read_bytes()
    except OSError:
        return error(404, f"{path}: not installed")
    kind = mimetypes.guess_type(file.name)[0] or "application/octet-stream"
    if file.suffix == ".js":
        kind = "text/javascript"
    cache = "no-cache" if name is not None else "public, max-age=3600"
    return Response(200, data, f"{kind}; charset=utf-8" if kind.startswith("text/") else kind,
                    {"Cache-Control": cache})


@functools.cache
def content_security_policy() -> str:
    """Only our own scripts run; the page's inline import map is allowed by its hash."""
    try:
        html = (STATIC_DIR / "index.html").read_text(encoding="utf-8")
    except OSError:
        html = ""
    allowed = ""
    for block in re.findall(r'<script type="importmap">(.*?)</script>', html, flags=re.S):
        digest = base64.b64encode(hashlib.sha256(block.encode()).digest()).decode()
        allowed += f" 'sha256-{digest}'"
    return ("default-src 'self'; img-src 'self' data: blob:; style-src 'self'; "
            f"script-src 'self'{allowed}; connect-src 'self'; frame-ancestors 'none'")


def three_file(rel: str) -> Path | None:
    """A file of the installed three package, or None (path tricks included)."""
    if not rel.startswith(THREE_PREFIXES) or "\\" in rel or "\0" in rel:
        return None
    parts = rel.split("/")
    if any(part in ("", ".", "..") for part in parts):
        return None
    file = (THREE_DIR / rel).resolve()
    root = THREE_DIR.resolve()
    if not file.is_relative_to(root) or not file.is_file():
        return None
    return file
