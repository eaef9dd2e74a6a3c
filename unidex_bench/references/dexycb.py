"""Reading DexYCB (NVlabs/dex-ycb-toolkit layout) into HOI references; no MANO model files needed.

Layout under a user's DexYCB root:
    <date>-subject-NN/<YYYYMMDD_HHMMSS>/meta.yml         serials, num_frames, ycb_ids, ycb_grasp_ind,
                                                           mano_sides, extrinsics
    <date>-subject-NN/<YYYYMMDD_HHMMSS>/<serial>/labels_%06d.npz
                                                           joint_3d [1, 21, 3] (m, camera frame; -1 when
                                                           no hand), pose_y [num_obj, 3, 4] (camera frame)
    calibration/extrinsics_<id>/extrinsics.yml           extrinsics: {<serial>: 3x4 camera->world,
                                                           apriltag: 3x4 tag->world}
The world is the master camera's (tilted) frame; the table frame is the apriltag's (z up). Hand
keypoints and the object pose are taken from one camera's labels, moved to the table frame, resampled
from the recordings' ~25 fps to 20 Hz (linear for points, slerp for rotations) over the frames that
have a hand, and shifted so the object starts at the task's nominal placement with the table at z = 0.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation, Slerp

from unidex_bench.objects.specs import OBJECTS, get_spec
from unidex_bench.references.reference import CONTROL_HZ, HOIReference
from unidex_bench.references.retarget import (
    HUMAN_TO_ALLEGRO, TIP_KEYPOINTS, RetargetConfig, human_to_robot, human_wrist_frame, quat_wxyz,
)
from unidex_bench.references.synthesize import NOMINAL_OBJECT_POS

log = logging.getLogger(__name__)
DEXYCB_FPS = 25.0
SEQUENCES_PER_OBJECT = 5  # the paper keeps five per object


class DexYCBFormatError(ValueError):
    """A DexYCB file is missing or malformed; the message names the file and the key."""


@dataclass(frozen=True)
class PlacementRules:
    """Sequences whose initial object placement does not suit the simulated tabletop are rejected."""

    max_tilt_deg: float = 20.0  # the object must start upright
    max_height_above_table: float = 0.03  # m: its bottom must rest on the table
    min_hand_frames: int = 10


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise DexYCBFormatError(f"{path}: file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise DexYCBFormatError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise DexYCBFormatError(f"{path}: expected a mapping at the top level")
    return data


def _key(data: dict, key: str, path: Path):
    if key not in data:
        raise DexYCBFormatError(f"{path}: missing key {key!r}")
    return data[key]


def _rt(values, path: Path, key: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.size != 12:
        raise DexYCBFormatError(f"{path}: key {key!r} must hold 12 numbers (a 3x4 [R|t]), got {arr.size}")
    T = np.eye(4)
    T[:3] = arr.reshape(3, 4)
    return T


def find_sequences(root: Path, object_id: str) -> list[Path]:
    """The sequence folders whose grasped object is ``object_id`` and whose hand is a right hand."""
    spec = get_spec(object_id)
    if spec.dexycb_id is None:
        raise ValueError(f"{object_id!r} is not a DexYCB object; DexYCB objects: "
                         f"{[o for o, s in OBJECTS.items() if s.dexycb_id is not None]}")
    root = Path(root)
    if not root.is_dir():
        raise DexYCBFormatError(f"{root}: DexYCB root not found")
    out = []
    for meta_path in sorted(root.glob("*-subject-*/*/meta.yml")):
        meta = _read_yaml(meta_path)
        ids, grasp = _key(meta, "ycb_ids", meta_path), _key(meta, "ycb_grasp_ind", meta_path)
        sides = _key(meta, "mano_sides", meta_path)
        if ids[grasp] == spec.dexycb_id and sides[0] == "right":
            out.append(meta_path.parent)
    return out


def load_sequence(seq: Path, root: Path, object_id: str, cfg: RetargetConfig = HUMAN_TO_ALLEGRO,
                  rules: PlacementRules = PlacementRules()) -> HOIReference | None:
    """One sequence as a reference in the task's frame, or None (with the reason logged) if rejected."""
    seq, root = Path(seq), Path(root)
    spec = get_spec(object_id)
    meta_path = seq / "meta.yml"
    meta = _read_yaml(meta_path)
    serial = str(_key(meta, "serials", meta_path)[0])
    num_frames = int(_key(meta, "num_frames", meta_path))
    grasp = int(_key(meta, "ycb_grasp_ind", meta_path))
    calib = root / "calibration" / f"extrinsics_{_key(meta, 'extrinsics', meta_path)}" / "extrinsics.yml"
    extr = _key(_read_yaml(calib), "extrinsics", calib)
    T_world_cam = _rt(_key(extr, serial, calib), calib, serial)
    T_world_tag = _rt(_key(extr, "apriltag", calib), calib, "apriltag")
    T_table_cam = np.linalg.inv(T_world_tag) @ T_world_cam

    times, keypoints, obj_T = [], [], []
    for f in range(num_frames):
        path = seq / serial / f"labels_{f:06d}.npz"
        if not path.is_file():
            raise DexYCBFormatError(f"{path}: file not found (meta.yml says num_frames = {num_frames})")
        with np.load(path) as labels:
            for key in ("joint_3d", "pose_y"):
                if key not in labels:
                    raise DexYCBFormatError(f"{path}: missing key {key!r}")
            joints, pose_y = labels["joint_3d"], labels["pose_y"]
        if joints.shape != (1, 21, 3):
            raise DexYCBFormatError(f"{path}: key 'joint_3d' has shape {joints.shape}; expected (1, 21, 3)")
        if pose_y.ndim != 3 or pose_y.shape[1:] != (3, 4) or grasp >= pose_y.shape[0]:
            raise DexYCBFormatError(f"{path}: key 'pose_y' has shape {pose_y.shape}; expected (num_obj > {grasp}, 3, 4)")
        if np.all(joints == -1):
            continue  # no hand in this frame
        kp = joints[0] @ T_table_cam[:3, :3].T + T_table_cam[:3, 3]
        To = np.eye(4)
        To[:3] = pose_y[grasp]
        times.append(f / DEXYCB_FPS)
        keypoints.append(kp)
        obj_T.append(T_table_cam @ To)
    name = f"{seq.parent.name}/{seq.name}"
    if len(times) < rules.min_hand_frames:
        log.info("DexYCB %s rejected: %d frames with a hand (< %d)", name, len(times), rules.min_hand_frames)
        return None
    obj_T = np.stack(obj_T)
    tilt = np.degrees(np.arccos(np.clip(obj_T[0, 2, 2], -1, 1)))
    bottom = obj_T[0, 2, 3] - spec.size[2] / 2  # YCB model frames sit at the object's centre
    if tilt > rules.max_tilt_deg:
        log.info("DexYCB %s rejected: the object starts tilted %.0f deg (> %.0f)", name, tilt, rules.max_tilt_deg)
        return None
    if bottom > rules.max_height_above_table:
        log.info("DexYCB %s rejected: the object starts %.3f m above the table", name, bottom)
        return None

    # resample to 20 Hz over the frames with a hand
    times = np.asarray(times)
    grid = np.arange(times[0], times[-1] + 1e-9, 1.0 / CONTROL_HZ)
    keypoints = np.stack(keypoints)
    kp = np.stack([np.stack([np.interp(grid, times, keypoints[:, j, d]) for d in range(3)], -1) for j in range(21)], 1)
    obj_pos = np.stack([np.interp(grid, times, obj_T[:, d, 3]) for d in range(3)], -1)
    obj_rot = Slerp(times, Rotation.from_matrix(obj_T[:, :3, :3]))(grid).as_matrix()
    # into the task frame: the object's bottom on the table (z = 0), its start on the nominal placement
    obj_pos -= obj_rot[:, :, 2] * spec.size[2] / 2
    shift = np.array([NOMINAL_OBJECT_POS[0] - obj_pos[0, 0], NOMINAL_OBJECT_POS[1] - obj_pos[0, 1], 0.0])
    obj_pos += shift
    kp += shift

    wrist_pos, wrist_rot = human_wrist_frame(kp, right_hand=True)
    tips = kp[:, list(TIP_KEYPOINTS)]
    robot_pos, robot_rot, tips_rel = human_to_robot(wrist_pos, wrist_rot, tips, cfg)
    ref = HOIReference(
        object_id=object_id, source="dexycb",
        human_wrist=np.concatenate([wrist_pos, quat_wxyz(wrist_rot)], -1), human_tips=tips,
        object_pose=np.concatenate([obj_pos, quat_wxyz(obj_rot)], -1),
        robot_wrist_pos=robot_pos, robot_wrist_quat=quat_wxyz(robot_rot), robot_tips_rel=tips_rel,
        provenance=dict(dataset="DexYCB", sequence=name, camera=serial, frames_with_hand=len(times),
                        resampled_from_fps=DEXYCB_FPS, retarget=cfg.__dict__),
    )
    ref.validate(where=name)
    return ref


def load_references(root: Path, object_id: str, limit: int = SEQUENCES_PER_OBJECT, **kw) -> list[HOIReference]:
    """Up to ``limit`` accepted references of an object (sequences in name order)."""
    refs = []
    for seq in find_sequences(root, object_id):
        ref = load_sequence(seq, root, object_id, **kw)
        if ref is not None:
            refs.append(ref)
        if len(refs) == limit:
            break
    return refs
