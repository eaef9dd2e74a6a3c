"""The human-hand references (synthesized-v2 and -v3): the hand model, the retargeting path, the grasp
families, the error model and the reachability check."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from unidex_bench.objects.specs import OBJECTS, SEEN_OBJECTS, UNSEEN_OBJECTS
from unidex_bench.references import human_grasps as hg
from unidex_bench.references.human_hand import FINGERS, HandShape, pose_hand, solve_finger
from unidex_bench.references.reference import ARRAYS
from unidex_bench.references.retarget import TIP_KEYPOINTS, human_to_robot, human_wrist_frame, matrix_from_wxyz
from unidex_bench.references.sets import DEFAULT_REFERENCE_SET, SET_CARD, resolve_reference_set
from unidex_bench.references.synthesize import REFERENCES_PER_OBJECT
from unidex_bench.tasks.grasp_lift import PLACEMENT_XY, PLACEMENT_YAW

OBJ = "005_tomato_soup_can"
ROOT = Path(__file__).resolve().parents[1]


def test_fingers_reach_their_tips_and_refuse_what_a_hand_cannot():
    shape = HandShape(1.0)
    tips = np.array([[0.05, 0.06, 0.03], [0.10, 0.05, 0.03], [0.11, 0.05, 0.0], [0.10, 0.05, -0.02]])
    kp, feasible = pose_hand(shape, tips)
    assert feasible
    np.testing.assert_allclose(kp[list(TIP_KEYPOINTS)], tips, atol=1e-9)
    # segment lengths are kept between the joints the solver placed
    for finger in FINGERS:
        first = dict(thumb=1, index=5, middle=9, ring=13, little=17)[finger]
        lengths = np.linalg.norm(np.diff(kp[first:first + 4], axis=0), axis=-1)
        np.testing.assert_allclose(lengths[:2], shape.segments(finger)[:2], atol=1e-6)
    _, ok = solve_finger(shape, "index", shape.base("index") + [0.2, 0.0, 0.0])  # beyond the finger's length
    assert not ok
    # batched solves agree with single ones
    batch, ok_batch = pose_hand(shape, np.stack([tips, tips]))
    np.testing.assert_allclose(batch[1], kp)
    assert ok_batch.all()


def test_the_wrist_frame_of_the_posed_hand_is_the_hand_frame():
    shape = HandShape(0.95)
    tips = np.array([[0.05, 0.06, 0.03], [0.10, 0.05, 0.03], [0.11, 0.05, 0.0], [0.10, 0.05, -0.02]])
    kp, _ = pose_hand(shape, tips)
    R = hg.hand_rotation(math.radians(60), math.radians(20))
    world = kp @ R.T + [0.1, 0.2, 0.3]
    pos, rot = human_wrist_frame(world[None])
    np.testing.assert_allclose(pos[0], [0.1, 0.2, 0.3], atol=1e-9)
    np.testing.assert_allclose(rot[0], R, atol=1e-9)


def test_the_reach_check_covers_the_task_placement_range():
    assert hg.REACH_CHECK_PLACEMENT == (PLACEMENT_XY, PLACEMENT_YAW)


def test_every_seen_object_has_families_and_its_references_use_them():
    for object_id in SEEN_OBJECTS:
        families = hg.families_of(object_id)
        assert families, object_id
        # the five references cycle through the families, so every family appears
        names = {families[i % len(families)].name for i in range(5)}
        assert names == {f.name for f in families}
    multi = [o for o in SEEN_OBJECTS if len(hg.families_of(o)) >= 2]
    assert len(multi) >= 8  # the flat pudding box and the lying drill have one family each


def test_every_unseen_object_gets_references_of_its_default_families():
    for object_id in UNSEEN_OBJECTS:  # the wide coffee can too, whose span needs a wider hand
        refs = hg.default_references(object_id)
        families = [f.name for f in hg.families_of(object_id)]
        assert [r.provenance["family"] for r in refs] == [families[i % len(families)] for i in range(5)]


@pytest.fixture(scope="module")
def soup_references():
    return hg.default_references(OBJ), hg.clean_references(OBJ)


def test_references_go_through_the_retargeting_of_dexycb(soup_references):
    refs, _ = soup_references
    for ref in refs:
        pos, quat = ref.human_wrist[:, :3], ref.human_wrist[:, 3:]
        robot_pos, robot_rot, rel = human_to_robot(pos, matrix_from_wxyz(quat), ref.human_tips, hg.HUMAN_TO_ALLEGRO)
        np.testing.assert_allclose(robot_pos, ref.robot_wrist_pos, atol=1e-6)
        np.testing.assert_allclose(rel, ref.robot_tips_rel, atol=1e-6)
        assert ref.provenance["retarget"]["mount_offset"] != (0.0, 0.0, 0.0)
        assert ref.source == "synthesized" and ref.provenance["version"] == hg.GENERATOR_VERSION


def test_references_are_seeded_and_their_families_vary(soup_references):
    refs, clean = soup_references
    again = hg.human_reference(OBJ, 1, 0)
    np.testing.assert_array_equal(again.robot_wrist_pos, refs[1].robot_wrist_pos)
    assert len({r.provenance["family"] for r in refs}) >= 2
    other_seed = hg.human_reference(OBJ, 1, 1)
    assert not np.allclose(other_seed.robot_wrist_pos, refs[1].robot_wrist_pos)
    # the clean reference is the same grasp without the error model
    for noisy, plain in zip(refs, clean):
        assert noisy.provenance["grasp"] == plain.provenance["grasp"]
        assert plain.provenance["errors"] is None and plain.provenance["lift"] == hg.CLEAN_LIFT
        assert not np.allclose(noisy.robot_wrist_pos, plain.robot_wrist_pos)


def test_errors_stay_within_their_caps(soup_references):
    refs, clean = soup_references
    e = hg.ErrorModel()
    for noisy, plain in zip(refs, clean):
        lift = noisy.provenance["lift"]
        assert e.lift[0] <= lift <= e.lift[1]
        # the wrist bias is a rigid offset of the hand: the wrist keypoint moves by at most the cap
        # (plus the tip noise's effect on the palm frame, which is nil: the palm keypoints are rigid)
        before_lift = noisy.provenance["phase_starts"]["close"]
        shift = np.linalg.norm(noisy.human_wrist[:before_lift, :3] - plain.human_wrist[:before_lift, :3], axis=-1)
        assert shift.max() <= e.wrist_pos_cap + 1e-9
        offsets = np.asarray(noisy.provenance["errors"]["closing_offset"])
        assert ((offsets >= e.closing_offset[0]) & (offsets <= e.closing_offset[1])).all()


def test_references_are_reachable_by_the_controller_ik(soup_references):
    refs, _ = soup_references
    for ref in refs:
        err = ref.provenance["reach_ik_error"]
        assert err["wrist_pos"] < hg.MAX_WRIST_ERROR[0] and err["tips"] < hg.MAX_TIP_ERROR


def test_a_grip_a_half_turn_from_rest_is_reached_along_the_arm_motion_and_tracked():
    """The drill's grip: the hand comes from the resting wrist along the arm's joint motion, without
    jumps, to the grasp, lifts it aside, and the controller's IK tracks it across the placement range."""
    drill = "035_power_drill"
    (family,) = hg.families_of(drill)
    assert family.reach == "arm"
    ref = hg.human_reference(drill, 0, clean=True)
    start_pos, start_rot = hg._rest_human_wrist(hg.HUMAN_TO_ALLEGRO)
    np.testing.assert_allclose(ref.human_wrist[0, :3], start_pos, atol=1e-6)
    np.testing.assert_allclose(matrix_from_wxyz(ref.human_wrist[0, 3:]), start_rot, atol=1e-6)
    steps = np.linalg.norm(np.diff(ref.robot_wrist_pos, axis=0), axis=-1)
    assert steps.max() < 0.03  # m per control step: a smooth reach, no jump where it meets the approach
    phases = ref.provenance["phase_starts"]
    aside = ref.robot_wrist_pos[phases["hold"], 1] - ref.robot_wrist_pos[phases["lift"], 1]
    assert family.lift_sideways[0] - 1e-3 <= aside <= family.lift_sideways[1] + 1e-3
    assert ref.provenance["reach"] == "arm"
    tracked = ref.provenance["reach_ik_error"]
    assert tracked["placements_tracked"] >= hg.ARM_REACH_MIN_FRACTION and tracked["wrist_pos"] < hg.MAX_WRIST_ERROR[0]
    # the noisy reference of the same draw keeps its arm reach and timing
    noisy = hg.human_reference(drill, 0)
    assert noisy.provenance["timing_s"] == ref.provenance["timing_s"]
    assert noisy.provenance["timing_s"]["reach"] > 1.4  # longer than a straight reach: the arm turns the hand


def test_the_picture_grid_shows_every_reference(soup_references, tmp_path):
    from unidex_bench.references.figures import grasp_step, plot_reference_grid
    from unidex_bench.references.synthesize import synthesize_reference

    refs, _ = soup_references
    v1 = synthesize_reference(OBJ, 0)  # a set without human keypoints still plots its robot targets
    assert grasp_step(refs[0]) == refs[0].provenance["phase_starts"]["lift"]
    assert 0 < grasp_step(v1) < len(v1)
    out = plot_reference_grid({OBJ: [*refs[:2], v1]}, tmp_path / "grid.png", title="test")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _assert_close_tree(a, b, where: str, atol: float = 1.1e-5) -> None:
    """Equal structure and strings; floats within 1e-5 (relative) or ``atol`` (absolute: the provenance
    rounds to 5 decimals, so a last-bit difference can flip one rounding by 1e-5). The IK's residual errors (``*ik_error*``, a reachability diagnostic) within 2e-4: its
    iterations end at a slightly different point on another CPU (0.07 mrad measured), far inside the
    reachability thresholds, while the references they belong to agree within 1e-6."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _assert_close_tree(a[k], b[k], f"{where}.{k}", max(atol, 2e-4) if "ik_error" in str(k) else atol)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close_tree(x, y, f"{where}[{i}]", atol)
    elif isinstance(a, float) and isinstance(b, (int, float)) and not isinstance(b, bool):
        assert a == pytest.approx(b, rel=1e-5, abs=atol), where
    else:
        assert a == b, where


def test_the_shipped_default_set_is_what_its_generator_makes():
    """``assets/references/synthesized-v3`` holds seed 0 of the default set, read without generating it (no
    Open3D, no IK): it must stay what the generator makes. Rewrite it with ``unidex-bench references
    build --set synthesized-v3 --out assets/references/synthesized-v3``."""
    refs = resolve_reference_set(DEFAULT_REFERENCE_SET)
    assert refs.id == "synthesized-v3" and refs.shipped is not None
    for object_id in OBJECTS:
        for i in range(REFERENCES_PER_OBJECT):  # read from the files, not generated in their absence
            assert all((refs.shipped / f"{object_id}_{i}{ext}").is_file() for ext in (".npz", ".json")), object_id
        shipped, made = refs.pool(object_id), refs.generate(object_id)
        assert len(shipped) == len(made) == REFERENCES_PER_OBJECT, object_id
        for i, (a, b) in enumerate(zip(shipped, made)):
            # within 1 um and 1e-6: the generator's float32 arithmetic (numpy's and Open3D's vector paths)
            # differs in its last bit between CPU models (6e-8 measured between an Intel Xeon and an AMD EPYC)
            for name in ARRAYS:
                np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-6,
                                           err_msg=f"{object_id}_{i}: {name}")
            _assert_close_tree(a.provenance, json.loads(json.dumps(b.provenance)), f"{object_id}_{i}: provenance")
    # the card beside the files names the set, its hash over them, the generator and its parameters
    card = json.loads((refs.shipped / SET_CARD).read_text())
    assert card["id"] == "synthesized-v3" and card["version"] == 3 and not card["clean"]
    assert card["sha256"] == refs.info(OBJECTS)["sha256"] and card["objects"] == {o: 5 for o in OBJECTS}
    assert card["parameters"] == json.loads(json.dumps(hg.generator_parameters(3)))


def test_v3_is_v2_but_for_the_wood_blocks_oblique_grasps_held_closer():
    # v2 is still generated as published. On the CPU model that published it, that is the hash its soup-can
    # specialist's checkpoint recorded. The last bits of its float64 arrays (and so the hash) depend on the
    # CPU, so on another model its arrays are checked against the shipped v3 files (v2 rounded to float32)
    published = json.loads((ROOT / "assets/checkpoints/specialist_005_tomato_soup_can_v2_u100/config.json").read_text())
    if resolve_reference_set("synthesized-v2").info([OBJ]) != published["reference_set"]:
        shipped_v3 = resolve_reference_set("synthesized-v3").pool(OBJ)
        for v2, v3 in zip(hg.default_references(OBJ, version=2), shipped_v3, strict=True):
            for n in ARRAYS:
                np.testing.assert_allclose(getattr(v2, n).astype(np.float32), getattr(v3, n), rtol=0, atol=1e-6)
    for object_id in (OBJ, "036_wood_block"):
        for v2, v3 in zip(hg.default_references(object_id, version=2), hg.default_references(object_id, version=3)):
            changed = object_id == "036_wood_block" and v3.provenance["family"] == "oblique"
            # elsewhere v3 is v2 rounded to float32, exactly
            same = all(np.array_equal(getattr(v2, n).astype(np.float32).astype(np.float64), getattr(v3, n)) for n in ARRAYS)
            assert same is not changed, (object_id, v3.provenance["index"])
            assert v3.provenance["version"] == 3 and v2.provenance["version"] == 2
            if changed:
                gap2, gap3 = v2.provenance["grasp"]["palm_gap"], v3.provenance["grasp"]["palm_gap"]
                assert gap3 <= 0.015 and gap3 < gap2
