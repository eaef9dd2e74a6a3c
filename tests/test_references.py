import logging

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from unidex_bench.objects.specs import OBJECTS
from unidex_bench.references import dexycb
from unidex_bench.references.align import align_to_placement, augment, rigid_transform, yaw_of
from unidex_bench.references.reference import HOIReference, ReferenceFormatError
from unidex_bench.references.retarget import (
    HUMAN_TO_ALLEGRO, HUMAN_TO_ROBOT, RetargetConfig, human_to_robot, human_wrist_frame, robot_to_human,
)
from unidex_bench.references.synthesize import NOMINAL_OBJECT_POS, default_references, synthesize_reference


def right_hand_keypoints(R=np.eye(3), origin=np.zeros(3)):
    """A flat right hand, palm down (-z), fingers along +x, thumb towards +y: known frame answers."""
    kp = np.zeros((21, 3))
    for finger, y in enumerate([0.04, 0.02, 0.0, -0.02, -0.04]):  # thumb, index, middle, ring, little
        for j in range(4):
            kp[1 + 4 * finger + j] = [0.09 + 0.025 * j, y, 0.0] if finger else [0.03 + 0.02 * j, 0.05 + 0.01 * j, 0.0]
    kp[[5, 9, 13, 17], 0] = 0.09  # MCPs in a row
    return kp @ R.T + origin


def test_wrist_frame_and_retargeting_on_known_keypoints():
    R_world = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    kp = right_hand_keypoints(R_world, np.array([0.1, -0.2, 0.3]))[None]
    pos, rot = human_wrist_frame(kp)
    assert np.allclose(pos[0], [0.1, -0.2, 0.3])
    # in the hand's own frame: x along the fingers, normal out of the palm (-z), z = x cross n = +y
    assert np.allclose(rot[0], R_world @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), atol=1e-9)
    tips = kp[:, [4, 8, 12, 16]]
    rpos, rrot, rel = human_to_robot(pos, rot, tips, RetargetConfig(scale=1.0))
    assert np.allclose(rrot[0][:, 0], rot[0][:, 1])  # robot x = palm normal
    assert np.allclose(rrot[0][:, 2], rot[0][:, 0])  # robot z = finger direction
    assert np.allclose(rel[0, 2], [0.0, 0.0, 0.165], atol=1e-9)  # middle tip 16.5 cm along the fingers
    assert rel[0, 1, 1] > 0  # the index finger is on the robot's +y side, as on the Allegro
    scaled = human_to_robot(pos, rot, tips, RetargetConfig(scale=1.6, mount_offset=(0.01, 0, -0.02)))
    back = robot_to_human(*scaled, RetargetConfig(scale=1.6, mount_offset=(0.01, 0, -0.02)))
    assert np.allclose(back[0], pos) and np.allclose(back[1], rot) and np.allclose(back[2], tips)


def test_reference_round_trips_and_validates(tmp_path):
    ref = synthesize_reference("005_tomato_soup_can", 0)
    path = ref.save(tmp_path / "soup_0")
    again = HOIReference.load(path)
    assert again.object_id == ref.object_id and again.source == "synthesized"
    assert np.allclose(again.robot_tips_rel, ref.robot_tips_rel, atol=1e-6)
    assert again.robot_actions().shape == (len(ref), 21)
    # corrupt: a missing key, a wrong shape, a missing file
    data = dict(np.load(tmp_path / "soup_0.npz"))
    data.pop("human_tips")
    np.savez(tmp_path / "soup_0.npz", **data)
    with pytest.raises(ReferenceFormatError, match=r"soup_0.npz: missing key\(s\) \['human_tips'\]"):
        HOIReference.load(path)
    data["human_tips"] = np.zeros((3, 4, 3))
    np.savez(tmp_path / "soup_0.npz", **data)
    with pytest.raises(ReferenceFormatError, match="key 'human_tips' has shape"):
        HOIReference.load(path)
    with pytest.raises(ReferenceFormatError, match="file not found"):
        HOIReference.load(tmp_path / "absent")


@pytest.mark.parametrize("object_id", list(OBJECTS))
def test_synthesized_references_lift_and_stay_in_the_workspace(object_id, robot_env):
    refs = default_references(object_id)
    assert len(refs) == 5
    assert len({r.robot_wrist_pos.tobytes() for r in refs}) == 5  # five different references
    ctrl = robot_env.unwrapped.agent.controller
    for ref in refs:
        lift = ref.object_pose[-1, 2] - ref.object_pose[0, 2]
        assert lift >= 0.25
        assert np.all(np.abs(ref.robot_wrist_pos[:, :2] - np.array(NOMINAL_OBJECT_POS[:2])) < 0.35)
        assert ref.robot_wrist_pos[:, 2].min() > 0.02
    # reachable by IK: one warm-started solve per control step from the rest pose, as the controller
    # does, reaches the grasp (the frame where the hand has closed)
    import torch

    ref = refs[0]
    actions = ref.robot_actions()
    grasp = ref.provenance["phase_starts"]["lift"] - 1
    q = ctrl._ik_qpos.clone()
    for t in range(grasp + 1):
        q = ctrl.solve(actions[t : t + 1].double(), q)
    root = robot_env.unwrapped.agent.robot.pose.to_transformation_matrix()
    wrist = root.double() @ ctrl.kinematics.wrist_pose(q[:, :7])
    assert torch.allclose(wrist[0, :3, 3].float(), actions[grasp, :3], atol=5e-3)
    tips = ctrl.kinematics.tips_in_wrist(q[:, 7:])[0].float()
    # closing targets lie 1.5-2.5 cm inside the object: the fingers reach to within that
    assert (tips - actions[grasp, 9:].reshape(4, 3)).norm(dim=-1).max() < 0.03


def test_alignment_moves_everything_rigidly():
    ref = synthesize_reference("004_sugar_box", 1)
    moved = align_to_placement(ref, [0.05, -0.1, 0.0], np.deg2rad(12))
    assert np.allclose(moved.object_pose[0, :2], [0.05, -0.1])
    assert yaw_of(moved.object_pose[0, 3:]) == pytest.approx(np.deg2rad(12))
    # distances from the object to the wrist and tips are preserved; wrist-frame targets unchanged
    for a, b in ((ref, moved),):
        d0 = np.linalg.norm(a.robot_wrist_pos - a.object_pose[:, :3], axis=-1)
        d1 = np.linalg.norm(b.robot_wrist_pos - b.object_pose[:, :3], axis=-1)
        assert np.allclose(d0, d1)
    assert np.allclose(moved.robot_tips_rel, ref.robot_tips_rel)
    # a pure yaw about the object's vertical keeps the object's position
    spun = rigid_transform(ref, [0, 0, 0], np.pi / 2)
    assert np.allclose(spun.object_pose[0, :3], ref.object_pose[0, :3])
    rel = ref.robot_wrist_pos[0] - ref.object_pose[0, :3]
    assert np.allclose(spun.robot_wrist_pos[0] - ref.object_pose[0, :3], [-rel[1], rel[0], rel[2]])
    aug = augment(ref, np.random.default_rng(0))
    assert np.abs(aug.object_pose[0, :2] - ref.object_pose[0, :2]).max() <= 0.02


# ---------------------------------------------------------------- DexYCB reader on a tiny real-layout tree

SERIAL = "836212060125"


def write_dexycb(root, name="20200709-subject-01/20200709_141754", ycb_ids=(4, 1), grasp=0, frames=30,
                 tilt=0.0, missing_hand=(0, 1)):
    """A DexYCB tree with known geometry: the world is a camera-like frame, the table is the apriltag."""
    seq = root / name
    (seq / SERIAL).mkdir(parents=True)
    T_world_tag = np.eye(4)
    T_world_tag[:3, :3] = Rotation.from_euler("x", 2.0).as_matrix()  # the master camera looks down
    T_world_tag[:3, 3] = [0.1, 0.2, 0.9]
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = Rotation.from_euler("yz", [0.2, 0.4]).as_matrix()
    T_world_cam[:3, 3] = [-0.3, 0.1, 0.2]
    calib = root / "calibration" / "extrinsics_20200702_151821"
    calib.mkdir(parents=True, exist_ok=True)
    (calib / "extrinsics.yml").write_text(yaml.safe_dump(dict(extrinsics={
        SERIAL: T_world_cam[:3].reshape(-1).tolist(), "apriltag": T_world_tag[:3].reshape(-1).tolist()})))
    (seq / "meta.yml").write_text(yaml.safe_dump(dict(
        serials=[SERIAL], num_frames=frames, ycb_ids=list(ycb_ids), ycb_grasp_ind=grasp, mano_sides=["right"],
        mano_calib=["mano_20200709_140042_subject-01_right"], extrinsics="20200702_151821")))
    T_cam_table = np.linalg.inv(T_world_cam) @ T_world_tag
    truth = []
    for f in range(frames):
        # in the table frame: the object (centre 5.15 cm up for the soup can) and a hand moving in x
        obj = np.eye(4)
        obj[:3, :3] = Rotation.from_euler("xz", [tilt, 0.3]).as_matrix()
        obj[:3, 3] = [0.2, 0.1, 0.0515 + max(0, f - 20) * 0.01]
        hand = right_hand_keypoints(Rotation.from_euler("y", np.pi / 2).as_matrix(), np.array([0.05 + 0.004 * f, 0.1, 0.3]))
        truth.append((hand, obj))
        joint = (hand @ T_cam_table[:3, :3].T + T_cam_table[:3, 3])[None]
        if f in missing_hand:
            joint = -np.ones((1, 21, 3))
        pose_y = np.stack([(T_cam_table @ obj)[:3], np.eye(4)[:3]])
        np.savez(seq / SERIAL / f"labels_{f:06d}.npz", joint_3d=joint, pose_y=pose_y,
                 seg=np.zeros((4, 4), np.uint8), pose_m=np.zeros((1, 51)), joint_2d=np.zeros((1, 21, 2)))
    return seq, truth


def test_dexycb_reader_recovers_known_geometry(tmp_path):
    seq, truth = write_dexycb(tmp_path)
    assert dexycb.find_sequences(tmp_path, "005_tomato_soup_can") == [seq]
    assert dexycb.find_sequences(tmp_path, "002_master_chef_can") == []  # present but not the grasped one
    ref = dexycb.load_sequence(seq, tmp_path, "005_tomato_soup_can")
    assert ref.source == "dexycb" and ref.provenance["frames_with_hand"] == 28
    # frames 2..29 have a hand: 27/25 s resampled at 20 Hz gives 22 steps
    assert len(ref) == 22
    # the object starts on the nominal placement with its bottom on the table
    assert np.allclose(ref.object_pose[0, :3], [NOMINAL_OBJECT_POS[0], NOMINAL_OBJECT_POS[1], 0.0], atol=1e-6)
    shift = ref.object_pose[0, :3] - (truth[2][1][:3, 3] - [0, 0, 0.0515])
    # the wrist keypoint at 20 Hz step k is the truth at time 2/25 + k/20 (linear motion: exact)
    for k in (0, 7, 21):
        t = 2 / 25 + k / 20
        expected = np.array([0.05 + 0.004 * t * 25, 0.1, 0.3]) + shift
        assert np.allclose(ref.human_wrist[k, :3], expected, atol=1e-6)
    # the object's yaw survives (0.3 rad about z in the table frame) and the hand mapping is consistent
    assert yaw_of(ref.object_pose[0, 3:]) == pytest.approx(0.3, abs=1e-6)
    pos, rot, rel = human_to_robot(ref.human_wrist[:, :3], Rotation.from_quat(ref.human_wrist[:, 3:], scalar_first=True).as_matrix(),
                                   ref.human_tips, HUMAN_TO_ALLEGRO)  # the DexYCB default: the calibrated human-to-Allegro map
    assert np.allclose(rel, ref.robot_tips_rel, atol=1e-6)
    refs = dexycb.load_references(tmp_path, "005_tomato_soup_can")
    assert len(refs) == 1


def test_dexycb_rejects_unsuitable_placements_and_reports_bad_files(tmp_path, caplog):
    seq, _ = write_dexycb(tmp_path, tilt=0.8)
    with caplog.at_level(logging.INFO):
        assert dexycb.load_sequence(seq, tmp_path, "005_tomato_soup_can") is None
    assert "tilted" in caplog.text
    # malformed files: the error names the file and the key
    (seq / SERIAL / "labels_000005.npz").unlink()
    with pytest.raises(dexycb.DexYCBFormatError, match="labels_000005.npz: file not found"):
        dexycb.load_sequence(seq, tmp_path, "005_tomato_soup_can")
    meta = yaml.safe_load((seq / "meta.yml").read_text())
    meta.pop("extrinsics")
    (seq / "meta.yml").write_text(yaml.safe_dump(meta))
    with pytest.raises(dexycb.DexYCBFormatError, match="meta.yml: missing key 'extrinsics'"):
        dexycb.load_sequence(seq, tmp_path, "005_tomato_soup_can")
    seq2, _ = write_dexycb(tmp_path, name="20200709-subject-01/20200709_150000")
    np.savez(seq2 / SERIAL / "labels_000003.npz", joint_3d=np.zeros((21, 3)), pose_y=np.zeros((2, 3, 4)))
    with pytest.raises(dexycb.DexYCBFormatError, match="labels_000003.npz: key 'joint_3d' has shape"):
        dexycb.load_sequence(seq2, tmp_path, "005_tomato_soup_can")
    with pytest.raises(ValueError, match="not a DexYCB object"):
        dexycb.find_sequences(tmp_path, "blue_mug")
