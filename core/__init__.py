"""Geometry core: pure functions on arrays, meshes and B-reps.

Nothing in this package touches a device, a database or a thread. Inputs are
``(n, 3)`` float64 arrays, :class:`trimesh.Trimesh` meshes or the frozen
dataclasses in :mod:`core.types`; results are frozen dataclasses.
"""
