"""Reflecting detected changes into a mesh model (the paper's step 5, printable).

``mesh``       :func:`core.reflect.mesh.reflect_mesh`, the whole stage.
``regions``    :func:`~core.reflect.regions.apply_regions`: labelled regions, one delta and boolean each.
``footprint``  one region's grid box, oriented patch and unscanned rim.
``delta``      the material one region removed or added, and the booleans.
``field``      the field a delta is the level set of, the old model as a field, gap fill.
``patch``      the scanned surface near one region, as a signed-distance field.
``placements`` several scans of one object, each in its own placement, as one scan.

May import: :mod:`core.changes` (each placement's change detection aligns its
scan), :mod:`core.mesh`, :mod:`core.points`, :mod:`core.types`, :mod:`core.errors`.
The B-rep counterpart is :mod:`core.cad.reflect`.
"""
