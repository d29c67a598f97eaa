"""Aligning a scan onto a scan or a model from any pose (the paper's steps 2-3).

``align``      :func:`core.registration.align.register`, the whole stage.
``inputs``     usable points and the scales every distance derives from.
``checks``     acceptance checks on the clouds (surfaces, not scatter).
``candidates`` initial poses: PCA frames with flips, FPFH + RANSAC.
``search``     candidates refined level by level and scored; distinct poses kept.
``icp``        robust point-to-plane ICP, coarse to fine, and the pose scores.
``pairs``      correspondences whose outward normals agree (never the other face of a wall).
``evidence``   lines of sight that rule out near-symmetric poses (a block kept upside down).
``polish``     the last step: full-resolution ICP on the mutual overlap.
``spin``       a turned part's angle about its axis, decided by its features.
``result``     :class:`~core.registration.result.Registration`, the pose and its trust.

May import: :mod:`core.points`, :mod:`core.types`, :mod:`core.errors`. Nothing
downstream (changes, reflect) is imported from here.
"""
