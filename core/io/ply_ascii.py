"""A fast reader for ASCII PLY files.

plyfile parses ASCII PLY element by element through ``numpy.loadtxt``:
3.4 s for a 40k-point Stanford range scan (most of it in the 200k-row
``range_grid`` element nobody needs), and it warns on that element's empty
rows. This reader parses the header itself, turns the vertex rows into an
array in one call, reads faces, and skips every other element.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import InputError

_TYPES = {
    "char": np.int8, "int8": np.int8, "uchar": np.uint8, "uint8": np.uint8,
    "short": np.int16, "int16": np.int16, "ushort": np.uint16, "uint16": np.uint16,
    "int": np.int32, "int32": np.int32, "uint": np.uint32, "uint32": np.uint32,
    "float": np.float32, "float32": np.float32, "double": np.float64, "float64": np.float64,
}


@dataclass
class _Element:
    name: str
    count: int
    scalars: list[tuple[str, type]] = field(default_factory=list)
    lists: list[str] = field(default_factory=list)
    #: Fewest bytes a binary row can take (a list costs at least its count field).
    min_row_bytes: int = 0


@dataclass(frozen=True)
class AsciiPly:
    """What an ASCII PLY holds.

    Attributes
    ----------
    vertex : dict of str to (n,) arrays
        Every scalar vertex property, in its declared type.
    faces : list of (k,) int arrays or None
        Polygons as vertex indices.
    elements : tuple of str
        Names of all elements, in file order.
    obj_info : tuple of str
    """

    vertex: dict[str, np.ndarray]
    faces: list[np.ndarray] | None
    elements: tuple[str, ...]
    obj_info: tuple[str, ...]


def is_ascii_ply(path: Path) -> bool:
    """True when ``path`` starts with a PLY header declaring ``format ascii``."""
    with open(path, "rb") as fh:
        head = fh.read(512)
    return head.startswith(b"ply") and b"format ascii" in head


def read_ascii_ply(path: Path) -> AsciiPly:
    """Parse an ASCII PLY file (raises :class:`InputError` naming the file)."""
    lines = path.read_text(errors="replace").splitlines()
    elements, obj_info, body_start = _header(lines, path)
    row = body_start
    vertex: dict[str, np.ndarray] = {}
    faces: list[np.ndarray] | None = None
    for element in elements:
        rows = lines[row:row + element.count]
        if len(rows) < element.count:
            raise InputError(f"PLY {element.name} element is cut short "
                             f"({len(rows)} of {element.count} rows)", path)
        if element.name == "vertex":
            vertex = _scalar_rows(rows, element, path)
        elif element.name == "face" and element.lists:
            faces = _face_rows(rows, path)
        row += element.count
    return AsciiPly(vertex=vertex, faces=faces, elements=tuple(e.name for e in elements),
                    obj_info=tuple(obj_info))


def _header(lines: list[str], path: Path) -> tuple[list[_Element], list[str], int]:
    elements: list[_Element] = []
    obj_info: list[str] = []
    for i, line in enumerate(lines):
        words = line.split()
        if not words:
            continue
        key = words[0]
        if key == "end_header":
            return elements, obj_info, i + 1
        if key == "obj_info":
            obj_info.append(" ".join(words[1:]))
        elif key == "element" and len(words) == 3:
            try:
                count = int(words[2])
            except ValueError:
                raise InputError(f"bad PLY header line {i + 1}: {line[:60]!r}", path) from None
            if count < 0:
                raise InputError(f"PLY header declares a negative count for element {words[1]!r} "
                                 f"({count})", path)
            elements.append(_Element(words[1], count))
        elif key == "property" and elements:
            if words[1] == "list" and len(words) == 5 and words[2] in _TYPES:
                elements[-1].lists.append(words[4])
                elements[-1].min_row_bytes += np.dtype(_TYPES[words[2]]).itemsize
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1].scalars.append((words[2], _TYPES[words[1]]))
                elements[-1].min_row_bytes += np.dtype(_TYPES[words[1]]).itemsize
            else:
                raise InputError(f"bad PLY header line {i + 1}: {line[:60]!r}", path)
    raise InputError("PLY header has no end_header line", path)


def check_binary_ply_header(path: Path) -> None:
    """Refuse a binary PLY whose header declares negative counts or more rows than the file holds.

    plyfile would try to allocate what the header declares; the smallest
    size each row can take (its scalars, a list's count field) bounds the
    body from below.
    """
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    end = head.find(b"end_header")
    if end < 0:
        raise InputError("PLY header has no end_header line", path)
    body_start = head.find(b"\n", end) + 1
    lines = head[:end + len(b"end_header")].decode("ascii", errors="replace").splitlines()
    elements, _, _ = _header(lines, path)
    body = path.stat().st_size - body_start
    needed = sum(e.count * e.min_row_bytes for e in elements)
    if needed > body:
        declared = ", ".join(f"{e.count} {e.name}" for e in elements)
        raise InputError(f"binary PLY cut short: its header declares {declared} rows, at least "
                         f"{needed} bytes, the file holds {body}", path)


def _scalar_rows(rows: list[str], element: _Element, path: Path) -> dict[str, np.ndarray]:
    if element.lists:
        raise InputError("PLY vertex element has list properties (not supported in ASCII)", path)
    width = len(element.scalars)
    if width == 0:
        raise InputError("PLY vertex element declares no properties", path)
    try:
        flat = np.array(" ".join(rows).split(), dtype=np.float64)
    except ValueError:
        raise InputError("PLY vertex rows are not all numbers", path) from None
    if width == 0 or flat.size != width * element.count:
        raise InputError(f"PLY vertex rows do not have {width} values each", path)
    table = flat.reshape(element.count, width)
    return {name: table[:, j].astype(dtype) for j, (name, dtype) in enumerate(element.scalars)}


def _face_rows(rows: list[str], path: Path) -> list[np.ndarray]:
    if not rows:
        return []
    # Fast path: every row a polygon of the same size and nothing else.
    first = rows[0].split()
    try:
        tokens = np.array(" ".join(rows).split(), dtype=np.int64)
    except ValueError:
        raise InputError("PLY face rows are not all integers", path) from None
    if first and tokens.size == len(rows) * len(first):
        table = tokens.reshape(len(rows), len(first))
        if (table[:, 0] == len(first) - 1).all():
            return list(table[:, 1:])
    polygons: list[np.ndarray] = []
    for lineno, row in enumerate(rows, start=1):
        try:
            values = [int(v) for v in row.split()]
        except ValueError:
            raise InputError(f"PLY face row {lineno} is not integers", path) from None
        if not values or len(values) < values[0] + 1:
            raise InputError(f"PLY face row {lineno} is cut short", path)
        polygons.append(np.asarray(values[1:values[0] + 1], dtype=np.int64))
    return polygons
