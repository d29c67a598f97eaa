"""Point clouds' shared measures: neighbours, normals, noise, sampling, lines of sight.

``kdtree``    nearest-neighbour queries on Open3D's kd-tree.
``normals``   surface normals, oriented consistently.
``noise``     the scanner's noise from the data, and the level of detection it implies.
``sampling``  a model turned into points (the paper's step 1); clouds measured.
``freespace`` the space a scanner's lines of sight prove empty.

Used by every later stage (registration, changes, reflect). May import: numpy,
Open3D, trimesh, :mod:`core.types`, :mod:`core.errors`, :mod:`core.io`.
"""
