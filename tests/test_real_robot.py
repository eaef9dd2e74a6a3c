"""The real-robot stack on the digital twin: calibration, observation parity with the simulator, the
deployment loop with a real checkpoint and its log, every safety mechanism under an injected fault, the
trial protocol's resume and Table 1, and the ManiSkill real-agent view of the rig."""

import json
import signal
import threading

import numpy as np
import pytest
import torch

from unidex_bench.agents.panda_allegro import ARM_JOINTS, HAND_JOINTS
from unidex_bench.evaluation.policy import Policy
from unidex_bench.real.clock import VirtualClock
from unidex_bench.real.consistency import twin_calibration
from unidex_bench.real.loop import DeploymentLoop, LoopConfig, StopSignal, check_deployable
from unidex_bench.real.observation import REST_WRIST_QUATERNION, ObservationBuilder
from unidex_bench.real.protocol import (
    HARDWARE_SEED_BASE, HardwareSession, TwinOperator, hardware_table, placement_schedule, write_hardware_table,
)
from unidex_bench.real.safety import SafetyConfig
from unidex_bench.real.tactile import CalibrationError, TactileCalibration, calibrate
from unidex_bench.real.trial_log import read_trial_log
from unidex_bench.real.twin import DigitalTwin, TwinSensors
from unidex_bench.runs.records import RecordsMismatch, load_records
from unidex_bench.utils.rotations import matrix_to_rotation_6d, quaternion_to_matrix

OBJECT = "005_tomato_soup_can"
CHECKPOINT = "assets/checkpoints/act_pcd_contact_cpu"
START_Q = None


@pytest.fixture(scope="module")
def twin():
    clock = VirtualClock()
    sim = DigitalTwin(clock, TwinSensors.ideal(), object_id=OBJECT)
    sim.rig().connect()
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def calibration(twin):
    return twin_calibration(twin, twin.clock)


@pytest.fixture
def rig(twin):
    twin.camera.frozen = False
    twin.tactile.dead = False
    twin.reset(OBJECT, 123)
    rig = twin.rig()
    rig.connect()
    return rig


class HoldStill(Policy):
    """A deployable policy that asks for the pose the robot started the trial in (21-D targets from the
    first observation's proprioception), with hooks to inject faults at a chosen tick."""

    name = "hold_still"
    obs_mode = "visuotactile"
    control_mode = "pd_wrist_fingertip_target"
    action_dim = 21

    def __init__(self, fault=None, at: int = 3):
        self.fault, self.at = fault, at

    def reset(self, num_envs, keys=None):
        self.t, self.target = 0, None

    def act(self, obs):
        p = np.asarray(obs["proprio"])[0]
        if self.target is None:
            R = quaternion_to_matrix(torch.as_tensor(p[26:30]).double())
            tips = (p[30:42].reshape(4, 3) - p[23:26]) @ R.numpy()
            self.target = np.concatenate([p[23:26], matrix_to_rotation_6d(R).numpy(), tips.reshape(-1)])[None]
        action = self.target.copy()
        if self.fault is not None and self.t >= self.at:
            action = self.fault(self, action)
        self.t += 1
        return action


def make_loop(rig, twin, calibration, policy, steps=20, **safety):
    observer = ObservationBuilder(rig.camera_calibration, calibration)
    cfg = LoopConfig(max_steps=steps, safety=SafetyConfig(**dict(dict(policy_timeout_s=60.0), **safety)))
    return DeploymentLoop(rig, policy, observer, twin.clock, cfg)


# ------------------------------------------------------------------ calibration
def test_calibration_end_to_end(twin, calibration, tmp_path):
    model = twin.tactile.model
    # the routine finds each sensor's count at 1.0 N: baseline + gain x 1 N
    assert np.allclose(calibration.thresholds, np.add(model.baselines, model.gains), atol=1.0)
    assert np.allclose(calibration.baselines, model.baselines, atol=1.0)
    assert calibration.date and calibration.sensor_ids == twin.tactile.sensor_ids
    path = calibration.save(tmp_path / "tactile.json")
    again = TactileCalibration.load(path)
    assert again.thresholds == calibration.thresholds
    # a finger's bit: any of its sensors above its own threshold, i.e. pad force above 1.0 N
    counts = np.round(np.add(model.baselines, np.multiply(model.gains, [0.5, 1.2, 0.99, 3.0])))
    assert again.bits(counts).tolist() == [0, 1, 0, 1]


def test_calibration_refuses_an_unloaded_sensor(twin):
    twin.physics = False
    try:
        def operator(message):  # never puts the weight on the index sensor
            if message.startswith("Apply") and "index" not in message:
                twin.tactile.apply_load([s in message for s in twin.tactile.sensor_ids].index(True), 1.0)
            else:
                twin.tactile.release()

        with pytest.raises(CalibrationError, match="index-0"):
            calibrate(twin.tactile, twin.clock, operator, seconds=1.0, baseline_seconds=0.5, progress=lambda _: None)
    finally:
        twin.tactile.release()
        twin.physics = True


def test_calibration_for_other_sensors_is_refused(twin, calibration):
    other = TactileCalibration(["a", "b", "c", "d"], [0, 1, 2, 3], calibration.thresholds, calibration.baselines,
                               calibration.noise)
    with pytest.raises(CalibrationError, match="recalibrate"):
        other.check_sensors(twin.tactile)


# ------------------------------------------------------------------ the observation on hardware
def test_hardware_observation_matches_the_simulator(rig, twin, calibration):
    observer = ObservationBuilder(rig.camera_calibration, calibration)
    ro = observer.build(rig.arm.get_state(), rig.hand.get_state(), rig.camera.latest(), rig.tactile.read())
    task = twin.task
    sim_proprio = task.agent.proprioception_vector()[0].numpy()
    assert np.abs(ro.obs["proprio"][0] - sim_proprio).max() < 1e-5  # FK vs link poses, quaternion sign too
    assert float(ro.obs["proprio"][0, 26:30] @ REST_WRIST_QUATERNION) > 0.99
    sim_points = task.camera_points()[0]
    points = observer.camera_points(rig.camera.latest())
    assert points.shape == sim_points.shape and np.abs(points - sim_points).max() < 1e-6
    assert ro.obs["pcd"].shape == (1, 512, 6) and ro.obs["contact"].shape == (1, 4)
    assert np.array_equal(ro.obs["pcd"][0, -4:, :3], ro.tips_world.astype(np.float32))


def test_twin_places_objects_as_the_evaluator_and_agrees_on_joint_order(twin):
    from unidex_bench.agents.robot_description import build_robot_description, joint_limits
    from unidex_bench.real.agent import SIM_JOINT_ORDER
    from unidex_bench.tasks.grasp_lift import NOMINAL_OBJECT_XY, placement_from_seed

    twin.reset(OBJECT, 987_654_321)
    dx, dy, _ = placement_from_seed(987_654_321)
    p = twin.task.init_obj_pos[0].numpy()
    assert np.allclose(p[:2], [NOMINAL_OBJECT_XY[0] + dx, NOMINAL_OBJECT_XY[1] + dy], atol=1e-6)
    robot = twin.agent.robot
    assert [j.name for j in robot.get_active_joints()] == SIM_JOINT_ORDER
    lower, upper = joint_limits(build_robot_description().urdf.read_text(), SIM_JOINT_ORDER)
    limits = robot.get_qlimits()[0].numpy()
    assert np.allclose(limits[:, 0], lower, atol=1e-5) and np.allclose(limits[:, 1], upper, atol=1e-5)


def test_real_agent_view_of_the_rig(rig, twin):
    from unidex_bench.real.agent import PandaAllegroRealAgent

    agent = PandaAllegroRealAgent(rig)
    assert torch.allclose(agent.get_qpos(), twin.agent.robot.get_qpos().float(), atol=1e-6)
    q = agent.get_qpos()[0].numpy() + 0.01
    agent.set_target_qpos(q)
    assert np.allclose(np.concatenate([twin.arm.target, twin.hand.target]), q[agent._from_sim], atol=1e-6)
    depth = agent.get_sensor_data()["depth_camera"]["depth"]
    assert depth.dtype == torch.int16 and depth.shape == (1, 120, 160, 1)
    params = agent.get_sensor_params()["depth_camera"]
    assert params["intrinsic_cv"].shape == (1, 3, 3) and params["extrinsic_cv"].shape == (1, 3, 4)


def test_only_deployable_policies_run_on_the_robot():
    from unidex_bench.evaluation.policy import ReferenceReplayPolicy

    with pytest.raises(ValueError, match="21-D"):
        check_deployable(ReferenceReplayPolicy())
    state = HoldStill()
    state.obs_mode = "state_baseline"
    with pytest.raises(ValueError, match="ground-truth pose"):
        check_deployable(state)


# ------------------------------------------------------------------ the loop and its log
def test_loop_runs_a_real_checkpoint_and_logs_every_tick(rig, twin, calibration, tmp_path):
    from unidex_bench.evaluation.submission import load_policy

    policy = load_policy(CHECKPOINT)
    loop = make_loop(rig, twin, calibration, policy, steps=12)
    result = loop.run_trial(tmp_path / "trial.h5", meta=dict(placement="test"), seed=5)
    assert result.stop_reason is None and result.steps == 12 and twin.steps == 12
    log = read_trial_log(tmp_path / "trial.h5")
    assert log["complete"] and log["outcome"]["steps"] == 12 and log["meta"]["placement"] == "test"
    assert log["meta"]["policy"]["name"] == policy.name
    steps = log["steps"]
    for key in ("t", "arm_q", "hand_q", "action", "target_ik", "target_sent", "tactile_counts", "contact_bits",
                "cloud", "chunk", "tick_ms", "policy_ms", "frame_age_ms"):
        assert len(steps[key]) == 12, key
    assert steps["chunk"].shape == (12, 30, 21) and steps["cloud"].shape[1:] == (132, 6)
    assert np.allclose(np.diff(steps["t"]), 0.05)  # the virtual clock's 20 Hz
    # the loop sent what the safety filter passed, and the twin's drives got it (the hand keeps it in the hold)
    assert np.allclose(steps["target_sent"][-1][7:], twin.hand.target)
    assert twin.arm.held and twin.hand.held  # the robot holds at the end of a run, for the operator's judgement


def test_hold_still_policy_keeps_the_robot_still(rig, twin, calibration):
    q0 = np.concatenate([rig.arm.get_state().position, rig.hand.get_state().position])
    result = make_loop(rig, twin, calibration, HoldStill(), steps=20).run_trial()
    q1 = np.concatenate([rig.arm.get_state().position, rig.hand.get_state().position])
    assert result.stop_reason is None and result.rejected_ticks == 0
    assert np.abs(q1 - q0)[:7].max() < 0.02


# ------------------------------------------------------------------ safety under injected faults
def _faulty_run(rig, twin, calibration, fault, steps=30, **safety):
    policy = HoldStill(fault)
    result = make_loop(rig, twin, calibration, policy, steps=steps, **safety).run_trial()
    assert twin.arm.held and twin.hand.held, "the robot must hold after a stop"
    return result


def test_stale_frame_holds_the_robot(rig, twin, calibration):
    def freeze(policy, action):
        twin.camera.frozen = True
        return action

    result = _faulty_run(rig, twin, calibration, freeze)
    assert result.stop_reason == "stale_frame" and "ms old" in result.stop_detail


def test_tactile_dropout_holds_the_robot(rig, twin, calibration):
    def unplug(policy, action):
        twin.tactile.dead = True
        return action

    result = _faulty_run(rig, twin, calibration, unplug)
    assert result.stop_reason == "tactile_dropout"


def test_overrun_holds_the_robot(rig, twin, calibration):
    def slow(policy, action):
        twin.clock.advance(0.1)  # the policy took two periods
        return action

    policy = HoldStill(slow)
    loop = make_loop(rig, twin, calibration, policy, steps=30)
    result = loop.run_trial()
    # the late tick's target is never sent: the check runs again after the policy call
    assert result.stop_reason == "overrun" and result.steps == 3 and twin.arm.held


def test_nan_targets_are_never_sent(rig, twin, calibration):
    q0 = np.concatenate([twin.arm.target, twin.hand.target])

    def nan(policy, action):
        return action * np.nan

    result = _faulty_run(rig, twin, calibration, nan, max_rejected_ticks=5)
    assert result.stop_reason == "rejected_targets" and result.rejected_ticks == 5
    # every target sent after the fault was the last safe one: the robot held still
    assert np.abs(np.concatenate([twin.arm.target, twin.hand.target]) - q0).max() < 0.02


def test_out_of_workspace_targets_are_rejected(rig, twin, calibration):
    def dive(policy, action):
        action = action.copy()
        action[0, 2] = -0.5  # the wrist 0.5 m below the table top
        return action

    result = _faulty_run(rig, twin, calibration, dive, steps=120)
    assert result.stop_reason == "rejected_targets" and "workspace" in result.stop_detail
    tips_z = twin.agent.tip_positions[0, :, 2].numpy()
    assert tips_z.min() > -0.03  # never deep into the table


def test_a_rejected_dive_brakes_within_the_caps_and_stops_inside_the_box(rig, twin, calibration, tmp_path):
    def dive(policy, action):
        action = action.copy()
        action[0, 2] = -0.5
        return action

    loop = make_loop(rig, twin, calibration, HoldStill(dive), steps=120)
    result = loop.run_trial(tmp_path / "dive.h5")
    assert result.stop_reason == "rejected_targets"
    sent = read_trial_log(tmp_path / "dive.h5")["steps"]["target_sent"]
    steps = np.diff(sent, axis=0)
    cfg = SafetyConfig()
    caps = np.r_[cfg.arm_max_step, [cfg.hand_max_step] * 16]
    changes = np.r_[cfg.arm_max_step_change, [cfg.hand_max_step_change] * 16]
    assert (np.abs(steps) <= caps + 1e-9).all()
    assert (np.abs(np.diff(steps, axis=0)) <= changes + 1e-9).all()  # braked, never stopped in one tick
    np.testing.assert_allclose(steps[-3:], 0.0, atol=1e-6)  # and it stands
    assert twin.agent.tip_positions[0, :, 2].numpy().min() > -0.02


def test_hung_policy_holds_the_robot(rig, twin, calibration):
    release = threading.Event()

    def hang(policy, action):
        release.wait(30)
        return action

    loop = make_loop(rig, twin, calibration, HoldStill(hang), steps=30, policy_timeout_s=0.3)
    try:
        result = loop.run_trial()
        assert result.stop_reason == "policy_timeout" and twin.arm.held and twin.hand.held
        # the abandoned call would write into the next run's policy state: the loop refuses to start one
        again = loop.run_trial()
        assert again.stop_reason == "policy_timeout" and "still busy" in again.stop_detail and again.steps == 0
    finally:
        release.set()
    loop.policy.fault = None
    assert loop.run_trial().stop_reason is None  # once the call has returned, runs go on


def test_operator_stop_and_ctrl_c_hold_the_robot(rig, twin, calibration):
    stop = StopSignal()
    policy = HoldStill(lambda p, a: (stop.set("operator stop (keyboard)"), a)[1])
    loop = make_loop(rig, twin, calibration, policy, steps=20)
    loop.stop = stop
    assert loop.run_trial().stop_reason == "operator_stop" and twin.arm.held
    policy.fault = None
    assert loop.run_trial().stop_reason is None  # a stop belongs to its run: the next one runs

    twin.reset(OBJECT, 124)
    result = _faulty_run(rig, twin, calibration, lambda p, a: (signal.raise_signal(signal.SIGINT), a)[1])
    assert result.stop_reason == "operator_stop" and "Ctrl-C" in result.stop_detail


# ------------------------------------------------------------------ the trial protocol
def test_schedule_is_seeded_shared_and_blind():
    a = placement_schedule([OBJECT, "025_mug"], 10, ["pcd_only", "pcd_contact"], schedule_seed=3)
    assert a == placement_schedule([OBJECT, "025_mug"], 10, ["pcd_contact", "pcd_only"], schedule_seed=3)
    assert all(sorted(p.order) == ["pcd_contact", "pcd_only"] for p in a)
    assert {p.order[0] for p in a} == {"pcd_contact", "pcd_only"}  # the order is randomized
    assert all(HARDWARE_SEED_BASE <= p.seed < 2**32 for p in a) and len({p.seed for p in a}) == 20
    assert all(abs(p.dx) <= 0.15 and abs(p.dy) <= 0.15 and abs(p.yaw) <= np.radians(15) for p in a)
    with pytest.raises(ValueError, match="unknown object"):
        placement_schedule(["no_such_object"], 2, ["a"])


def test_console_input_answers_prompts_and_stops_runs(capsys):
    import queue

    from unidex_bench.real.loop import ConsoleInput

    lines: queue.Queue = queue.Queue()
    stream = iter(lines.get, None)
    stop = StopSignal()
    console = ConsoleInput(stop, stream)
    lines.put("y\n")
    assert console.input("Reset? ") == "y" and "Reset? " in capsys.readouterr().out
    with stop.during_run():
        lines.put("maybe\n")  # typed during a run: dropped, never answers a later prompt
        lines.put("s\n")
        for _ in range(200):
            if stop.is_set():
                break
            threading.Event().wait(0.01)
    assert stop.is_set() and "keyboard" in stop.reason
    lines.put("n\n")
    assert console.input() == "n"


def test_terminal_prompts_never_name_the_policy():
    from unidex_bench.real.loop import TrialResult
    from unidex_bench.real.protocol import TerminalOperator

    shown = []
    answers = iter(["", "n", "2", ""])
    operator = TerminalOperator(input_fn=lambda p: (shown.append(p), next(answers))[1], print_fn=shown.append)
    placement = placement_schedule([OBJECT], 1, ["pcd_only", "pcd_contact"])[0]
    operator.place(placement, 1, 2)
    verdict = operator.judge(placement, TrialResult(steps=10, stop_reason="policy_error",
                                                    stop_detail="pcd_only crashed: ValueError"))
    assert verdict == dict(success=False, failure="slip", note="")
    assert not any("pcd_only" in m or "pcd_contact" in m for m in shown)


class InterruptingOperator(TwinOperator):
    def __init__(self, twin, interrupt_at):
        super().__init__(twin)
        self.placed, self.interrupt_at = 0, interrupt_at

    def place(self, placement, run, runs):
        self.placed += 1
        if self.placed == self.interrupt_at:
            raise KeyboardInterrupt
        super().place(placement, run, runs)


def test_trial_protocol_resumes_after_an_interruption(twin, calibration, tmp_path):
    from unidex_bench.agents.panda_allegro import REST_ARM_QPOS, REST_HAND_QPOS

    rig = twin.rig()
    observer = ObservationBuilder(rig.camera_calibration, calibration)
    policies = {"still": HoldStill(), "still_too": HoldStill()}
    schedule = placement_schedule([OBJECT], 2, sorted(policies), schedule_seed=1)
    cfg = LoopConfig(max_steps=8, safety=SafetyConfig(policy_timeout_s=60.0))

    def session(operator, schedule=schedule):
        return HardwareSession(tmp_path, policies, rig, twin.clock, observer, operator, schedule,
                               (REST_ARM_QPOS, REST_HAND_QPOS), cfg)

    with pytest.raises(KeyboardInterrupt):
        session(InterruptingOperator(twin, interrupt_at=3)).run(progress=False)
    assert len(load_records(tmp_path / "records.jsonl")) == 2
    done = session(TwinOperator(twin)).run(progress=False)
    assert sorted(done) == sorted(f"{OBJECT}/{i}/{lab}" for i in range(2) for lab in policies)
    lines = (tmp_path / "records.jsonl").read_text().splitlines()
    assert len(lines) == 4 and all((tmp_path / json.loads(l)["log"]).is_file() for l in lines)
    assert all("_run" in json.loads(l)["log"] and "still" not in json.loads(l)["log"] for l in lines)  # blind names
    other = placement_schedule([OBJECT], 2, sorted(policies), schedule_seed=2)
    with pytest.raises(RecordsMismatch, match="schedule"):
        session(TwinOperator(twin), other).run(progress=False)


def test_table_1_from_records(tmp_path):
    records = []
    outcomes = {"021_bleach_cleanser": ([1] * 10, [1] * 9 + [0]), "008_pudding_box": ([1, 1] + [0] * 8, [1] * 6 + [0] * 4),
                "blue_mug": ([0] * 10, [1, 1] + [0] * 8)}
    for obj, (a, b) in outcomes.items():
        for i in range(10):
            for lab, s in (("PCD Only", a[i]), ("PCD+Contact", b[i])):
                records.append(dict(key=f"{obj}/{i}/{lab}", object_id=obj, index=i, policy=lab, success=bool(s),
                                    failure=None if s else "slip"))
    table = hardware_table(records, labels=["PCD Only", "PCD+Contact"])
    layout = table["layout"].set_index(["Category", "Object"])
    assert layout.loc[("Seen", "021_bleach_cleanser"), "PCD Only"] == "10/10"
    assert layout.loc[("Seen", "008_pudding_box"), "PCD+Contact"] == "6/10"
    assert layout.loc[("Seen", "Average"), "PCD Only"] == "60.0%"  # 12/20 pooled
    assert layout.loc[("Unseen", "Average"), "PCD+Contact"] == "20.0%"
    assert layout.loc[("Overall", "Average"), "PCD+Contact"] == "56.7%"  # 17/30
    p = table["paired"]
    # discordant placements: bleach #9 only PCD Only; pudding #2-5 and mug #0-1 only PCD+Contact
    assert p["only"] == {"PCD Only": 1, "PCD+Contact": 6} and p["pairs"] == 30
    assert p["p_value"] == pytest.approx(0.125)
    rows = table["intervals"].set_index("Row")
    assert rows.loc["Overall", "PCD Only 95% CI"] == "[24.6, 57.7]"  # Wilson, 12/30
    paths = write_hardware_table(table, tmp_path / "table_1")
    assert "McNemar" in paths[0].read_text() and paths[1].is_file()


def test_cli_check_and_table_on_the_twin(tmp_path, capsys):
    from unidex_bench.cli import main

    assert main(["hardware", "check", "--twin", "--seconds", "0.5"]) == 0
    assert "check passed" in capsys.readouterr().out
    records = tmp_path / "session"
    records.mkdir()
    (records / "records.jsonl").write_text("\n".join(json.dumps(dict(
        key=f"{OBJECT}/{i}/{lab}", object_id=OBJECT, index=i, policy=lab, success=i % 2 == 0, failure=None))
        for i in range(4) for lab in ("a", "b")) + "\n")
    assert main(["hardware", "table", str(records)]) == 0
    assert "2/4" in capsys.readouterr().out
    assert main(["hardware", "trial", "--twin", "--policy", "random"]) == 2  # LABEL=SPEC required
    assert main(["hardware", "trial", "--rig", "rig.json", "--policy", "a=b", "--twin-simulation-bounds"]) == 2
    assert "digital twin (--twin) only" in capsys.readouterr().err


def test_consistency_check_compares_placement_by_placement(tmp_path):
    from unidex_bench.real.consistency import consistency_check

    result = consistency_check(HoldStill(), "tests:HoldStill", [OBJECT], 1, tmp_path, settings=("ideal", "batch1", "jitter"),
                               workers=1, progress=False)
    summary = result["summary"]
    # a policy that never moves fails the same way on every path
    assert summary["ideal"]["differ"] == 0 and summary["jitter"]["differ"] == 0 and summary["ideal"]["differ_from_batch1"] == 0
    assert summary["simulator"]["successes"] == 0
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["code_commit"] and min(run["settings"]["ideal"]["safety"]["arm_max_step"]) > 1e6
    assert (tmp_path / "comparison.csv").read_text().count("\n") == 2
    assert len(load_records(tmp_path / "records" / "twin_ideal.jsonl")) == 1


@pytest.mark.parametrize("folder, settings", [
    ("leaderboards/hardware_twin", ("ideal", "sensors", "hardware_safety", "batch1", "jitter")),
    ("leaderboards/hardware_twin/task_version_4", ("ideal", "hardware_safety")),
    ("leaderboards/hardware_twin/task_version_4/retrained", ("ideal", "hardware_safety")),
    ("leaderboards/hardware_twin/task_version_4/retrained/braking_safety", ("ideal", "hardware_safety")),
])
def test_published_consistency_numbers_follow_from_their_records(folder, settings):
    from pathlib import Path

    folder = Path(folder)
    run = json.loads((folder / "run.json").read_text())
    sim = load_records(folder / "records" / "simulator.jsonl")
    files = {k: v for k, v in {"ideal": "twin_ideal", "sensors": "twin_sensors", "hardware_safety": "twin_hardware_safety",
             "batch1": "simulator_batch1", "jitter": "simulator_jitter"}.items() if k in settings}
    if "task" in run and run["task"]["version"] >= 4:
        # shaped targets: under the hardware safety defaults no run stops and no cap binds
        safe = load_records(folder / "records" / "twin_hardware_safety.jsonl").values()
        assert not any(r["stop_reason"] for r in safe) and not any(r["limited_ticks"] or r["rejected_ticks"] for r in safe)
        assert run["summary"]["hardware_safety"]["stops"] == {}
    assert len(sim) == 30 and run["summary"]["simulator"]["successes"] == sum(r["success_once"] for r in sim.values())
    for setting, name in files.items():
        recs = load_records(folder / "records" / f"{name}.jsonl")
        assert sorted(recs) == sorted(sim)
        differ = sorted(k for k in sim if recs[k]["success_once"] != sim[k]["success_once"])
        assert run["summary"][setting]["differ"] == len(differ)
        assert sorted(run["summary"][setting]["differing"]) == differ
        assert run["summary"][setting]["twin_successes"] == sum(r["success_once"] for r in recs.values())
    # the policy is the shipped checkpoint, or the one published in this folder or the folder above it
    assert run["code_dirty"] is False and run["policy"]["spec"] in (
        CHECKPOINT, str(folder / "checkpoint"), str(folder.parent / "checkpoint"))
