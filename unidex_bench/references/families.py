"""Grasp families: from which side of the object a grasp closes.

A reference's family is the side its wrist closes on: the wrist's offset from the object at the start of
its ``close`` phase, in the reference's own coordinates (the object at its nominal place), ``+y`` / ``-y``
where the lateral offset is at least 3 cm, else ``+x`` / ``-x``. An episode follows its reference moved to
the placement (``align.align_to_placement``: a rotation about the vertical through the object and a
translation), and reference frame k is control step k, so a rollout's or a prediction's wrist at that
step, with the placement's rotation undone, is classified by the same rule. Most objects' references
close from two sides; a deterministic policy that cannot tell which one an episode follows may land
between them, which this makes countable.
"""

from __future__ import annotations

import numpy as np

from unidex_bench.references.align import yaw_of
from unidex_bench.references.reference import HOIReference

LATERAL_M = 0.03  # m: a wrist this far or further to the side closes from that side


def grasp_family(offset_xy) -> str:
    """The family of a wrist offset (x, y) from the object, in the reference's nominal frame."""
    dx, dy = float(offset_xy[0]), float(offset_xy[1])
    if abs(dy) >= LATERAL_M:
        return "+y" if dy > 0 else "-y"
    return "+x" if dx > 0 else "-x"


def close_step(ref: HOIReference) -> int:
    """The reference frame (= control step) at which its fingers start to close."""
    try:
        return int(ref.provenance["phase_starts"]["close"])
    except (KeyError, TypeError):
        raise ValueError(f"a {ref.source} reference of {ref.object_id} records no phase_starts['close'] in its "
                         "provenance; grasp families need a set whose references record their phases "
                         "(the synthesized sets do)") from None


def reference_family(ref: HOIReference) -> str:
    k = close_step(ref)
    return grasp_family(ref.robot_wrist_pos[k, :2] - ref.object_pose[k, :2])


def offset_in_reference_frame(ref: HOIReference, wrist_pos, object_pos, placement_quat) -> np.ndarray:
    """A wrist's (x, y) offset from the object in an episode whose object was placed at ``placement_quat``
    (w, x, y, z: its initial orientation), rotated back into ``ref``'s nominal frame."""
    dyaw = yaw_of(np.asarray(placement_quat, dtype=np.float64)) - yaw_of(ref.object_pose[0, 3:])
    c, s = np.cos(-dyaw), np.sin(-dyaw)
    d = np.asarray(wrist_pos, dtype=np.float64)[:2] - np.asarray(object_pos, dtype=np.float64)[:2]
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])


def set_families(pools: dict[str, list[HOIReference]]) -> dict[str, list[str]]:
    """object id -> the family of each of its references, by index."""
    return {object_id: [reference_family(r) for r in refs] for object_id, refs in pools.items()}
