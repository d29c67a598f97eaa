"""A version's regions and volumes: change detection's fields plus what the model boolean did."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from core.reflect.mesh import RegionAction


def with_model_change(regions: list[dict[str, Any]], actions: Sequence[RegionAction], *,
                       cad: bool = False) -> list[dict[str, Any]]:
    """Each region (changes.json fields) plus what the model boolean did with it.

    ``model_volume_change`` is the model's volume after minus before that
    region's boolean (negative for removed material): the volume the new
    version's model really lost or gained, beside change detection's own
    estimate in ``volume``. A STEP model is changed by face offsets, not per
    region: its regions say ``"action": "face offsets"`` (details in the
    version's ``summary.reflection``).
    """
    by_id = {int(a.id): a for a in actions}
    out = []
    for region in regions:
        action = by_id.get(int(region["id"]))
        if cad:
            out.append({**region, "model_volume_change": None, "action": "face offsets", "action_reason": ""})
            continue
        out.append({**region,
                    "model_volume_change": None if action is None else float(action.volume_change),
                    "action": "skipped" if action is None else action.action,
                    "action_reason": "" if action is None else action.reason})
    return out


def volumes(regions: list[dict[str, Any]]) -> dict[str, float]:
    """Model volume removed and added (from the booleans; detection's estimate where none ran)."""
    def amount(region: dict[str, Any]) -> float:
        change = region.get("model_volume_change")
        return abs(float(change)) if change else float(region.get("volume") or 0.0)

    removed = sum(amount(r) for r in regions if r.get("kind") == "removed")
    added = sum(amount(r) for r in regions if r.get("kind") == "added")
    return {"removed_volume": removed, "added_volume": added}
