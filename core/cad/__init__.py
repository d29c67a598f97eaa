"""CAD (B-rep) models through OpenCascade (``cadquery-ocp``, imported as ``OCP``).

``step``     STEP in and out, the triangulation every other stage uses.
``faces``    face ids, types and parameters, exact point-to-face distances.
``sampling`` the paper's Algorithm 1: random (u, v), trimmed, area-weighted.
``offset``   moving faces (planes along the normal, radii of cylinders...).
``reflect``  the measured change carried into the B-rep as face offsets.
``parts``    small solids built in OCP for tests and benchmarks.

Face ids are 0-based positions in OCP's indexed face map of the shape
(:func:`core.cad.faces.face_list`); every module uses that one numbering.

May import: OCP, numpy, trimesh, :mod:`core.io`, :mod:`core.points`, :mod:`core.mesh`,
:mod:`core.changes` (the change detection a B-rep's offsets are measured from),
:mod:`core.types`, :mod:`core.errors`.
"""
