"""Mesh models: made closed and manifold, reconstructed from a scan, their provenance.

``repair``      a user's triangle soup turned into a closed, oriented, manifold volume.
``reconstruct`` a watertight model from one turntable scan (version 1 without a model).
``provenance``  which surface of a model was measured, how well, and which was inferred.

May import: numpy, trimesh, manifold3d, Open3D, :mod:`core.points`,
:mod:`core.types`, :mod:`core.errors`.
"""
