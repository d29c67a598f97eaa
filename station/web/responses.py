"""What the API answers: :class:`Response` values, errors, and a version's files as responses."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from core.io.jsonable import dumps
from station.history import Version


@dataclass
class Response:
    """What the server sends: status, body, headers."""

    status: int
    body: bytes = b""
    content_type: str = "application/json"
    headers: dict[str, str] = field(default_factory=dict)


def json_response(status: int, value: object, headers: Mapping[str, str] | None = None) -> Response:
    body = dumps(value).encode()
    return Response(status, body, "application/json", dict(headers or {}))


def error(status: int, message: str) -> Response:
    return json_response(status, {"error": message, "status": status})


class ApiError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def file_response(version: Version, role: str, stem: str, attachment: bool) -> Response:
    f = version.files.get(role)
    if f is None:
        raise ApiError(404, f"version {version.id} has no {role} file")
    try:
        data = f.path.read_bytes()
    except FileNotFoundError:
        raise ApiError(410, f"version {version.id}'s {role} blob is missing from the store "
                            "(run the daemon's recovery check)") from None
    suffix = f.suffix or ""
    types = {".stl": "model/stl", ".3mf": "model/3mf", ".step": "model/step", ".stp": "model/step",
             ".ply": "application/octet-stream", ".png": "image/png", ".json": "application/json"}
    headers = immutable() | ({"X-Content-SHA256": f.sha256})
    if attachment:
        headers |= attachment_headers(f"{stem}{suffix}")
    return Response(200, data, types.get(suffix, "application/octet-stream"), headers)


def mesh_as(path: Path, file_type: str, units: str) -> bytes:
    from core.io.files import read_mesh

    mesh = read_mesh(path)
    if file_type == "3mf":
        from station.web.threemf import mesh_to_3mf

        return mesh_to_3mf(mesh.vertices, mesh.faces, units=units)
    data = mesh.export(file_type=file_type)
    return data if isinstance(data, bytes) else str(data).encode()  # STL/PLY export bytes


def attachment_headers(filename: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{filename}"'}


def immutable() -> dict[str, str]:
    # Blobs are content-addressed and a version never changes: cache freely.
    return {"Cache-Control": "private, max-age=86400"}
