"""Synthesized human references, versions 2 and 3 (the reference sets ``synthesized-v2`` and ``-v3``).

Each reference is made the way a DexYCB reference is: a human right hand (`human_hand`, 21 keypoints)
grasps and lifts the object, and the keypoints go through the retargeting a DexYCB sequence takes
(`retarget.human_wrist_frame` on keypoints 0/5/9, tips 4/8/12/16, `retarget.human_to_robot` with the
human-to-Allegro mapping `HUMAN_TO_ALLEGRO`). The mapping's offset, the families and the error
model's magnitudes were set on replays on training seeds, never on evaluation seeds.

Per reference, drawn from a seed:
- a grasp family of the object (`FAMILIES`: top and oblique grasps, the necks of the bleach and the
  mustard from above and obliquely, the mug turned, the drill's handle), its approach heading, palm
  tilt, height, finger spread and palm clearance, and a subject's hand size;
- fingertip contacts found by casting rays onto the object's mesh across the grasp (thumb opposing
  index, middle and ring), the pad's tip keypoint placed beyond each contact (`PAD_TO_TIP_KEYPOINT`);
  draws a human finger cannot reach, or the robot cannot reach by IK at every corner of the task's
  placement range, are redrawn;
- human timing (minimum-jerk reach, approach, closing and lift over ~3-4 s, then a held last frame).
  The reach is a straight minimum-jerk path of the wrist, or, for a grasp a half-turn of the hand from
  rest (the drill's grip), the wrist path of a minimum-jerk motion of the arm's joints (`_arm_reaches`),
  checked across the placement range (`ARM_REACH_MIN_FRACTION`);
- the errors of mapped human data (`ErrorModel`): a per-sequence wrist bias, temporally correlated
  fingertip noise, closing pads between a few mm inside and a few mm outside the surface, a jittered
  closing onset and a lift of 0.18-0.32 m. ``clean=True`` leaves them out: the human grasp each
  reference was drawn from, used to show that every object is learnable.

Versions (`GENERATOR_VERSIONS`): v3 draws from v2's random streams and differs from v2 only where a
family changed (`_families`): the wood block's oblique grasp holds the block closer to the palm. Its
arrays are rounded to float32, as saved files hold them, so that the shipped copy of the set
(`assets/references/synthesized-v3`) equals what this module generates.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import itertools
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from unidex_bench.objects.specs import get_spec
from unidex_bench.references.human_hand import FINGERS, MAX_REACH, PAD_COMPRESSION, HandShape, open_hand, pose_hand, solve_finger
from unidex_bench.references.reference import ARRAYS, CONTROL_HZ, HOIReference
from unidex_bench.references.retarget import (
    HUMAN_TO_ALLEGRO, TIP_KEYPOINTS, RetargetConfig, human_to_robot, human_wrist_frame, quat_wxyz, robot_to_human,
)
from unidex_bench.references.synthesize import NOMINAL_OBJECT_POS, REFERENCES_PER_OBJECT

GENERATOR_VERSION = 3  # the latest version
GENERATOR_VERSIONS = (2, 3)  # the versions this module still generates, each as its own reference set
NUM_STEPS = 200  # the task's episode: a held last frame after the human motion



@dataclass(frozen=True)
class ErrorModel:
    """What separates a mapped human reference from a grasp the robot can execute. The kinds are those of
    hand-object annotations (registration of the hand against the object, jitter of the fits, depth of
    the pads, human timing and lift heights); the magnitudes lie within what such annotations show (3-D
    hand-joint errors of hand-object datasets are of the order of 1-2 cm) and were set on replays on
    training seeds so that the set's replay success lands in the band a residual specialist has to
    close (20-65% macro), measured component by component (see each field).
    - wrist bias: constant over a sequence, capped at a third of the residual's bounds (0.10 m, 40 deg)
      so that a specialist can correct it; alone, it fails 3 of 20 clean-feasible grasps.
    - fingertip noise: MANO fits jitter smoothly, an AR(1) process per tip and axis; 3 mm failed 9 of 10
      (the Allegro's ~1 cm of squeeze lets go), 1.5 mm fails 3 of 20 (with the onset jitter).
    - closing offset: where the pad ends up against the surface (no deliberate squeeze); up to 10 mm out
      failed 3 of 10, up to 6 mm out none of 20.
    - closing onset: humans close while still arriving, or after a pause.
    - lift: humans lift to a comfortable height, sometimes short of the task's 0.20 m line."""

    wrist_pos_sd: float = 0.008  # m per axis
    wrist_pos_cap: float = 0.033  # m (a third of 0.10)
    wrist_rot_sd_deg: float = 4.0  # per axis (rotation vector)
    wrist_rot_cap_deg: float = 13.0  # a third of 40
    tip_noise_sd: float = 0.0015  # m, stationary sd
    tip_noise_time: float = 0.5  # s, correlation time
    closing_offset: tuple[float, float] = (-0.003, 0.006)  # m along the surface's outward normal
    onset_jitter: tuple[float, float] = (-0.15, 0.25)  # s, closing start relative to arrival
    lift: tuple[float, float] = (0.18, 0.32)  # m


CLEAN_LIFT = 0.30  # m: the lift of the clean grasps, clear of the success line
PALM_HALF_THICKNESS = 0.012  # m: from the wrist keypoints' plane to the palm's surface


@dataclass(frozen=True)
class GraspFamily:
    """A way humans grasp an object, as ranges the generator draws from.

    The hand's orientation is heading `heading_deg` about the vertical and tilt `tilt_deg` of the
    palm: tilt 0 is a side grasp (palm vertical, thumb up, fingers horizontal), 90 a top grasp (palm
    down); at heading 0 the fingers point away from the robot, the palm facing +y (the hand on the
    object's right as the robot sees it). The grasp centre is at `centre_xy` (object frame) and height
    `height` (m above the table)."""

    name: str
    tilt_deg: tuple[float, float]
    heading_deg: tuple[float, float]
    height: tuple[float, float]
    centre_xy: tuple[float, float] = (0.0, 0.0)
    spread: tuple[float, float] = (0.020, 0.028)  # m between neighbouring fingertips (scale 1)
    palm_gap: tuple[float, float] = (0.005, 0.025)  # m from the palm to the object
    # m from the wrist to the grasp's near side along the fingers (the thumb's side of the object)
    reach_along_fingers: tuple[float, float] = (0.025, 0.045)
    # where the fingertips touch between the palm's side (0) and the grasp centre (1): side grasps
    # touch the object short of its middle, top grasps at the drawn height
    contact_depth: tuple[float, float] = (1.0, 1.0)
    # m the hand carries the object sideways (world y) while lifting it, as humans lift along an arc
    lift_sideways: tuple[float, float] = (0.0, 0.0)
    # how the hand comes from rest to the pre-grasp: "straight" (a minimum-jerk path of the wrist) or
    # "arm" (the wrist path of a minimum-jerk motion of the arm's joints, for grasps a half-turn of the
    # hand away from rest, where the controller's IK tracking a straight path runs into joint limits)
    reach: str = "straight"


WIDE_SPREAD = (0.026, 0.034)  # m between fingertips over objects about 10 cm wide or more


def _top(h: float, depth: tuple[float, float] = (0.025, 0.045), **kw) -> GraspFamily:
    """Palm down, fingers across the object, the grasp `depth` below the top (or mid-height when short)."""
    lo, hi = (h - depth[1], h - depth[0]) if h > 0.10 else (0.45 * h, 0.62 * h)
    return GraspFamily(kw.pop("name", "top"), (82.0, 90.0), kw.pop("heading_deg", (75.0, 105.0)), (lo, hi), **kw)


def _oblique(lo: float, hi: float, **kw) -> GraspFamily:
    """The palm tilted 55-70 deg from horizontal, facing away from the robot, the fingers across the object
    to the robot's right; contacts short of the object's middle."""
    kw.setdefault("contact_depth", (0.3, 0.7))
    return GraspFamily(kw.pop("name", "oblique"), kw.pop("tilt_deg", (55.0, 70.0)), kw.pop("heading_deg", (-105.0, -75.0)),
                       (lo, hi), **kw)


def _families(version: int = GENERATOR_VERSION) -> dict[str, tuple[GraspFamily, ...]]:
    """Per seen object, the grasps a human makes that the arm can also execute at this table, in generator
    ``version``. Side grasps with the palm vertical were tried and left out: the Panda's elbow meets its
    base or the table (clean replays on training seeds lifted 4 of 14)."""
    h = {o: get_spec(o).size[2] for o in ("002_master_chef_can", "004_sugar_box", "005_tomato_soup_can",
                                           "008_pudding_box", "010_potted_meat_can", "025_mug", "036_wood_block")}
    bleach = (-0.0115, 0.0)  # the body's axis (the handle takes the rest of the footprint)
    neck = dict(spread=(0.014, 0.018), palm_gap=(0.005, 0.015))  # fingers close together round a neck
    return {
        "002_master_chef_can": (_top(h["002_master_chef_can"], spread=WIDE_SPREAD), _oblique(0.09, 0.12)),
        "004_sugar_box": (_top(h["004_sugar_box"]), _oblique(0.13, 0.16)),
        "005_tomato_soup_can": (_top(h["005_tomato_soup_can"]), _oblique(0.05, 0.08)),
        # the neck just above the shoulder, from the top and obliquely: lifted, the shoulder bears on the
        # fingers. (Clean replays on training seeds: the body obliquely lifted 2 of 6, the neck 8 of 10;
        # vertical, the side grasps lifted 0 of 6.)
        "006_mustard_bottle": (_oblique(0.178, 0.186, name="neck_oblique", **neck, contact_depth=(0.9, 1.0)),
                               GraspFamily("neck", (80.0, 90.0), (70.0, 100.0), (0.178, 0.186), **neck)),
        # a flat box: from the top across its short side (turned, the span exceeds a human hand's)
        "008_pudding_box": (_top(h["008_pudding_box"]),),
        "010_potted_meat_can": (_top(h["010_potted_meat_can"]), _oblique(0.045, 0.07)),
        # the neck just above the shoulder (the palm cannot clear the cap for a top grasp of the body), from
        # above and obliquely. (Clean replays on training seeds: on the shoulder's taper, 0.205-0.215 m, the
        # fingers slid off, 1 of 6; above it 6 of 6, obliquely 3 of 4; the upper body from the front side
        # lifted 0 of 4.)
        "021_bleach_cleanser": (GraspFamily("neck", (80.0, 90.0), (70.0, 100.0), (0.222, 0.232), centre_xy=bleach,
                                            **neck),
                                _oblique(0.222, 0.232, name="neck_oblique", centre_xy=bleach, **neck)),
        # the body from above, across and turned (the handle, 6 mm thick, is thinner than a fingertip pad)
        "025_mug": (_top(h["025_mug"], centre_xy=(-0.011, 0.0)),
                    _top(h["025_mug"], centre_xy=(-0.011, 0.0), heading_deg=(40.0, 60.0), name="top_turned")),
        # lying on its side: the handle from above, the fingers across it, the palm on it (one family: the
        # barrel, across or near the chuck, lifted at most 1 of 8 in clean replays on training seeds, the
        # drill pivoting on its battery). The grip is a half-turn of the hand from rest, so the hand gets
        # there along the arm's own motion and carries the drill aside as it lifts; at other headings the
        # index lands on the barrel. (Clean replays on training seeds, 12 each: palm gap 0.5-2.5 cm at
        # the handle's mid-height lifted 2 of 6, the drill turning about the grip; the palm on the
        # handle 9 of 12, the grasp lower still 9 of 12; moved 1-1.5 cm towards the mass centre the
        # index lands on the barrel, 1 of 8.)
        "035_power_drill": (GraspFamily("grip", (82.0, 90.0), (8.0, 12.0), (0.018, 0.026), centre_xy=(-0.02, 0.0),
                                        palm_gap=(0.0, 0.004), lift_sideways=(-0.12, -0.08), reach="arm"),),
        # v3: the heavy block (0.73 kg) held obliquely with the palm close, as a human holds a heavy object.
        # (synthesized-v2's palm gap of up to 2.5 cm left its clean grasps at 67/100 on the published seed,
        # below the 70% feasibility floor; on training seeds its oblique draw 2.4 cm off lifted 1 of 6,
        # the same draw 1.4 cm off 6 of 6; the set with the error model 14 of 30, v2 12 of 30.)
        "036_wood_block": (_top(h["036_wood_block"], spread=(0.024, 0.030)),
                           _oblique(0.15, 0.19, spread=(0.024, 0.030),
                                    **(dict(palm_gap=(0.005, 0.015)) if version >= 3 else {}))),
    }


FAMILIES_BY_VERSION = {v: _families(v) for v in GENERATOR_VERSIONS}
FAMILIES = FAMILIES_BY_VERSION[GENERATOR_VERSION]


def families_of(object_id: str, version: int = GENERATOR_VERSION) -> tuple[GraspFamily, ...]:
    """The object's grasp families; objects without their own (the unseen ones) get top and oblique grasps.
    Over objects wider than 10 cm the fingers spread wider (as over the master chef can) and, obliquely,
    touch nearer the palm's side, where a human hand spans them."""
    families = FAMILIES_BY_VERSION[version]
    if object_id in families:
        return families[object_id]
    size = get_spec(object_id).size
    h, wide = size[2], min(size[:2]) > 0.10
    top = _top(h, spread=WIDE_SPREAD) if wide else _top(h)
    if h <= 0.08:
        return (top,)
    oblique = (_oblique(0.5 * h, 0.75 * h, spread=WIDE_SPREAD, contact_depth=(0.1, 0.4)) if wide
               else _oblique(0.5 * h, 0.75 * h))
    return top, oblique


# ---------------------------------------------------------------------------------------- geometry
@functools.lru_cache(maxsize=None)
def _mesh(object_id: str):
    """The object's proxy mesh, object frame: bottom on z = 0, centred in x and y."""
    import trimesh

    from unidex_bench.objects.library import object_asset

    return trimesh.load(object_asset(object_id).visual, force="mesh", process=False)


@functools.lru_cache(maxsize=None)
def _raycaster(object_id: str):
    """The object's mesh as an Open3D raycasting scene."""
    import open3d as o3d

    mesh = _mesh(object_id)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene


def cast(object_id: str, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hits (n, 3) of rays on the object's mesh (object frame) and the outward normals there; NaN
    where a ray misses."""
    import open3d as o3d

    d = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    rays = o3d.core.Tensor(np.concatenate([origins, d], -1).astype(np.float32))
    ans = _raycaster(object_id).cast_rays(rays)
    t = ans["t_hit"].numpy().astype(np.float64)
    normals = ans["primitive_normals"].numpy().astype(np.float64)
    normals *= -np.sign(np.einsum("ij,ij->i", normals, d))[:, None]  # facing the ray: outward
    missed = ~np.isfinite(t)
    hits = origins + d * np.where(missed, 0.0, t)[:, None]
    hits[missed] = np.nan
    return hits, normals


PALM_FOOTPRINT = 0.04  # m: the radius about the palm's normal axis that the palm must clear


@functools.lru_cache(maxsize=None)
def _surface_points(object_id: str) -> np.ndarray:
    """Points spread evenly over the object's surface (object frame), seeded."""
    import trimesh

    points, _ = trimesh.sample.sample_surface_even(_mesh(object_id), 6000, seed=0)
    return np.asarray(points, dtype=np.float64)


def hand_rotation(tilt: float, heading: float) -> np.ndarray:
    """Hand frame columns (fingers, palm normal, thumb side) in the world for tilt and heading (rad)."""
    return Rotation.from_euler("ZX", [heading, -tilt]).as_matrix()  # Rz(heading) @ Rx(-tilt)


@dataclass
class HumanGrasp:
    """One drawn human grasp at the nominal placement (world frame)."""

    family: str
    shape: HandShape
    wrist: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3) hand frame columns
    contacts: np.ndarray  # (4, 3) pad contacts: thumb, index, middle, ring
    normals: np.ndarray  # (4, 3) outward surface normals at the contacts
    draws: dict = field(default_factory=dict)

    def closed_tips(self, closing_offset=0.0) -> np.ndarray:
        """(4, 3) tip keypoints of the closed hand: beyond each compressed pad (`PAD_TO_TIP_KEYPOINT`,
        `PAD_COMPRESSION`), moved out of the surface by ``closing_offset`` (m, scalar or per finger)."""
        pad_distal, pad_out = self.shape.pad_to_tip()
        out = pad_out - PAD_COMPRESSION + np.broadcast_to(np.asarray(closing_offset, dtype=np.float64), (4,))
        return self.contacts + self.normals * out[:, None] + self.rotation[:, 1] * pad_distal


def _uniform(rng: np.random.Generator, bounds) -> float:
    return float(rng.uniform(*bounds))


def draw_grasp(object_id: str, family: GraspFamily, rng: np.random.Generator, shape: HandShape,
               rejected: collections.Counter | None = None) -> HumanGrasp | None:
    """A human grasp of ``family``, or None when the draw is not one a human hand can make (the reason
    counted in ``rejected``)."""
    rejected = collections.Counter() if rejected is None else rejected
    obj = np.asarray(NOMINAL_OBJECT_POS)
    tilt, heading = math.radians(_uniform(rng, family.tilt_deg)), math.radians(_uniform(rng, family.heading_deg))
    R = hand_rotation(tilt, heading)
    d, n, r = R[:, 0], R[:, 1], R[:, 2]
    centre = np.array([*family.centre_xy, _uniform(rng, family.height)])
    spread = shape.scale * _uniform(rng, family.spread)
    far = 0.4
    # the palm clears everything of the object under it: the surface nearest the palm over its
    # footprint (a rim, a cap), not only the surface on the grasp's axis
    rel = _surface_points(object_id) - centre
    under = np.linalg.norm(rel - np.outer(rel @ n, n), axis=-1) < PALM_FOOTPRINT
    if not under.any():
        rejected["nothing of the object under the palm"] += 1
        return None
    depth = float(-(rel[under] @ n).min())  # from the nearest surface to the centre along the normal
    level = centre - n * depth * (1.0 - _uniform(rng, family.contact_depth))
    # thumb opposite the fingers across the grasp, between the index and the middle finger
    lateral = np.array([0.5, 1.0, 0.0, -1.0]) * spread
    origins = level + lateral[:, None] * r + np.array([-far, far, far, far])[:, None] * d
    directions = np.array([1.0, -1.0, -1.0, -1.0])[:, None] * d
    contacts, normals = cast(object_id, origins, directions)
    if not np.isfinite(contacts).all():
        rejected["a fingertip ray misses the object"] += 1
        return None
    gap = _uniform(rng, family.palm_gap)
    near_side = float(((contacts[0] - centre) @ d))  # the thumb's contact, behind the centre along d
    along = shape.scale * _uniform(rng, family.reach_along_fingers) - near_side
    wrist_obj = centre - n * (depth + PALM_HALF_THICKNESS + gap) - d * along
    grasp = HumanGrasp(family.name, shape, wrist_obj + obj, R, contacts + obj, normals)
    tips_hand = (grasp.closed_tips() - grasp.wrist) @ R
    if (tips_hand[:, 1] < 0.0).any():
        rejected["a fingertip behind the palm"] += 1
        return None
    for finger, tip in zip(FINGERS, tips_hand):
        _, feasible = solve_finger(shape, finger, tip)
        if not bool(feasible):
            far = np.linalg.norm(tip - shape.base(finger)) > MAX_REACH * shape.length(finger)
            rejected[f"the {finger} {'cannot reach' if far else 'folds too tight or bends back'}"] += 1
            return None
    draws = dict(tilt_deg=math.degrees(tilt), heading_deg=math.degrees(heading), centre=centre.tolist(),
                 spread=spread, palm_gap=gap, reach_along_fingers=along, hand_scale=shape.scale)
    if family.lift_sideways != (0.0, 0.0):  # drawn only where a family has it: other draws keep their streams
        draws["lift_sideways"] = _uniform(rng, family.lift_sideways)
    grasp.draws = draws
    return grasp


# ---------------------------------------------------------------------------------------- reachability
# The corners of the task's placement range (tasks.grasp_lift: +-0.15 m, +-15 deg): a reference must be
# reachable wherever the evaluator may put the object (a test checks these equal the task's).
REACH_CHECK_PLACEMENT = (0.15, math.radians(15.0))
MAX_WRIST_ERROR = (0.01, math.radians(4.0))  # m, rad
MAX_TIP_ERROR = 0.015  # m, the largest fingertip IK error at the grasp


@functools.lru_cache(maxsize=None)
def _robot():
    """The robot's kinematics and the task-space IK its controller runs (its solver settings)."""
    from unidex_bench.agents.panda_allegro import ARM_JOINTS, HAND_JOINTS, robot_kinematics
    from unidex_bench.agents.robot_description import build_robot_description, joint_limits
    from unidex_bench.agents.wrist_fingertip_controller import TaskSpaceIK, default_arm_ik, default_hand_ik

    description = build_robot_description()
    kin = robot_kinematics(description)
    lower, upper = joint_limits(description.urdf.read_text(), ARM_JOINTS + HAND_JOINTS)
    return kin, TaskSpaceIK(kin, lower, upper, default_arm_ik(), default_hand_ik(), len(ARM_JOINTS))


# An arm-reach grip (`GraspFamily.reach` "arm") sits a half-turn of the hand from rest: no reach lets the
# controller's IK track it at every corner of the placement range (the arm's fifth joint meets its limit
# at the corners turned most against the hand). Its draws are checked at the corners and at seeded
# placements across the range and kept when the IK tracks them on at least this fraction of them.
ARM_REACH_PLACEMENTS = 16  # seeded placements besides the nominal one and the corners
ARM_REACH_MIN_FRACTION = 0.85


def _placements(spread: bool = False) -> list[tuple[float, float, float]]:
    """The nominal placement and the corners of the range; with ``spread``, seeded placements across it too."""
    xy, yaw = REACH_CHECK_PLACEMENT
    places = [(0.0, 0.0, 0.0)] + [(sx * xy, sy * xy, sy * sx * yaw) for sx in (-1, 1) for sy in (-1, 1)]
    if spread:
        u = np.random.default_rng(0).uniform(-1.0, 1.0, (ARM_REACH_PLACEMENTS, 3)) * [xy, xy, yaw]
        places += [tuple(map(float, row)) for row in u]
    return places


def reach_errors(ref: HOIReference, check_steps: list[int], placements=None) -> dict:
    """Track the reference's robot targets from the robot's rest pose with the controller's own IK
    (warm-started step to step, as the controller is), at each of ``placements`` (default: the nominal
    one and every corner of the placement range); per placement, the largest wrist position, rotation
    and fingertip errors at ``check_steps``."""
    from unidex_bench.agents.panda_allegro import REST_ARM_QPOS, REST_HAND_QPOS, ROBOT_BASE_POSE
    from unidex_bench.references.align import rigid_transform
    from unidex_bench.utils.rotations import rotation_6d_to_matrix, rotation_angle

    kin, ik = _robot()
    placements = _placements() if placements is None else placements
    actions = torch.stack([rigid_transform(ref, (dx, dy, 0.0), yaw).robot_actions().double()
                           for dx, dy, yaw in placements])  # (P, T, 21)
    root = torch.as_tensor(ROBOT_BASE_POSE.to_transformation_matrix(), dtype=torch.float64)[None]
    q = torch.as_tensor(np.concatenate([REST_ARM_QPOS, REST_HAND_QPOS]), dtype=torch.float64).expand(len(actions), 23)
    worst = {k: torch.zeros(len(actions), dtype=torch.float64) for k in ("wrist_pos", "wrist_rot", "tips")}
    for t in range(max(check_steps) + 1):
        q = ik.solve(actions[:, t], q, root)
        if t not in check_steps:
            continue
        W = root @ kin.wrist_pose(q[:, :7])
        target_R = rotation_6d_to_matrix(actions[:, t, 3:9])
        tips = kin.tips_in_wrist(q[:, 7:])
        worst["wrist_pos"] = torch.maximum(worst["wrist_pos"], (W[:, :3, 3] - actions[:, t, :3]).norm(dim=-1))
        worst["wrist_rot"] = torch.maximum(worst["wrist_rot"], rotation_angle(W[:, :3, :3], target_R))
        worst["tips"] = torch.maximum(worst["tips"], (tips - actions[:, t, 9:].reshape(-1, 4, 3)).norm(dim=-1).amax(-1))
    return {k: v.numpy() for k, v in worst.items()}


def reachable(ref: HOIReference, check_steps: list[int], arm_reach: bool = False) -> tuple[bool, dict]:
    """Whether the controller's IK tracks the reference at the nominal placement and every corner (an
    arm reach: at the nominal placement and `ARM_REACH_MIN_FRACTION` of the spread placements), with
    the largest errors over the placements it tracks and the fraction tracked."""
    err = reach_errors(ref, check_steps, _placements(spread=arm_reach))
    ok = (err["wrist_pos"] < MAX_WRIST_ERROR[0]) & (err["wrist_rot"] < MAX_WRIST_ERROR[1]) & (err["tips"] < MAX_TIP_ERROR)
    kept = ok if arm_reach and ok.any() else np.ones_like(ok)
    summary = {k: float(v[kept].max()) for k, v in err.items()}
    if arm_reach:
        summary["placements_tracked"] = float(ok.mean())
        return bool(ok[0]) and float(ok.mean()) >= ARM_REACH_MIN_FRACTION, summary
    return bool(ok.all()), summary


# ---------------------------------------------------------------------------------------- motion
def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _track(times: np.ndarray, keys: list[tuple[float, np.ndarray]]) -> np.ndarray:
    """Values at ``times`` moving between (time, value) keyframes with minimum-jerk profiles (Flash &
    Hogan 1985, the usual model of human reaching), held before the first and after the last."""
    out = np.repeat(keys[0][1][None], len(times), 0).astype(np.float64)
    for (t0, v0), (t1, v1) in zip(keys[:-1], keys[1:]):
        w = _min_jerk((times - t0) / max(t1 - t0, 1e-6)).reshape(-1, *([1] * np.ndim(v0)))
        seg = times >= t0
        out[seg] = (v0 + (v1 - v0) * w)[seg]
    return out


def _rotation_track(times: np.ndarray, t0: float, t1: float, R0: np.ndarray, R1: np.ndarray) -> np.ndarray:
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R0, R1])))
    return slerp(_min_jerk((times - t0) / (t1 - t0))).as_matrix()


def _ar1(rng: np.random.Generator, steps: int, sd: float, corr_time: float, shape) -> np.ndarray:
    """Stationary AR(1) noise at the control rate: sd ``sd``, correlation time ``corr_time`` s."""
    phi = math.exp(-1.0 / (CONTROL_HZ * corr_time))
    out = np.zeros((steps, *shape))
    out[0] = rng.normal(0.0, sd, shape)
    for t in range(1, steps):
        out[t] = phi * out[t - 1] + rng.normal(0.0, sd * math.sqrt(1 - phi**2), shape)
    return out


def _bias(rng: np.random.Generator, errors: ErrorModel) -> tuple[np.ndarray, np.ndarray]:
    dp = rng.normal(0.0, errors.wrist_pos_sd, 3)
    dp *= min(1.0, errors.wrist_pos_cap / max(np.linalg.norm(dp), 1e-9))
    rv = rng.normal(0.0, math.radians(errors.wrist_rot_sd_deg), 3)
    rv *= min(1.0, math.radians(errors.wrist_rot_cap_deg) / max(np.linalg.norm(rv), 1e-9))
    return dp, Rotation.from_rotvec(rv).as_matrix()


def _seed(object_id: str, index: int, seed: int) -> int:
    # every version draws from version 2's streams: a later version differs only where its families do
    blob = f"{object_id}/{index}/{seed}/human-v2".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "little")


MAX_DRAWS = 100


@dataclass(frozen=True)
class Timing:
    """Phase durations (s) of the human motion: reach the pre-grasp, approach, close, settle, lift."""

    reach: float
    approach: float
    close: float
    settle: float
    lift: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "Timing":
        return cls(*(rng.uniform(*TIMING_RANGES[name]) for name in ("reach", "approach", "close", "settle", "lift")))


TIMING_RANGES = dict(reach=(0.9, 1.4), approach=(0.6, 0.9), close=(0.4, 0.7), settle=(0.1, 0.3), lift=(0.8, 1.3))  # s
HAND_SCALE = (0.90, 1.08)  # subjects' hand sizes relative to the model hand
START_OFFSET_SD = 0.02  # m per axis: where the human motion starts relative to the rest wrist


def _rest_human_wrist(cfg: RetargetConfig) -> tuple[np.ndarray, np.ndarray]:
    """The human wrist pose that retargets to the robot's resting wrist."""
    from unidex_bench.agents.panda_allegro import REST_ARM_QPOS, ROBOT_BASE_POSE

    rest = _robot()[0].wrist_pose(torch.as_tensor(REST_ARM_QPOS)[None])[0].numpy()
    pos, rot, _ = robot_to_human((rest[:3, 3] + np.asarray(ROBOT_BASE_POSE.p))[None], rest[None, :3, :3],
                                 np.zeros((1, 4, 3)), cfg)
    return pos[0], rot[0]


ARM_REACH_STARTS = 64  # random arm configurations the search for an arm reach starts from
ARM_REACH_TRIES = 4  # distinct arm configurations tried per draw
ARM_REACH_SPEED = 1.2  # rad/s: the arm reach's mean speed of its fastest joint (min-jerk peaks at 1.9x)


def _arm_reaches(ref: HOIReference, phases: dict, timing: Timing, cfg: RetargetConfig):
    """Reaches along a minimum-jerk motion of the arm's joints from rest, for `GraspFamily.reach` "arm".

    Each ends at an arm configuration at the pre-grasp from which the controller's IK tracks the
    approach, the grasp and the lift of ``ref`` (a reference with a straight reach) within
    `MAX_WRIST_ERROR`, distinct configurations nearest rest first; each reach lasts long enough for
    `ARM_REACH_SPEED`. Yields the timing with that reach and the human wrist path that retargets to it
    (nothing when no configuration tracks the grasp and the lift)."""
    from unidex_bench.agents.panda_allegro import REST_ARM_QPOS, REST_HAND_QPOS, ROBOT_BASE_POSE

    kin, ik = _robot()
    root = torch.as_tensor(ROBOT_BASE_POSE.to_transformation_matrix(), dtype=torch.float64)[None]
    actions = ref.robot_actions().double()
    n = ARM_REACH_STARTS
    lower, upper = ik.lower[:7].numpy(), ik.upper[:7].numpy()
    arm = np.random.default_rng(0).uniform(lower, upper, (n, 7))
    q = torch.as_tensor(np.concatenate([arm, np.broadcast_to(REST_HAND_QPOS, (n, len(REST_HAND_QPOS)))], -1))

    def wrist_error(q, t):
        return (root @ kin.wrist_pose(q[:, :7]))[:, :3, 3].sub(actions[t, :3]).norm(dim=-1)

    def follow(q, steps):
        worst = torch.zeros(n, dtype=torch.float64)
        for t in steps:
            q = ik.solve(actions[t].expand(n, -1), q, root)
            worst = torch.maximum(worst, wrist_error(q, t))
        return q, worst

    grasp_step, hold_step, pre_step = phases["lift"], phases["hold"], phases["approach"]
    for _ in range(30):  # solve the grasp from each start
        q = ik.solve(actions[grasp_step].expand(n, -1), q, root)
    _, lift_error = follow(q, range(grasp_step, hold_step + 1))
    q_pre, approach_error = follow(q, range(grasp_step, pre_step - 1, -1))
    ok = (wrist_error(q, grasp_step) < 0.002) & (lift_error < MAX_WRIST_ERROR[0]) & (approach_error < MAX_WRIST_ERROR[0])
    rest = torch.as_tensor(REST_ARM_QPOS)
    moves = (q_pre[:, :7] - rest).abs()
    times = np.arange(NUM_STEPS) / CONTROL_HZ
    seen = []
    for i in torch.where(ok, moves.norm(dim=-1), torch.inf).argsort().tolist():
        if not bool(ok[i]) or any(float((q_pre[i, :7] - q_pre[j, :7]).abs().max()) < 0.05 for j in seen):
            continue
        seen.append(i)
        reach_timing = replace(timing, reach=max(timing.reach, float(moves[i].max()) / ARM_REACH_SPEED))
        path = rest + (q_pre[i, :7] - rest) * torch.as_tensor(_min_jerk(times / reach_timing.reach))[:, None]
        W = (root @ kin.wrist_pose(path)).numpy()
        pos, rot, _ = robot_to_human(W[:, :3, 3], W[:, :3, :3], np.zeros((NUM_STEPS, 4, 3)), cfg)
        yield reach_timing, (pos, rot)


def _motion(object_id: str, grasp: HumanGrasp, timing: Timing, start_offset: np.ndarray, lift: float, onset: float,
            closing_offset: np.ndarray, err_rng: np.random.Generator | None, errors: ErrorModel,
            cfg: RetargetConfig, reach_path: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[HOIReference, dict]:
    """The reference of one drawn grasp and timing; the error model applies when ``err_rng`` is given.
    ``reach_path`` (human wrist positions and rotations at every step) replaces the straight reach."""
    t_pre = timing.reach
    t_grasp = t_pre + timing.approach
    t_close0 = t_grasp + onset
    t_closed = t_close0 + timing.close
    t_lift0 = max(t_closed, t_grasp) + timing.settle
    t_lifted = t_lift0 + timing.lift
    times = np.arange(NUM_STEPS) / CONTROL_HZ
    R, n, shape = grasp.rotation, grasp.rotation[:, 1], grasp.shape

    # from where the robot's resting hand is, to a pre-grasp backed off the object, to the grasp, up
    start_wrist, start_rot = _rest_human_wrist(cfg)
    pre_wrist = grasp.wrist - n * 0.06 + [0.0, 0.0, 0.05]
    lifted = grasp.wrist + [0.0, grasp.draws.get("lift_sideways", 0.0), lift]
    wrist = _track(times, [(0.0, start_wrist + start_offset), (t_pre, pre_wrist), (t_grasp, grasp.wrist),
                           (t_lift0, grasp.wrist), (t_lifted, lifted)])
    rot = _rotation_track(times, 0.0, t_pre, start_rot, R)
    if reach_path is not None:
        before = times < t_pre
        wrist[before], rot[before] = reach_path[0][before], reach_path[1][before]

    # fingertip keypoints (hand frame): open -> pre-shaped 3.5 cm off the contacts -> closed
    closed_obj = grasp.closed_tips(closing_offset)
    preshape_obj = closed_obj + grasp.normals * 0.035
    to_hand = lambda p: (p - grasp.wrist) @ R  # noqa: E731
    tips_hand = _track(times, [(0.0, open_hand(shape)), (t_pre, to_hand(preshape_obj)),
                               (t_close0, to_hand(preshape_obj)), (t_closed, to_hand(closed_obj))])
    if err_rng is not None:
        tips_hand = tips_hand + _ar1(err_rng, NUM_STEPS, errors.tip_noise_sd, errors.tip_noise_time, (4, 3))
    keypoints, _ = pose_hand(shape, tips_hand)  # (T, 21, 3) hand frame
    keypoints = np.einsum("tij,tkj->tki", rot, keypoints) + wrist[:, None]
    if err_rng is not None:  # the hand's registration error against the object: a rigid motion about the wrist
        dp, dR = _bias(err_rng, errors)
        keypoints = np.einsum("ij,tkj->tki", dR, keypoints - wrist[:, None]) + wrist[:, None] + dp

    # the object rests until the lift starts, then rises with the hand
    obj_pos = np.repeat(np.asarray(NOMINAL_OBJECT_POS)[None], NUM_STEPS, 0)
    lifting = times >= t_lift0
    obj_pos[lifting] += wrist[lifting] - grasp.wrist
    object_pose = np.concatenate([obj_pos, np.tile([1.0, 0.0, 0.0, 0.0], (NUM_STEPS, 1))], -1)

    human_pos, human_rot = human_wrist_frame(keypoints)
    human_tips = keypoints[:, list(TIP_KEYPOINTS)]
    robot_pos, robot_rot, tips_rel = human_to_robot(human_pos, human_rot, human_tips, cfg)
    step = lambda t: min(int(round(t * CONTROL_HZ)), NUM_STEPS - 1)  # noqa: E731
    phases = dict(reach=0, approach=step(t_pre), close=step(t_close0), lift=step(t_lift0), hold=step(t_lifted))
    ref = HOIReference(
        object_id=object_id, source="synthesized",
        human_wrist=np.concatenate([human_pos, quat_wxyz(human_rot)], -1), human_tips=human_tips,
        object_pose=object_pose, robot_wrist_pos=robot_pos, robot_wrist_quat=quat_wxyz(robot_rot),
        robot_tips_rel=tips_rel,
        provenance=dict(phase_starts=phases, human_keypoints_at_grasp=keypoints[phases["lift"]].round(5).tolist()),
    )
    return ref, phases


def human_reference(object_id: str, index: int = 0, seed: int = 0, clean: bool = False,
                    errors: ErrorModel = ErrorModel(), cfg: RetargetConfig = HUMAN_TO_ALLEGRO,
                    version: int = GENERATOR_VERSION) -> HOIReference:
    """Reference ``index`` of an object in generator ``version``: a human grasp-and-lift, retargeted.
    ``clean`` drops the error model: the same grasp, hand and timing."""
    if version not in GENERATOR_VERSIONS:
        raise ValueError(f"human_grasps generates versions {GENERATOR_VERSIONS}, not {version}")
    rng = np.random.default_rng(_seed(object_id, index, seed))
    families = families_of(object_id, version)
    family = families[index % len(families)]  # every family of the object among its references
    shape = HandShape(scale=float(rng.uniform(*HAND_SCALE)))
    timing = Timing.draw(rng)
    start_offset = rng.normal(0.0, START_OFFSET_SD, 3)
    # the error model draws from its own stream, so the clean grasp is the same grasp
    err_rng = np.random.default_rng(_seed(object_id, index, seed) ^ 0x5EED)
    lift = float(err_rng.uniform(*errors.lift))
    onset = float(err_rng.uniform(*errors.onset_jitter))
    closing_offset = err_rng.uniform(*errors.closing_offset, 4)
    attempts, rejected = 0, collections.Counter()
    for attempts in range(1, MAX_DRAWS + 1):
        grasp = draw_grasp(object_id, family, rng, shape, rejected)
        if grasp is None:
            continue
        # reachability of the clean grasp, lifted to the clean height
        ref, phases = _motion(object_id, grasp, timing, start_offset, CLEAN_LIFT, 0.0, np.zeros(4), None, errors, cfg)
        grasp_timing, reach_path = timing, None
        if family.reach == "arm":  # the first arm reach from which the controller tracks it at every placement
            ok = False
            for grasp_timing, reach_path in itertools.islice(_arm_reaches(ref, phases, timing, cfg), ARM_REACH_TRIES):
                ref, phases = _motion(object_id, grasp, grasp_timing, start_offset, CLEAN_LIFT, 0.0, np.zeros(4), None,
                                      errors, cfg, reach_path)
                ok, reach = reachable(ref, [phases["lift"], phases["hold"]], arm_reach=True)
                if ok:
                    break
        else:
            ok, reach = reachable(ref, [phases["lift"], phases["hold"]])
        if ok:
            break
        rejected["the robot cannot reach it (IK)"] += 1
    else:
        raise RuntimeError(f"no reachable {family.name} grasp of {object_id} in {MAX_DRAWS} draws (rejected: "
                           f"{dict(rejected.most_common())}); its ranges in references.human_grasps._families (version {version}) do "
                           "not fit a human hand or the robot")
    if not clean:
        ref, phases = _motion(object_id, grasp, grasp_timing, start_offset, lift, onset, closing_offset, err_rng, errors,
                              cfg, reach_path)
    ref.provenance.update(
        generator="unidex_bench.references.human_grasps", version=version, index=index, seed=seed,
        clean=clean, family=family.name, grasp=grasp.draws, timing_s=asdict(grasp_timing), reach=family.reach, draws=attempts,
        reach_ik_error=reach, lift=CLEAN_LIFT if clean else lift,
        errors=None if clean else dict(asdict(errors), closing_onset_s=onset, closing_offset=closing_offset.tolist()),
        retarget=asdict(cfg))
    if version >= 3:  # as a saved file holds them: the shipped set and the generated one are equal
        for name in ARRAYS:
            setattr(ref, name, getattr(ref, name).astype(np.float32).astype(np.float64))
    ref.validate()
    return ref


@functools.lru_cache(maxsize=64)
def _cached(object_id: str, seed: int, clean: bool, version: int) -> tuple[HOIReference, ...]:
    return tuple(human_reference(object_id, i, seed, clean, version=version) for i in range(REFERENCES_PER_OBJECT))


def default_references(object_id: str, seed: int = 0, version: int = GENERATOR_VERSION) -> list[HOIReference]:
    """The five references of an object in the set ``synthesized-v<version>``."""
    return list(_cached(object_id, seed, False, version))


def clean_references(object_id: str, seed: int = 0, version: int = GENERATOR_VERSION) -> list[HOIReference]:
    """The same five grasps without the error model (``synthesized-clean-v<version>``)."""
    return list(_cached(object_id, seed, True, version))


def generator_parameters(version: int = GENERATOR_VERSION) -> dict:
    """What a set's card records of how version ``version`` draws its references."""
    from unidex_bench.objects.specs import OBJECTS
    from unidex_bench.references.human_hand import MAX_REACH, PAD_COMPRESSION, PAD_TO_TIP_KEYPOINT

    return dict(
        families={o: [asdict(f) for f in families_of(o, version)] for o in OBJECTS},
        errors=asdict(ErrorModel()), retarget=asdict(HUMAN_TO_ALLEGRO), hand_scale=HAND_SCALE,
        timing_s=TIMING_RANGES, start_offset_sd=START_OFFSET_SD, clean_lift=CLEAN_LIFT,
        pad=dict(to_tip_keypoint=PAD_TO_TIP_KEYPOINT, compression=PAD_COMPRESSION, max_reach=MAX_REACH),
        reach_check=dict(placement=REACH_CHECK_PLACEMENT, max_wrist_error=MAX_WRIST_ERROR, max_tip_error=MAX_TIP_ERROR,
                         arm_reach_placements=ARM_REACH_PLACEMENTS, arm_reach_min_fraction=ARM_REACH_MIN_FRACTION,
                         arm_reach_starts=ARM_REACH_STARTS, arm_reach_tries=ARM_REACH_TRIES),
        max_draws=MAX_DRAWS, num_steps=NUM_STEPS)
