"""The joint-target shaper (``agents.target_shaping``) and the shaped controllers of task version 4.

The shaper is checked against ``ruckig`` (a time-optimal, jerk-limited trajectory generator) on random
steps: within the limits at every substep, no overshoot, the same arrival to within two substeps and the
same path to within one substep's travel. The controllers are checked on PhysX's own joint velocities
under random actions in every control mode of the agent."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from unidex_bench.agents.target_shaping import (
    ALLEGRO_LIMITS, PANDA_LIMITS, ROBOT_LIMITS, SHAPING_FRACTION, JointLimits, TargetShaper, braking_velocity,
    shape_step, shaping_limits,
)

DT = 0.01  # the physics substep the simulator shapes at
OBJ = "005_tomato_soup_can"


def _ruckig_profile(p0, target, limits: JointLimits, steps: int) -> np.ndarray:
    from ruckig import InputParameter, OutputParameter, Ruckig, Synchronization

    n = len(p0)
    otg, inp, out = Ruckig(n, DT), InputParameter(n), OutputParameter(n)
    inp.current_position, inp.current_velocity, inp.current_acceleration = list(p0), [0.0] * n, [0.0] * n
    inp.target_position, inp.target_velocity, inp.target_acceleration = list(target), [0.0] * n, [0.0] * n
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(limits.velocity), list(limits.acceleration), list(limits.jerk)
    inp.synchronization = Synchronization.No  # each joint on its own, as the shaper (and limitRate) shape them
    path = []
    for _ in range(steps):
        otg.update(inp, out)
        path.append(out.new_position)
        out.pass_to_input(inp)
    return np.asarray(path)


def test_shaped_steps_stay_in_the_limits_land_without_overshoot_and_follow_ruckig():
    limits, steps = shaping_limits(), 250
    vmax, amax, jmax = (np.asarray(getattr(limits, k)) for k in ("velocity", "acceleration", "jerk"))
    rng = np.random.default_rng(0)
    for trial in range(40):
        p0 = rng.uniform(-1.0, 1.0, 23)
        target = p0 + rng.uniform(-1.5, 1.5, 23) * rng.random(23) ** 2  # long moves and short ones
        shaper = TargetShaper(limits, DT)
        shaper.reset(p0[None])
        positions, velocities, accelerations = [], [], []
        for _ in range(steps):
            p, v = shaper.step(target[None])
            positions.append(p[0].copy()), velocities.append(v[0].copy()), accelerations.append(shaper.acceleration[0].copy())
        P, V, A = np.asarray(positions), np.asarray(velocities), np.asarray(accelerations)
        assert (np.abs(V) <= vmax + 1e-9).all() and (np.abs(A) <= amax + 1e-9).all()
        jerk = np.abs(np.diff(np.vstack([np.zeros(23), A]), axis=0)) / DT
        assert (jerk <= jmax * (1 + 1e-9)).all()
        direction = np.sign(target - p0)
        assert ((P - target) * direction).max() < 1e-12, "a stop overshot its target"
        assert np.array_equal(P[-1], target) and not V[-1].any(), "the shaper did not land exactly, at rest"
        oracle = _ruckig_profile(p0, target, limits, steps)
        arrived = np.argmax(np.abs(P - target) < 1e-9, axis=0)
        arrived_oracle = np.argmax(np.abs(oracle - target) < 1e-9, axis=0)
        assert (np.abs(arrived - arrived_oracle) <= 2).all(), f"trial {trial}: not time-optimal to two substeps"
        assert (np.abs(P - oracle) <= vmax * DT + 1e-9).all(), f"trial {trial}: off ruckig's path by over a substep"


def test_braking_velocity_is_the_exact_discrete_stop():
    """From the speed it returns, falling by a x dt a substep, the joint covers exactly the distance."""
    a, dt = 15.0, DT
    for d in [0.0, 1e-5, a * dt * dt, 0.0123, 0.5, 2.0]:
        v, covered = float(braking_velocity(np.float64(d), a, dt)), 0.0
        while v > 1e-12:
            covered += v * dt
            v -= a * dt
        assert covered == pytest.approx(d, abs=1e-12)


def test_numpy_and_torch_shape_alike_and_rows_independently():
    limits = shaping_limits()
    rng = np.random.default_rng(1)
    start, target = rng.uniform(-1, 1, (3, 23)), rng.uniform(-1, 1, (3, 23))
    batched = TargetShaper(limits, DT, num_envs=3)
    batched.reset(start)
    on_torch = TargetShaper(limits, DT, num_envs=3, device="cpu")
    on_torch.reset(start)
    singles = [TargetShaper(limits, DT) for _ in range(3)]
    for i, s in enumerate(singles):
        s.reset(start[i][None])
    for _ in range(60):
        p, _ = batched.step(target)
        pt, _ = on_torch.step(target)
        for i, s in enumerate(singles):
            assert np.array_equal(s.step(target[i][None])[0][0], p[i])  # a sub-scene's motion is its own
        assert np.abs(pt.numpy() - p).max() < 1e-4  # float32 on torch, float64 in numpy
    plan_p, plan_v = batched.plan(target, 5)
    assert plan_p.shape == (5, 3, 23) and plan_v.shape == (5, 3, 23)
    # shape_step itself on tensors: the same law
    out = shape_step(*(torch.as_tensor(x) for x in (start, np.zeros((3, 23)), np.zeros((3, 23)), target)),
                     *(torch.as_tensor(getattr(limits, k), dtype=torch.float64) for k in ("velocity", "acceleration", "jerk")), DT)
    ref = shape_step(start, np.zeros((3, 23)), np.zeros((3, 23)), target,
                     *(np.asarray(getattr(limits, k)) for k in ("velocity", "acceleration", "jerk")), DT)
    for a, b in zip(out, ref):
        assert np.allclose(a.numpy(), b, atol=1e-12)


def test_a_steadily_moving_stream_of_targets_is_followed_at_a_steady_speed():
    """20 Hz targets moving at 1 rad/s: the first-order hold between them keeps the shaped joint at that
    speed through every substep, where shaping each step's target alone stops and starts every step."""
    limits, speed, period = shaping_limits(), 1.0, 5 * DT
    held, alone = TargetShaper(limits, DT), TargetShaper(limits, DT)
    held.reset(np.zeros((1, 23))), alone.reset(np.zeros((1, 23)))
    held_v, alone_v = [], []
    for k in range(1, 41):
        target = np.full((1, 23), speed * period * k)
        held_v.append(held.plan(target, 5)[1][:, 0])
        alone_v.append(np.stack([alone.step(target)[1][0].copy() for _ in range(5)]))
    steady_held, steady_alone = np.concatenate(held_v[20:]), np.concatenate(alone_v[20:])
    assert np.abs(steady_held - speed).max() < 0.02 * speed
    assert np.abs(steady_alone - speed).max() > 0.3 * speed  # the stop-and-go it replaces
    # it still lands on a held target exactly, at rest
    for _ in range(20):
        p, v = held.plan(target, 5)
    assert np.array_equal(p[-1], target) and not v[-1].any()


def test_limits_are_the_published_ones_and_bad_limits_are_refused():
    assert PANDA_LIMITS.velocity == (2.175,) * 4 + (2.61,) * 3
    assert PANDA_LIMITS.acceleration == (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)
    assert PANDA_LIMITS.jerk == (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)
    assert len(ALLEGRO_LIMITS) == 16 and len(ROBOT_LIMITS) == 23
    assert shaping_limits().velocity[0] == pytest.approx(SHAPING_FRACTION * 2.175)
    # at the simulator's substep the jerk limits never bind before the acceleration limits do
    assert all(j * DT >= 2 * a for j, a in zip(ROBOT_LIMITS.jerk, ROBOT_LIMITS.acceleration))
    with pytest.raises(ValueError, match="positive"):
        JointLimits((1.0,), (0.0,), (1.0,))
    with pytest.raises(ValueError, match="one velocity"):
        JointLimits((1.0, 1.0), (1.0,), (1.0,))


def _random_actions(env, mode: str, rng, steps: int):
    agent, space = env.unwrapped.agent, env.action_space
    for _ in range(steps):
        if mode == "pd_wrist_fingertip_target":  # near the robot, where IK has solutions to move to fast
            scale = np.r_[[0.3] * 3, [1.0] * 6, [0.1] * 12]
            yield np.clip(agent.current_target().numpy()[0] + rng.uniform(-1, 1, 21) * scale, space.low, space.high)
        else:
            yield rng.uniform(space.low, space.high).astype(np.float32)


def _measured_speeds(task_version: int, mode: str, steps: int):
    """PhysX's joint speeds / the robot's limits at every substep, and which substeps were free motion."""
    from unidex_bench.tasks.joint_speeds import JointSpeedMonitor

    env = gym.make("UniDexGraspLift-v1", object_ids=[OBJ], obs_mode="none", control_mode=mode, render_backend="none",
                   task_version=task_version, reward_mode="none")
    try:
        env.reset(seed=3)
        monitor = JointSpeedMonitor(env.unwrapped)
        for action in _random_actions(env, mode, np.random.default_rng(0), steps):
            env.step(action)
        return monitor.of_limit(), monitor.free_motion()
    finally:
        env.close()


@pytest.mark.parametrize("mode", ["pd_joint_pos", "pd_joint_delta_pos", "pd_wrist_fingertip_target",
                                  "pd_wrist_fingertip_residual"])
def test_measured_joint_speeds_stay_within_five_percent_of_the_limits_in_every_control_mode(mode):
    """Task version 4, random actions: every joint at every substep in which no robot link touches
    anything. A link struck by the object, the table or another finger is moved by the contact (an arm
    joint jumps to 1.3x its limit for a substep when a fingertip strikes the can at the shaped speed), and
    PhysX's velocity of a link in contact carries its solver's correction (fingers read 10-60 rad/s for a
    substep while their positions move at the shaped speed), and a struck finger keeps the impact's speed
    for a few substeps after the contact ends: free motion is the substeps with no robot contact in the
    two control steps (10 substeps) before them either (a finger struck at 2.9x its limit still
    moves at 1.1x six substeps after the contact ends). The shaper bounds the drives, not impacts."""
    speeds, free = _measured_speeds(4, mode, steps=30)
    assert free.sum() >= 40  # enough free motion to judge by
    assert speeds[free, :7].max() <= 1.05, f"an arm joint at {speeds[free, :7].max():.2f} x its limit"
    assert speeds[free, 7:].max() <= 1.05, f"a hand joint at {speeds[free, 7:].max():.2f} x its limit"


def test_task_version_3_is_unshaped_and_breaks_the_limits():
    """The same random actions in version 3 (targets straight to the drives) drive the arm far past its
    limits: what version 4 exists to stop."""
    speeds, free = _measured_speeds(3, "pd_joint_pos", steps=10)
    assert speeds[free, :7].max() > 3.0
    with pytest.raises(ValueError, match="task_version"):
        gym.make("UniDexGraspLift-v1", object_ids=[OBJ], task_version=2)


@pytest.mark.parametrize("folder", ["leaderboards/task_versions", "leaderboards/task_versions/specialists"])
def test_published_task_version_numbers_follow_from_their_records(folder):
    """Each published run's per-object successes are its records' count, its run file names the task
    version its name says, and the two replay runs are the same trials under versions 3 and 4."""
    import json
    from pathlib import Path

    from unidex_bench.runs.records import load_records

    runs = sorted(Path(folder, "runs").glob("*.json"))
    assert runs
    for path in runs:
        run = json.loads(path.read_text())
        records = load_records(Path(folder, "records", f"{run['run']}.jsonl"))
        assert run["config"]["task"]["version"] == int(run["run"].rsplit("_v", 1)[1])
        assert run["code_dirty"] is False
        for row in run["per_object"]:
            mine = [r for r in records.values() if r["object_id"] == row["object_id"]]
            assert len(mine) == row["trials"] == 100 and sum(r["success_once"] for r in mine) == row["successes"]
    if folder == "leaderboards/task_versions":
        v3, v4 = (load_records(Path(folder, "records", f"replay_v{v}.jsonl")) for v in (3, 4))
        assert sorted(v3) == sorted(v4) and all(v3[k]["seed"] == v4[k]["seed"] for k in v3)
        compare = json.loads(Path(folder, "compare_v3_v4.json").read_text())
        assert compare["task_versions"] == [3, 4]
