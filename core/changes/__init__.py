"""What changed between a reference (a scan or a model) and a new scan.

``detect``        :func:`core.changes.detect.detect_changes`, the whole stage, in named steps.
``result``        :class:`~core.changes.result.ChangeResult`, what it found (``changes.json``).
``normals``       outward normals at the noise's scale, as the comparison needs them.
``refine``        the pose refined on the stable part of the scan.
``mesh_distance`` signed distances from scan points to the model's triangles.
``measure``       one pass of the comparison at a pose (model or scan reference).
``m3c2``          normal-directed comparison with a reference scan (after M3C2).
``cylinders``     its kernel: members of a normal's cylinder, robust medians, edge test.
``evidence``      lines of sight between two scans: removed, added, or no data.
``sightlines``    its kernel: the cells a line from a point to its sensor passes.
``table``         the table a scan's part stood on: what stands below it, the face on it.
``rim``           a change's outline grown at a finer scale than its inside.
``regions``       changed points grouped into regions and measured.
``refinements``   regions within the model's uncertainty: refinements, not changes.
``grid``          a region's volume on a grid of feet and heights.
``bridge``        regions joined across small gaps.
``labels``        the per-point properties of ``scan_labels.ply``.
``report``        a change detection's output directory.
``render``        the deviation map and histogram, rendered headless.
``canvas``        its drawing: text, boxes, the colour map, one PNG encode (Pillow).

May import: :mod:`core.points`, :mod:`core.mesh` (repair, provenance),
:mod:`core.io`, :mod:`core.types`, :mod:`core.errors`, and
:mod:`core.registration` only to align a scan that arrives without a pose
(and to type the registration a result carries).
"""
