"""Mesh models: made closed and manifold, reconstructed from a scan, their provenance.

``repair``      a user's triangle soup turned into a closed, oriented, manifold volume.
``nonmanifold`` non-manifold edges and vertices split (a repair step).
``edges``       edge adjacency (half-edges), signed volume, face components.
``checks``      :class:`~core.mesh.checks.MeshChecks`, the one ``closed_volume`` rule.
``solid``       trimesh to manifold3d and back, vertex indices kept.
``stored``      a mesh as a single-precision file (STL, 3MF) holds it.
``shells``      closed shells: nesting, stray bubbles and specks, touching sheets.
``raycast``     Open3D ray-casting scenes over triangles, typed.
``reconstruct`` a watertight model from one turntable scan (version 1 without a model).
``provenance``  which surface of a model was measured, how well, and which was inferred.

May import: numpy, trimesh, manifold3d, Open3D, :mod:`core.points`,
:mod:`core.types`, :mod:`core.errors`.
"""
