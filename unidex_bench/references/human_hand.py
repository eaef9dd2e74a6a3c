"""A human right hand as DexYCB annotates it: the 21 keypoints of MANO's joint order, posed by placing
the wrist and the four fingertip keypoints, with the finger joints in between solved per finger.

Keypoints: 0 wrist; thumb 1-4 (CMC, MCP, IP, tip); index 5-8, middle 9-12, ring 13-16, little 17-20
(MCP, PIP, DIP, tip). The hand frame is the one `retarget.human_wrist_frame` recovers from keypoints
0/5/9: x from the wrist to the middle MCP, y the palm normal (out of the palm), z = x cross y, which on
a right hand points to the thumb's side.

Sizes are those of an average adult hand (hand length, wrist crease to middle tip, 18.7 cm; phalanx
lengths in the proportions Buryanov & Kotiuk 2010 measured) scaled per subject. MANO's tip keypoints
are mesh vertices at the very end of each finger, so in a grasp the keypoint lies beyond the pad that
touches: `PAD_TO_TIP_KEYPOINT` (along the distal phalanx, and outwards from the surface by half the
finger's thickness). Written here because no library poses a MANO skeleton without its model files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FINGERS = ("thumb", "index", "middle", "ring", "little")
FIRST_KEYPOINT = dict(thumb=1, index=5, middle=9, ring=13, little=17)
# Joint bases in the hand frame (m): the thumb's CMC, the fingers' MCPs. Middle MCP on the x axis by
# the frame's definition.
BASES = dict(thumb=(0.024, 0.014, 0.022), index=(0.088, 0.0, 0.024), middle=(0.093, 0.0, 0.0),
             ring=(0.086, 0.0, -0.019), little=(0.077, 0.0, -0.036))
# Segment lengths (m): thumb metacarpal, proximal, distal; fingers proximal, middle, distal (to the tip keypoint).
SEGMENTS = dict(thumb=(0.042, 0.032, 0.027), index=(0.040, 0.023, 0.021), middle=(0.045, 0.027, 0.022),
                ring=(0.042, 0.026, 0.021), little=(0.033, 0.019, 0.019))
# From the centre of the pad in contact to the tip keypoint: along the distal phalanx, and out of the
# touched surface by half the finger's thickness (~14 mm at the distal phalanx).
PAD_TO_TIP_KEYPOINT = (0.008, 0.007)  # (distal, outward) in m, for scale 1
# A gripping pad is compressed by a few mm (soft tissue under a grip force of a few N); MANO's mesh is
# rigid, so a fit to a gripping hand puts the pad that far inside the object's surface.
PAD_COMPRESSION = 0.005  # m
DIP_COUPLING = 2.0 / 3.0  # the DIP joint flexes 2/3 as much as the PIP (the usual tendon coupling)
MAX_REACH = 0.97  # of the straight finger's length: a fully straight finger does not press
MCP_FLEXION = (-0.35, 1.75)  # rad: MCP hyperextension to full flexion


@dataclass(frozen=True)
class HandShape:
    """One subject's hand: the average hand scaled by ``scale`` (DexYCB's ten subjects span roughly
    0.9-1.08 of the average hand length)."""

    scale: float = 1.0

    def base(self, finger: str) -> np.ndarray:
        return self.scale * np.asarray(BASES[finger])

    def segments(self, finger: str) -> np.ndarray:
        return self.scale * np.asarray(SEGMENTS[finger])

    def length(self, finger: str) -> float:
        return float(self.segments(finger).sum())

    def pad_to_tip(self) -> tuple[float, float]:
        return self.scale * PAD_TO_TIP_KEYPOINT[0], self.scale * PAD_TO_TIP_KEYPOINT[1]


def _planar_chain(segments: np.ndarray, pip) -> np.ndarray:
    """(..., 4, 2) joint positions of a finger with MCP flexion 0 and PIP flexion ``pip`` (...,), DIP
    coupled, in its flexion plane: x along the unflexed finger, y towards the palm side."""
    pip = np.asarray(pip, dtype=np.float64)[..., None]
    angles = np.concatenate([np.zeros_like(pip), pip, (1 + DIP_COUPLING) * pip], -1)
    steps = segments * np.stack([np.cos(angles), np.sin(angles)], -1).swapaxes(-1, -2)
    return np.concatenate([np.zeros((*pip.shape[:-1], 1, 2)), np.cumsum(steps.swapaxes(-1, -2), -2)], -2)


PIP_GRID = np.linspace(0.0, 1.9, 2001)  # the tip's distance from the base falls monotonically over it


def solve_finger(shape: HandShape, finger: str, tip_in_hand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (..., 4, 3) (base to tip) of ``finger`` reaching ``tip_in_hand`` (..., 3) (hand frame),
    and whether a human finger can (...,): within reach, not folded tighter than full flexion, MCP in
    its range. The finger flexes in the plane through its base, the tip and the palm normal."""
    base, segs = shape.base(finger), shape.segments(finger)
    tip = np.asarray(tip_in_hand, dtype=np.float64)
    v = tip - base
    along = v.copy()
    along[..., 1] = 0.0
    norm = np.linalg.norm(along, axis=-1, keepdims=True)
    along = np.where(norm > 1e-6, along / np.maximum(norm, 1e-9), [1.0, 0.0, 0.0])
    target = np.stack([np.einsum("...i,...i->...", v, along), v[..., 1]], -1)
    dist = np.linalg.norm(target, axis=-1)
    reach = np.linalg.norm(_planar_chain(segs, PIP_GRID)[:, -1], axis=-1)  # decreasing in the PIP angle
    feasible = (dist <= MAX_REACH * segs.sum()) & (dist >= reach[-1])
    pip = np.interp(dist, reach[::-1], PIP_GRID[::-1])
    chain = _planar_chain(segs, pip)
    mcp = np.arctan2(target[..., 1], target[..., 0]) - np.arctan2(chain[..., -1, 1], chain[..., -1, 0])
    feasible &= (MCP_FLEXION[0] <= mcp) & (mcp <= MCP_FLEXION[1])
    c, s = np.cos(mcp)[..., None], np.sin(mcp)[..., None]
    x = c * chain[..., 0] - s * chain[..., 1]
    y = s * chain[..., 0] + c * chain[..., 1]
    points = base + x[..., None] * along[..., None, :] + y[..., None] * np.array([0.0, 1.0, 0.0])
    points[..., -1, :] = np.where(feasible[..., None], tip, points[..., -1, :])  # exact where reachable
    return points, feasible


def pose_hand(shape: HandShape, tips_in_hand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (..., 21, 3) in the hand frame for thumb, index, middle and ring tip keypoints
    (..., 4, 3); the little finger curls with the ring finger. Also whether every finger can reach."""
    tips = np.asarray(tips_in_hand, dtype=np.float64)
    kp = np.zeros((*tips.shape[:-2], 21, 3))
    feasible = np.ones(tips.shape[:-2], dtype=bool)
    for i, finger in enumerate(FINGERS[:4]):
        points, ok = solve_finger(shape, finger, tips[..., i, :])
        kp[..., FIRST_KEYPOINT[finger]:FIRST_KEYPOINT[finger] + 4, :] = points
        feasible &= ok
    ring_tip = kp[..., 16, :] - shape.base("ring")
    little_tip = shape.base("little") + ring_tip * (shape.length("little") / shape.length("ring"))
    kp[..., 17:21, :], _ = solve_finger(shape, "little", little_tip)
    return kp, feasible


def open_hand(shape: HandShape, aperture: float = 0.3) -> np.ndarray:
    """(4, 3) thumb, index, middle and ring tip keypoints of a relaxed open hand (hand frame): fingers
    a little flexed (``aperture`` rad at the PIP), the thumb abducted from the palm."""
    tips = []
    for finger in FINGERS[:4]:
        chain = _planar_chain(shape.segments(finger), aperture)
        direction = np.array([1.0, 0.0, 0.0]) if finger != "thumb" else np.array([0.6, 0.35, 0.72])
        direction /= np.linalg.norm(direction)
        tip = shape.base(finger) + chain[-1, 0] * direction + chain[-1, 1] * np.array([0.0, 1.0, 0.0])
        tips.append(tip)
    return np.stack(tips)
