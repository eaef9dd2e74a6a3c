"""Synthesized HOI references of the set ``scripted-v1``: robot top grasps designed from the object geometry.

For every object, five grasp-and-lift references generated from the object's geometry and
a seed: reach towards the object, pre-shape the open hand above it, descend, close onto the surface
with the thumb opposing the index, middle and ring fingers, lift 0.30 m and hold. Keyframes are joined
by minimum-jerk profiles (Flash & Hogan 1985), the usual model of human reaching. The hand comes
palm down with the fingers along +y (the top grasp of `unidex_bench.references.scripted_grasp`); the
robot targets are turned into a human wrist and fingertips by inverting the retargeting, so the file
has exactly the fields, frames and rate of a DexYCB-derived reference and retargets back to the
same robot targets.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from unidex_bench.objects.specs import ObjectSpec, get_spec
from unidex_bench.references.reference import HOIReference
from unidex_bench.references.retarget import RetargetConfig, quat_wxyz, robot_to_human
from unidex_bench.references.scripted_grasp import GRASP_CENTRE_IN_WRIST, TOP_GRASP_ROTATION, grasp_tips

REFERENCES_PER_OBJECT = 5
NOMINAL_OBJECT_POS = (-0.08, 0.0, 0.0)  # the task's nominal placement; alignment moves it per episode
SYNTH_VERSION = 1


@dataclass(frozen=True)
class GraspSite:
    """Where the hand closes, in the object frame: centre (x, y), height z, and the half-width across
    the grasp axis (world y at zero yaw)."""

    x: float
    y: float
    z: float
    half_width: float
    yaw: float = 0.0  # rad: the hand turned about the vertical (0 = fingers along +y, -pi/2 = along +x)


def default_site(spec: ObjectSpec) -> GraspSite:
    """Across the object's y side, at mid-height, but high enough on tall objects that the palm, 9.5 cm
    above the grasp, clears the top. (Turning the hand to grasp across x would put the wrist between
    the object and the robot, palm down and fingers pointing away: out of the Panda's reach.)"""
    h = spec.size[2]
    z = float(np.clip(max(0.5 * h, h - 0.08), 0.03, h - 0.01))
    return GraspSite(0.0, 0.0, z, spec.size[1] / 2)


# Objects whose bounding box is not where a hand closes.
GRASP_SITES = {
    "006_mustard_bottle": GraspSite(0.0, 0.0, 0.07, 0.030),  # the body, below the shoulder
    "021_bleach_cleanser": GraspSite(-0.0115, 0.0, 0.17, 0.036),  # the top of the body, below the shoulder
    # across the grip near the mass centre, the hand turned 60 deg (replayed on seeds 0-9: 8/10 lifted
    # and held; at 90 deg the grasp is out of the Panda's reach, across y or on the barrel none held)
    "035_power_drill": GraspSite(-0.01, 0.0, 0.03, 0.026, yaw=-np.pi / 3),
    "plastic_wine_cup": GraspSite(0.0, 0.0, 0.13, 0.034),  # the bowl
}


def grasp_site(spec: ObjectSpec) -> GraspSite:
    return GRASP_SITES.get(spec.object_id, default_site(spec))


def _min_jerk(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n + 1)[1:]
    w = 10 * s**3 - 15 * s**4 + 6 * s**5
    return a[None] + (b - a)[None] * w.reshape(-1, *([1] * a.ndim))


def _seed(object_id: str, index: int, seed: int) -> int:
    return int.from_bytes(hashlib.sha256(f"{object_id}/{index}/{seed}/{SYNTH_VERSION}".encode()).digest()[:8], "little")


def synthesize_reference(object_id: str, index: int = 0, seed: int = 0, cfg: RetargetConfig = RetargetConfig(),
                         num_steps: int = 200) -> HOIReference:
    spec = get_spec(object_id)
    rng = np.random.default_rng(_seed(object_id, index, seed))
    site = grasp_site(spec)
    obj = np.array(NOMINAL_OBJECT_POS)
    h = spec.size[2]
    z = float(np.clip(site.z + rng.uniform(-0.1, 0.1) * h * 0.2, 0.03, h - 0.01))
    centre = obj + [site.x, site.y, z]
    squeeze = rng.uniform(0.015, 0.025)
    spread = min(0.03, 0.7 * site.half_width) * rng.uniform(0.8, 1.0)
    lift = rng.uniform(0.28, 0.32)
    clearance = max(0.15, h - z + 0.05)  # pre-shape height above the grasp: clear the object's top
    c, s_ = np.cos(site.yaw), np.sin(site.yaw)
    Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    dx, _, dz = GRASP_CENTRE_IN_WRIST
    wrist_grasp = centre + Rz @ [0.0, -dz, dx]

    # keyframes: (wrist position, tip positions (4, 3) world), and the steps to reach each
    up = np.array([0.0, 0.0, clearance])
    open_tips = grasp_tips(centre, site.half_width + 0.04, spread, Rz)
    closed = grasp_tips(centre, site.half_width - squeeze, spread, Rz)
    lifted = np.array([0.0, 0.0, lift])
    back = Rz @ [0.0, -0.08, 0.08]  # the reach starts behind and above the pre-shape
    start_wrist = wrist_grasp + up + back
    durations = (rng.integers(22, 30), rng.integers(30, 38), rng.integers(18, 24), rng.integers(36, 44))
    frames = [(start_wrist, open_tips + up + back, 1),
              (wrist_grasp + up, open_tips + up, durations[0]),
              (wrist_grasp, open_tips, durations[1]),
              (wrist_grasp, closed, durations[2]),
              (wrist_grasp + lifted, closed + lifted, durations[3])]
    wrist, tips = [frames[0][0][None]], [frames[0][1][None]]
    for (w0, t0, _), (w1, t1, n) in zip(frames[:-1], frames[1:]):
        wrist.append(_min_jerk(w0, w1, int(n)))
        tips.append(_min_jerk(t0, t1, int(n)))
    wrist, tips = np.concatenate(wrist), np.concatenate(tips)
    hold = num_steps - len(wrist)
    wrist = np.concatenate([wrist, np.repeat(wrist[-1:], hold, 0)])
    tips = np.concatenate([tips, np.repeat(tips[-1:], hold, 0)])
    T = len(wrist)

    # the object rests until the hand has closed, then rises with the wrist
    lift_start = 1 + sum(int(d) for d in durations[:3])
    obj_pos = np.repeat(obj[None], T, 0)
    obj_pos[lift_start:] += wrist[lift_start:] - wrist[lift_start - 1]
    object_pose = np.concatenate([obj_pos, np.tile([1.0, 0, 0, 0], (T, 1))], -1)

    R = np.repeat((Rz @ TOP_GRASP_ROTATION.numpy().astype(np.float64))[None], T, 0)
    tips_rel = np.einsum("tji,tkj->tki", R, tips - wrist[:, None])
    human_pos, human_rot, human_tips = robot_to_human(wrist, R, tips_rel, cfg)
    ref = HOIReference(
        object_id=object_id, source="synthesized",
        human_wrist=np.concatenate([human_pos, quat_wxyz(human_rot)], -1), human_tips=human_tips,
        object_pose=object_pose, robot_wrist_pos=wrist, robot_wrist_quat=quat_wxyz(R), robot_tips_rel=tips_rel,
        provenance=dict(generator="unidex_bench.references.synthesize", version=SYNTH_VERSION, index=index,
                        seed=seed, grasp_site=site.__dict__, retarget=cfg.__dict__,
                        phase_starts=dict(zip(("reach", "descend", "close", "lift", "hold"),
                                              np.cumsum([1, *[int(d) for d in durations]]).tolist()))),
    )
    ref.validate()
    return ref


def generator_parameters(version: int = SYNTH_VERSION) -> dict:
    """What a set's card records of how the references are drawn (the remaining ranges are constants of
    `synthesize_reference`)."""
    from dataclasses import asdict

    from unidex_bench.objects.specs import OBJECTS

    return dict(grasp_sites={o: asdict(grasp_site(get_spec(o))) for o in OBJECTS}, retarget=asdict(RetargetConfig()))


def default_references(object_id: str, seed: int = 0) -> list[HOIReference]:
    return [synthesize_reference(object_id, i, seed) for i in range(REFERENCES_PER_OBJECT)]
