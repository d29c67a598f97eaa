"""Files in and out: scans and models read, clouds written, nothing half-written.

``files``     reading scans (PLY, XYZ, PCD...) and models (STL, OBJ, 3MF...), writing PLY.
``checks``    what a file must be before it is read and hold after (one line per problem).
``ply_ascii`` a fast reader for ASCII PLY.
``atomic``    writing a file so that a reader never sees half of it.
``jsonable``  plain JSON values from numpy arrays, dataclasses and paths (every JSON written).

May import: numpy, trimesh, plyfile, Open3D, :mod:`core.types`, :mod:`core.errors`,
and :mod:`core.cad.step` when a STEP model is read. Every later stage reads and
writes through here.
"""
