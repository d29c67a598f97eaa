"""The bench display's HTTP API, independent of the server plumbing.

Routes (all JSON unless noted; errors are ``{"error": "..."}`` with a 4xx/5xx).
Every one needs the access token (:mod:`station.web.security`), the
session with its CSRF token too::

    GET  /api/session                      {"csrf": ..., "units": ...}  (same-origin scripts only)
    GET  /api/state                        the daemon's state dict (+ "triggers" health)
    GET  /api/events                       text/event-stream of state dicts (server.py)
    GET  /api/parts                        {"parts": [...], "current": name, "station": name, "stations": [...]}
    GET  /api/versions?part=&station=&limit=&before=
                                           {"head": id, "part": name, "versions": [summary, ...] oldest
                                            first, "total": n, "next_before": id | null} (one page,
                                            newest versions first; next_before asks for older ones)
    GET  /api/versions/<id>                one version in full (regions, registration, files)
    GET  /api/versions/<id>/deviation.png  the stored map, else drawn from scan_labels.ply
    GET  /api/versions/<id>/histogram.png  likewise
    GET  /api/versions/<id>/thumb.png      small picture (deviation map, else the model)
    GET  /api/versions/<id>/cloud.bin      deviation-coloured points (render.cloud_payload)
    GET  /api/versions/<id>/model.stl      the model mesh for the 3D view
    GET  /api/versions/<id>/download/<what>   what: model | model.stl | model.3mf | model.step | scan
    POST /api/scan                         {"accepted": true, "queued": bool, "ticket": n}
    POST /api/checkout   {"version": id}   {"head": id, "branches_beside": [...]}
    POST /api/part       {"part": name}    {"current": name}: this station's next scans belong to it

Version ids are parsed as plain positive integers before the history is
asked, and files are served only as blobs named by the version's rows: no
part of a URL is ever joined to a filesystem path, so nothing outside the
data dir can be reached.
"""

from __future__ import annotations

import logging
import re
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from station.bounded import RequestError, loads_bounded
from station.errors import HistoryError, UnknownVersionError
from station.history import History, Version
from station.state import StationState
from station.web import render
from station.web.backend import ActionRefused, Backend
from station.web.responses import (
    ApiError,
    Response,
    attachment_headers,
    error,
    file_response,
    immutable,
    json_response,
    mesh_as,
)

logger = logging.getLogger(__name__)

_VERSION_ROUTE = re.compile(r"^/api/versions/([^/]+)(?:/(.*))?$")
_ID = re.compile(r"^[1-9][0-9]{0,17}$")
MAX_BODY_BYTES = 16 * 1024
#: Rendered pictures kept in memory (keyed by blob hash, so never stale).
CACHE_ENTRIES = 96
DOWNLOADS = ("model", "model.stl", "model.3mf", "model.step", "scan")
#: Versions per page of ``/api/versions`` (the page asks for older ones on demand).
PAGE_VERSIONS = 50
MAX_PAGE_VERSIONS = 500


class WebApi:
    """Answers API requests from a history and a :class:`~station.web.backend.Backend`.

    Parameters
    ----------
    history : station.history.History
    backend : Backend
    csrf : str
        Returned by ``/api/session`` for the page to send back on actions.
    triggers : callable, optional
        Returns the trigger health list (``[{"name", "type", "ok", "status"}]``).
    """

    def __init__(self, history: History, backend: Backend, csrf: str,
                 triggers: Callable[[], list[dict[str, Any]]] | None = None) -> None:
        self.history = history
        self.backend = backend
        self.csrf = csrf
        self.triggers = triggers
        self._cache: OrderedDict[tuple[str, str], bytes] = OrderedDict()
        self._cache_lock = threading.Lock()
        # Rendering is CPU-heavy; one at a time keeps a 2-core bench PC responsive.
        self._render_lock = threading.Lock()

    # -- dispatch -------------------------------------------------------------

    def handle(self, method: str, path: str, body: bytes = b"",
               query: Mapping[str, list[str]] | None = None) -> Response:
        """Answer one request whose security checks the server has already made."""
        try:
            if method == "GET":
                return self._get(path, query or {})
            if method == "POST":
                return self._post(path, body)
            return error(405, f"method {method} not allowed")
        except ApiError as exc:
            return error(exc.status, str(exc))
        except ActionRefused as exc:
            return error(exc.status, str(exc))
        except UnknownVersionError:
            return error(404, f"no such version: {path}")
        except HistoryError as exc:
            # The store's messages may name the database URL or blob paths: the log gets them.
            logger.warning("web: %s %s: %s", method, path, exc)
            return error(404, f"{path}: {redact(str(exc))}")

    def state(self) -> dict[str, Any]:
        """The live state with the trigger (pedal) health added."""
        return self.decorate(self.backend.snapshot())

    def decorate(self, state: StationState) -> dict[str, Any]:
        """The state as the page gets it: the daemon's fields and ``triggers`` (their health)."""
        return {**state, "triggers": self.triggers() if self.triggers else []}

    def _get(self, path: str, query: Mapping[str, list[str]]) -> Response:
        if path == "/api/session":
            return json_response(200, {"csrf": self.csrf}, {"Cache-Control": "no-store"})
        if path == "/api/state":
            return json_response(200, self.state(), {"Cache-Control": "no-store"})
        if path == "/api/versions":
            return json_response(200, self.versions(query), {"Cache-Control": "no-store"})
        if path == "/api/parts":
            return json_response(200, self.parts(), {"Cache-Control": "no-store"})
        match = _VERSION_ROUTE.match(path)
        if not match:
            raise ApiError(404, f"no such API route: {path}")
        version = self._version(match.group(1))
        rest = match.group(2)
        if rest is None or rest == "":
            return json_response(200, self.detail(version), {"Cache-Control": "no-store"})
        if rest in ("deviation.png", "histogram.png", "thumb.png"):
            return self._picture(version, rest.removesuffix(".png"))
        if rest == "cloud.bin":
            labels = self._labels_file(version)
            data = self._cached(version.files["labels"].sha256, "cloud",
                                lambda: render.cloud_payload(render.read_labels(labels)))
            return Response(200, data, "application/octet-stream", immutable())
        if rest == "model.stl":
            return self._download(version, "model.stl", attachment=False)
        if rest.startswith("download/"):
            return self._download(version, rest.removeprefix("download/"))
        raise ApiError(404, f"no such version resource: {rest!r}")

    def _post(self, path: str, body: bytes) -> Response:
        if path == "/api/scan":
            return json_response(202, self.backend.scan())
        if path == "/api/checkout":
            request = _json_body(body)
            ref = request.get("version")
            version = self._version(str(ref) if isinstance(ref, int) and not isinstance(ref, bool) else ref)
            version = self.backend.checkout(self.history, version.id)
            children = self.history.children(version.id)
            return json_response(200, {"head": version.id, "branches_beside": children})
        if path == "/api/part":
            name = _json_body(body).get("part")
            if not isinstance(name, str) or not name:
                raise ApiError(400, "give the part's name: {\"part\": \"NAME\"}")
            part = self.backend.use_part(self.history, name)
            logger.info("web: station %s now scans part %s", self.history.station, part.name)
            return json_response(200, {"current": part.name, "head": part.head})
        raise ApiError(404, f"no such action: {path}")

    # -- versions -------------------------------------------------------------

    def versions(self, query: Mapping[str, list[str]] | None = None) -> dict[str, Any]:
        """One page of a part's versions (newest first, returned oldest first), filtered by station."""
        query = query or {}
        part = _query_text(query, "part") or self.history.current_part_name()
        station = _query_text(query, "station")
        limit = _query_int(query, "limit", PAGE_VERSIONS, 1, MAX_PAGE_VERSIONS) or PAGE_VERSIONS
        before = _query_int(query, "before", None, 1, None)
        page, total = self.history.page(part, station=station, limit=limit, before=before)
        head = self.history.head_id(part)
        children: dict[int, list[int]] = {}
        for vid, parent in self.history.parent_links(part):  # ids only: cheap for a long history
            if parent is not None:
                children.setdefault(parent, []).append(vid)
        older = page[-1].id if len(page) == limit and total > limit else None
        return {"head": head, "part": part, "station": station, "total": total, "next_before": older,
                "versions": [summary(v, head, children.get(v.id, [])) for v in reversed(page)]}

    def parts(self) -> dict[str, Any]:
        return {"parts": [p.to_dict() for p in self.history.parts()], "current": self.history.current_part_name(),
                "station": self.history.station, "stations": self.history.stations()}

    def detail(self, version: Version) -> dict[str, Any]:
        head = self.history.head_id(version.part)
        children = self.history.children(version.id)
        out = summary(version, head, children)
        out.update({
            "registration": {"transform": version.transform, "rmse": version.rmse, "fitness": version.fitness,
                             "ambiguous": version.ambiguous},
            "device": dict(version.device), "trigger_detail": dict(version.trigger_detail),
            "summary": dict(version.summary),
            # Hashes let a user check a download; blob paths stay private to the server.
            "files": {role: {"sha256": f.sha256, "size_bytes": f.size_bytes, "suffix": f.suffix}
                      for role, f in sorted(version.files.items())},
        })
        return out

    def _version(self, ref: object) -> Version:
        if not isinstance(ref, str) or not _ID.match(ref):
            raise ApiError(400, f"bad version id {ref!r}: use a positive whole number")
        return self.history.get(int(ref))

    # -- files ------------------------------------------------------------------

    def _download(self, version: Version, what: str, *, attachment: bool = True) -> Response:
        if what not in DOWNLOADS:
            raise ApiError(404, f"cannot download {what!r} (one of: {', '.join(DOWNLOADS)})")
        if what == "scan":
            return file_response(version, "scan", f"v{version.id}-scan", attachment)
        model = version.files.get("model")
        if model is None:
            raise ApiError(404, f"version {version.id} has no model")
        stored = model.suffix.lstrip(".") or version.model_format or "stl"
        wanted = stored if what == "model" else what.removeprefix("model.")
        if wanted == stored:
            return file_response(version, "model", f"v{version.id}-model", attachment)
        if wanted == "3mf" and stored == "stl":
            data = self._cached(model.sha256, "3mf", lambda: mesh_as(model.path, "3mf", version.units))
            return Response(200, data, "model/3mf", attachment_headers(f"v{version.id}-model.3mf") | immutable())
        if wanted == "stl" and stored in ("step", "stp", "3mf"):
            data = self._cached(model.sha256, "stl", lambda: mesh_as(model.path, "stl", version.units))
            return Response(200, data, "model/stl", (attachment_headers(f"v{version.id}-model.stl") if attachment
                                                     else {}) | immutable())
        raise ApiError(404, f"version {version.id}'s model is {stored.upper()}: no {wanted.upper()} "
                            "form of it exists")

    def _labels_file(self, version: Version) -> Path:
        if "labels" not in version.files:
            raise ApiError(404, f"version {version.id} has no labelled scan (it was not compared "
                                "with anything)")
        return version.files["labels"].path

    def _picture(self, version: Version, kind: str) -> Response:
        stored = version.files.get("deviation" if kind == "thumb" else kind)
        if kind != "thumb" and stored is not None:
            return file_response(version, kind, f"v{version.id}-{kind}", attachment=False)
        if "labels" in version.files:
            labels = version.files["labels"]
            regions = list(version.regions)

            def draw() -> bytes:
                data = render.read_labels(labels.path)
                if kind == "histogram":
                    return render.histogram_png(data, version.level_of_detection, version.units)
                size = 240 if kind == "thumb" else 720
                return render.deviation_png(data, regions, size, version.units)

            png = self._cached(labels.sha256, kind, draw)
        elif kind != "histogram" and "model" in version.files:
            model = version.files["model"]

            def draw_model() -> bytes:
                import trimesh

                from core.io.files import read_mesh

                mesh: trimesh.Trimesh = read_mesh(model.path)
                return render.model_png(mesh.vertices, mesh.faces, 240 if kind == "thumb" else 720)

            png = self._cached(model.sha256, f"model-{kind}", draw_model)
        else:
            raise ApiError(404, f"version {version.id} has no {kind} picture (no change was measured)")
        return Response(200, png, "image/png", immutable())

    def _cached(self, sha256: str, kind: str, make: Callable[[], bytes]) -> bytes:
        key = (sha256, kind)
        with self._cache_lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
        with self._render_lock:
            with self._cache_lock:
                if key in self._cache:
                    return self._cache[key]
            data = make()
        with self._cache_lock:
            self._cache[key] = data
            while len(self._cache) > CACHE_ENTRIES:
                self._cache.popitem(last=False)
        return data


def summary(version: Version, head: int | None, children: list[int]) -> dict[str, Any]:
    """The per-version fields the history list and tree need."""
    files = version.files
    model_suffix = files["model"].suffix.lstrip(".") if "model" in files else ""
    downloads = {}
    if "model" in files:
        downloads["model"] = f"/api/versions/{version.id}/download/model"
        if model_suffix == "stl":
            downloads["model.3mf"] = f"/api/versions/{version.id}/download/model.3mf"
        if model_suffix in ("step", "stp"):
            downloads["model.stl"] = f"/api/versions/{version.id}/download/model.stl"
    if "scan" in files:
        downloads["scan"] = f"/api/versions/{version.id}/download/scan"
    return {
        "id": version.id, "parent": version.parent, "children": children, "is_head": version.id == head,
        "part": version.part, "station": version.station,
        "created": version.created.isoformat(), "trigger": version.trigger, "units": version.units,
        "points": version.points, "rmse": version.rmse, "fitness": version.fitness,
        "ambiguous": version.ambiguous, "level_of_detection": version.level_of_detection,
        "regions": version.regions, "model_format": version.model_format or model_suffix,
        "removed_volume": sum(float(r.get("volume") or 0) for r in version.regions if r.get("kind") == "removed"),
        "added_volume": sum(float(r.get("volume") or 0) for r in version.regions if r.get("kind") == "added"),
        "has": {"labels": "labels" in files, "deviation": "deviation" in files or "labels" in files,
                "model": "model" in files, "scan": "scan" in files},
        "downloads": downloads,
    }


def redact(message: str) -> str:
    """``message`` without database URLs and absolute paths (what only the server should see)."""
    message = re.sub(r"\b[a-z][a-z0-9+.-]*://\S+", "<database>", message)
    return re.sub(r"(?<![\w<])/(?:[^\s/]+/)+[^\s/]*", "<path>", message)


def _query_text(query: Mapping[str, list[str]], name: str) -> str | None:
    values = query.get(name) or []
    return values[0] if values and values[0] else None


def _query_int(query: Mapping[str, list[str]], name: str, default: int | None, low: int,
               high: int | None) -> int | None:
    text = _query_text(query, name)
    if text is None:
        return default
    if not _ID.match(text):
        raise ApiError(400, f"{name}={text[:20]!r}: use a positive whole number")
    value = int(text)
    return max(low, value) if high is None else min(max(low, value), high)


def _json_body(body: bytes) -> dict[str, Any]:
    if len(body) > MAX_BODY_BYTES:
        raise ApiError(413, f"request body over {MAX_BODY_BYTES} bytes")
    try:
        value = loads_bounded(body or b"{}", max_bytes=MAX_BODY_BYTES)
    except RequestError as exc:
        raise ApiError(400, f"request body: {exc}") from None
    if not isinstance(value, dict):
        raise ApiError(400, "request body must be a JSON object")
    return value
