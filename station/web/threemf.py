"""3MF (the 3D Manufacturing Format) from a triangle mesh, with the standard library only.

Slicers (PrusaSlicer, Cura, Bambu Studio) open 3MF with its units, unlike
STL. A 3MF is a ZIP holding a content-types part, a relationship to the
model part, and the model's XML (vertices and triangles). trimesh can write
it too, but needs lxml, which the station does not otherwise depend on.
"""

from __future__ import annotations

import io
import zipfile
from xml.sax.saxutils import quoteattr

import numpy as np

MODEL_NS = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
_CONTENT_TYPES = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<Types xmlns="http://schemas.openxmlformats.org/package/2006/content-types">'
    '<Default Extension="rels" ContentType="application/vnd.openxmlformats-package.relationships+xml"/>'
    '<Default Extension="model" ContentType="application/vnd.ms-package.3dmanufacturing-3dmodel+xml"/>'
    "</Types>")
_RELS = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
    '<Relationship Target="/3D/3dmodel.model" Id="rel0" '
    'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/></Relationships>')
UNITS = {"mm": "millimeter", "cm": "centimeter", "m": "meter", "in": "inch", "um": "micron", "ft": "foot"}


def mesh_to_3mf(vertices: np.ndarray, faces: np.ndarray, *, units: str = "mm", name: str = "model") -> bytes:
    """The bytes of a 3MF file holding one mesh object.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int
        Counter-clockwise seen from outside, as 3MF requires (trimesh's convention).
    units : str
        Scan units (``mm``, ``m``...); unknown units are written as millimetres.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"need (v, 3) vertices and (f, 3) faces, got {vertices.shape} and {faces.shape}")
    vertex_xml = "".join(f'<vertex x="{x:.9g}" y="{y:.9g}" z="{z:.9g}"/>' for x, y, z in vertices.tolist())
    triangle_xml = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in faces.tolist())
    model = (f'<?xml version="1.0" encoding="UTF-8"?>\n<model unit="{UNITS.get(units, "millimeter")}" '
             f'xml:lang="en-US" xmlns="{MODEL_NS}"><resources>'
             f'<object id="1" type="model" name={quoteattr(name)}><mesh><vertices>{vertex_xml}</vertices>'
             f"<triangles>{triangle_xml}</triangles></mesh></object></resources>"
             '<build><item objectid="1"/></build></model>')
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("[Content_Types].xml", _CONTENT_TYPES)
        archive.writestr("_rels/.rels", _RELS)
        archive.writestr("3D/3dmodel.model", model)
    return buffer.getvalue()


def read_3mf_mesh(data: bytes) -> tuple[np.ndarray, np.ndarray, str]:
    """Vertices ``(v, 3)``, faces ``(f, 3)`` and unit of the first object of a 3MF (for checks)."""
    import xml.etree.ElementTree as ET

    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        root = ET.fromstring(archive.read("3D/3dmodel.model"))
    ns = {"m": MODEL_NS}
    mesh = root.find("m:resources/m:object/m:mesh", ns)
    if mesh is None:
        raise ValueError("3MF has no mesh object")
    vertices = np.array([[float(v.get(k, "nan")) for k in "xyz"] for v in mesh.iterfind("m:vertices/m:vertex", ns)])
    faces = np.array([[int(t.get(k, "-1")) for k in ("v1", "v2", "v3")]
                      for t in mesh.iterfind("m:triangles/m:triangle", ns)], dtype=np.int64)
    return vertices.reshape(-1, 3), faces.reshape(-1, 3), root.get("unit", "millimeter")
