"""The capture stage's geometry: a laser-line turntable scanner's calibration and rays.

``calibration``   camera intrinsics, laser planes and the turntable axis, as plain data.
``triangulation`` stripe peaks, camera rays, laser-plane intersection, table rotation.

May import: numpy, OpenCV, :mod:`core.types`, :mod:`core.errors`. The drivers
(:mod:`drivers.digitizer`, :mod:`drivers.ciclop`) turn frames into points with it.
"""
