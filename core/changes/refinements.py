"""Regions that stay within the old surface's uncertainty: refinements, not changes.

Against a model that says how well each of its faces was measured
(:mod:`core.mesh.provenance`), a region whose points mostly differ from the
old surface by no more than that uncertainty plus their level of detection
proved a guess wrong (a reconstruction's closed underside, a face seen only
at a grazing angle): it is carried into the model and reported apart.

New surface standing where an earlier scan saw empty space is no
refinement, whatever the guess (:mod:`core.changes.witness`): change
detection regroups it out of an added refinement after this split.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from core.changes.regions import Region


def split_refinements(labels: np.ndarray, regions: tuple[Region, ...], within: np.ndarray,
                      ) -> tuple[np.ndarray, tuple[Region, ...], np.ndarray, tuple[Region, ...]]:
    """Regions whose points mostly stay within the old surface's uncertainty become refinements.

    Parameters
    ----------
    labels : (n,) int
        Region id per scan point, -1 for none.
    regions : tuple of Region
    within : (n,) bool
        Each scan point's distance is within the uncertainty of its closest
        model face plus its level of detection (always for inferred faces).

    Returns
    -------
    labels : (n,) int64
        The remaining regions, renumbered from 0.
    regions : tuple of Region
    refinement : (n,) int64
        Refinement id per point, -1 for none.
    refinements : tuple of Region
    """
    labels = np.asarray(labels)
    new_labels = np.full(len(labels), -1, dtype=np.int64)
    refinement = np.full(len(labels), -1, dtype=np.int64)
    kept: list[Region] = []
    refined: list[Region] = []
    for region in regions:
        mask = labels == region.id
        # The majority decides: a carve's rim on measured surface does not
        # make a refinement a change, nor the reverse.
        to, out = (refinement, refined) if within[mask].mean() > 0.5 else (new_labels, kept)
        to[mask] = len(out)
        out.append(dataclasses.replace(region, id=len(out)))
    return new_labels, tuple(kept), refinement, tuple(refined)
