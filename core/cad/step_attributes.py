"""What a STEP file says about its part besides the geometry, kept across an update.

A CAD tool shows the product name (``PLATE_WITH_HOLE_REV_A``), and users
choose the length unit, the colour and the layers: the updated STEP the
station writes carries them over from the model it read. OpenCascade's XCAF
document holds them on both sides (``STEPCAFControl_Reader``/``_Writer``);
faces change under a face offset, so a colour is kept for the whole part.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

logger = logging.getLogger(__name__)

#: File length units as OpenCascade reports them, to its ``write.step.unit`` names.
WRITE_UNIT = {"millimetre": "MM", "millimeter": "MM", "mm": "MM", "centimetre": "CM",
              "centimeter": "CM", "metre": "M", "meter": "M", "m": "M", "inch": "INCH",
              "foot": "FT", "micrometre": "UM", "micrometer": "UM", "kilometre": "KM",
              "kilometer": "KM", "mil": "MIL", "mile": "MI"}


@dataclass(frozen=True)
class StepAttributes:
    """The product name, unit, colour and layers of a STEP part.

    Attributes
    ----------
    product_name : str or None
        The top product's name, as CAD tools list it.
    length_unit : str
        OpenCascade's ``write.step.unit`` for the file's length unit ("MM", "INCH", ...).
    colour_rgb : (3,) float or None
        The part's colour (0..1, linear RGB as OpenCascade holds it), when it has one.
    layers : tuple of str
        Layers the part is on.
    """

    product_name: str | None = None
    length_unit: str = "MM"
    colour_rgb: tuple[float, float, float] | None = None
    layers: tuple[str, ...] = ()


def new_document() -> Any:
    """An empty XCAF document."""
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDocStd import TDocStd_Document
    from OCP.XCAFApp import XCAFApp_Application

    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    XCAFApp_Application.GetApplication_s().InitDocument(doc)
    return doc


def caf_reader() -> Any:
    """A STEP reader that keeps names, colours and layers."""
    from OCP.STEPCAFControl import STEPCAFControl_Reader

    reader = STEPCAFControl_Reader()
    reader.SetNameMode(True)
    reader.SetColorMode(True)
    reader.SetLayerMode(True)
    return reader


def document_shape(doc: Any) -> Any:
    """The document's top-level shapes as one shape (a compound when there are several), or None."""
    from OCP.BRep import BRep_Builder
    from OCP.collections import Sequence_TDF_Label
    from OCP.TopoDS import TopoDS_Compound
    from OCP.XCAFDoc import XCAFDoc_DocumentTool

    labels = Sequence_TDF_Label()
    XCAFDoc_DocumentTool.ShapeTool_s(doc.Main()).GetFreeShapes(labels)
    shapes = [XCAFDoc_DocumentTool.ShapeTool_s(doc.Main()).GetShape_s(labels.Value(i))
              for i in range(1, labels.Length() + 1)]
    shapes = [s for s in shapes if not s.IsNull()]
    if len(shapes) <= 1:
        return shapes[0] if shapes else None
    compound, builder = TopoDS_Compound(), BRep_Builder()
    builder.MakeCompound(compound)
    for shape in shapes:
        builder.Add(compound, shape)
    return compound


def read_attributes(doc: Any, file_units: str) -> StepAttributes:
    """The attributes of the first top-level part of a document a CAF reader filled."""
    from OCP.collections import Sequence_TDF_Label
    from OCP.TDataStd import TDataStd_Name
    from OCP.XCAFDoc import XCAFDoc_DocumentTool

    unit = WRITE_UNIT.get(file_units.split(",")[0], "MM")
    shapes = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    labels = Sequence_TDF_Label()
    shapes.GetFreeShapes(labels)
    if labels.Length() == 0:
        return StepAttributes(length_unit=unit)
    label = labels.Value(1)
    name_attr = TDataStd_Name()
    name = name_attr.Get().ToExtString() if label.FindAttribute(TDataStd_Name.GetID_s(), name_attr) else None
    layers = XCAFDoc_DocumentTool.LayerTool_s(doc.Main()).GetLayers(label)
    return StepAttributes(product_name=name or None, length_unit=unit,
                          colour_rgb=_colour(doc, shapes.GetShape_s(label)),
                          layers=tuple(layers.Value(i).ToExtString() for i in range(1, layers.Length() + 1)))


def document_for(shape: Any, attributes: StepAttributes) -> Any:
    """An XCAF document holding ``shape`` with ``attributes``."""
    from OCP.Quantity import Quantity_Color, Quantity_TOC_RGB
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDataStd import TDataStd_Name
    from OCP.XCAFDoc import XCAFDoc_ColorType, XCAFDoc_DocumentTool

    doc = new_document()
    label = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main()).AddShape(shape, False)
    if attributes.product_name:
        TDataStd_Name.Set_s(label, TCollection_ExtendedString(attributes.product_name))
    if attributes.colour_rgb is not None:
        colour = Quantity_Color(*attributes.colour_rgb, Quantity_TOC_RGB)
        XCAFDoc_DocumentTool.ColorTool_s(doc.Main()).SetColor(label, colour, XCAFDoc_ColorType.XCAFDoc_ColorGen)
    layers = XCAFDoc_DocumentTool.LayerTool_s(doc.Main())
    for layer in attributes.layers:
        layers.SetLayer(label, TCollection_ExtendedString(layer))
    return doc


def caf_writer() -> Any:
    """A STEP writer that writes names, colours and layers."""
    from OCP.STEPCAFControl import STEPCAFControl_Writer

    writer = STEPCAFControl_Writer()
    writer.SetNameMode(True)
    writer.SetColorMode(True)
    writer.SetLayerMode(True)
    return writer


def _colour(doc: Any, shape: Any) -> tuple[float, float, float] | None:
    """The part's own colour, else the colour every face of it shares."""
    from OCP.Quantity import Quantity_Color
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.XCAFDoc import XCAFDoc_ColorType, XCAFDoc_DocumentTool

    tool = XCAFDoc_DocumentTool.ColorTool_s(doc.Main())
    kinds = (XCAFDoc_ColorType.XCAFDoc_ColorGen, XCAFDoc_ColorType.XCAFDoc_ColorSurf)
    colour = Quantity_Color()
    for kind in kinds:
        if tool.GetColor(shape, kind, colour):
            return (colour.Red(), colour.Green(), colour.Blue())
    faces = set()
    explorer = TopExp_Explorer(shape, TopAbs_FACE)
    while explorer.More():
        for kind in kinds:
            if tool.GetColor(explorer.Current(), kind, colour):
                faces.add((round(colour.Red(), 6), round(colour.Green(), 6), round(colour.Blue(), 6)))
                break
        explorer.Next()
    if len(faces) == 1:
        return next(iter(faces))
    if len(faces) > 1:
        logger.info("the part's faces have %d colours; the updated STEP keeps none", len(faces))
    return None
