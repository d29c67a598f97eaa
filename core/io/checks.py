"""What a file must be before it is read and what it must hold after: one line per problem.

Every check raises :class:`core.errors.InputError` naming the file; a file
that passes the header checks is handed to its library reader, and what the
reader returns passes :func:`check_geometry` before any later stage sees it.
Header checks catch what a library would otherwise allocate or misread (a
PCD declaring more points than its bytes hold, a binary STL cut short).
"""

from __future__ import annotations

import errno
import struct
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.types import Geometry

#: Largest coordinate magnitude a file may hold. A turntable scanner's part
#: is under a metre across; in any unit the station meets (m, mm, inch) a
#: coordinate of a million is no physical part, but an overflowed or
#: garbage number that would turn every later distance into inf or NaN.
MAX_COORDINATE = 1e6


def check_readable(path: Path) -> None:
    """Refuse what is not a readable, non-empty regular file (a missing one, a link loop, a folder)."""
    try:
        info = path.stat()
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise InputError("symbolic link loop", path) from None
        if path.is_symlink():
            raise InputError("no such file (a symbolic link to nothing)", path) from None
        if exc.errno == errno.ENOENT:
            raise InputError("no such file", path) from None
        raise InputError(f"cannot read ({exc.strerror})", path) from None
    if path.is_dir():
        raise InputError("is a directory, not a file", path)
    if not path.is_file():
        raise InputError("not a regular file", path)
    try:
        with open(path, "rb"):
            pass
    except OSError as exc:
        reason = "permission denied" if exc.errno == errno.EACCES else exc.strerror
        raise InputError(f"not readable ({reason})", path) from None
    if info.st_size == 0:
        raise InputError("empty file", path)


def check_geometry(geometry: Geometry, path: Path) -> None:
    """Refuse what a reader returned when later stages cannot use it: empty, non-finite, past any physical size."""
    if geometry.mesh is not None:
        mesh = geometry.mesh
        if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
            raise InputError("mesh has no triangles", path)
        used = np.asarray(mesh.vertices)[np.unique(np.asarray(mesh.faces))]
        if not np.isfinite(used).all():
            raise InputError("mesh has NaN or infinite vertex coordinates", path)
        _check_magnitude(used, path)
        with np.errstate(all="ignore"):
            area = float(np.asarray(mesh.area_faces).sum())
        if not area > 0:
            raise InputError(f"mesh has zero surface area (all {len(mesh.faces)} triangles degenerate)", path)
        return
    if geometry.cloud is not None:
        points = geometry.cloud.points
        if len(points) == 0:
            raise InputError("no points", path)
        bad = ~np.isfinite(points).all(axis=1)
        if bad.any():
            raise InputError(f"{int(bad.sum())} points have NaN or infinite coordinates", path)
        _check_magnitude(points, path)
        if len(points) > 1 and not (points.max(axis=0) > points.min(axis=0)).any():
            raise InputError(f"all {len(points)} points coincide", path)


def _check_magnitude(points: np.ndarray, path: Path) -> None:
    largest = float(np.abs(points).max(initial=0.0))
    if largest > MAX_COORDINATE:
        raise InputError(f"coordinates up to {largest:.3g}, beyond any physical size "
                         f"(at most {MAX_COORDINATE:.0e} in the file's units)", path)


def check_binary_stl(path: Path) -> None:
    """Say what is wrong with a binary STL whose size and triangle count disagree.

    A binary STL is an 80-byte header, a little-endian triangle count and
    50 bytes per triangle; an ASCII one starts with ``solid`` (a binary
    header may too, so the size decides).
    """
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
    if len(head) < 84:
        if head.lstrip().startswith(b"solid"):
            return
        raise InputError(f"binary STL cut short: {size} bytes, less than its 84-byte header", path)
    declared = struct.unpack("<I", head[80:84])[0]
    if size == 84 + 50 * declared:
        return
    if head.lstrip().startswith(b"solid"):
        return  # ASCII: trimesh parses it
    held = (size - 84) / 50
    if size < 84 + 50 * declared:
        raise InputError(f"binary STL cut short: it declares {declared} triangles, the file holds "
                         f"{held:.4g}", path)
    raise InputError(f"binary STL triangle count is wrong: it declares {declared}, the file holds "
                     f"{held:.4g}", path)


def check_pcd_header(path: Path) -> None:
    """Refuse a PCD header whose point count the file cannot hold (Open3D would allocate it)."""
    with open(path, "rb") as fh:
        head = fh.read(4096).decode("ascii", errors="replace").splitlines()
    fields: dict[str, list[str]] = {}
    for line in head:
        words = line.split()
        if words and not words[0].startswith("#"):
            fields[words[0].upper()] = words[1:]
            if words[0].upper() == "DATA":
                break
    if "DATA" not in fields:
        return  # no header: the reader says so
    try:
        points = int((fields.get("POINTS") or ["0"])[0])
        sizes = [int(v) for v in fields.get("SIZE", [])]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
    except ValueError:
        raise InputError("bad PCD header (POINTS, SIZE or COUNT is not a number)", path) from None
    if points < 0:
        raise InputError(f"PCD header declares a negative point count ({points})", path)
    data = (fields["DATA"] or ["ascii"])[0].lower()
    # Each ASCII row is at least one digit and a separator per value.
    per_point = sum(s * c for s, c in zip(sizes, counts, strict=False)) if data == "binary" \
        else 2 * max(1, sum(counts))
    if data in ("ascii", "binary") and points * per_point > path.stat().st_size:
        raise InputError(f"PCD header declares {points} points, more than the file's "
                         f"{path.stat().st_size} bytes can hold", path)
