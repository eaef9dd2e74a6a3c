"""The main job on the embedded defaults: scripted task-space rollouts, a reference replayed and corrected.

1. The robot alone drives `pd_wrist_fingertip_target` through a short script (move and turn the wrist,
   curl the fingers, press the fingertips on the table, lift) and prints how well each phase was
   tracked, the IK time and the contact bits.
2. Reference replay on `UniDexGraspLift-005_tomato_soup_can-v1`: the zero residual follows the
   episode's HOI reference of the default set; it prints each phase's lift height, hold time, contact
   bits and whether the task has succeeded yet. The same episode again with the published soup-can
   residual specialist correcting the reference.
Each saves a picture. `run_main_job` then builds the synthesized references and evaluates reference
replay, random and the shipped visuo-tactile ACT generalist (PCD+Contact) on the seeded protocol, with
tables and a leaderboard page.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from unidex_bench.agents.panda_allegro import FINGER_NAMES
from unidex_bench.evaluation.protocol import trial_key
from unidex_bench.paths import REPO_ROOT
from unidex_bench.utils.rotations import euler_to_matrix, matrix_to_rotation_6d, rotation_6d_to_matrix, rotation_angle


# A curled hand: each finger flexed at its three flexion joints, the thumb rotated in to oppose them.
CURLED_HAND_QPOS = torch.tensor([0.0, 0.6, 0.6, 0.6] * 3 + [1.2, 0.3, 0.4, 0.4])


def _script(agent, start: torch.Tensor) -> list[tuple[str, torch.Tensor, int]]:
    R0 = rotation_6d_to_matrix(start[3:9])
    moved = start.clone()
    moved[:3] += torch.tensor([0.08, 0.05, 0.0])
    R1 = R0 @ euler_to_matrix(torch.tensor([0.0, 0.0, math.radians(30)]))
    moved[3:9] = matrix_to_rotation_6d(R1)
    curled = moved.clone()
    # fingertip targets from FK of the curled hand: the fingertip IK must find that pose again
    curled[9:] = agent.kinematics.tips_in_wrist(CURLED_HAND_QPOS[None])[0].reshape(-1).float()
    press = moved.clone()
    lowest_tip = float(agent.tip_positions[0, :, 2].min())  # the fingers point down
    press[2] = start[2] - lowest_tip  # lower the open hand until its longest finger presses the table
    return [("hold", start, 10), ("move+turn", moved, 25), ("curl", curled, 20), ("open", moved, 15),
            ("press table", press, 25), ("lift", moved, 15)]


def _frame(env) -> np.ndarray:
    """The render camera's picture; the renderer runs on the CPU through Mesa lavapipe without a GPU."""
    frame = env.render()
    return frame[0].cpu().numpy() if isinstance(frame, torch.Tensor) else np.asarray(frame)[0]


# The grasp episode's seed: one whose mapped human reference does not lift the soup can under the current
# task version and which the shipped specialist corrects (under task version 4, seeds 1, 5, 8 and 11 of
# 0-11; the specialist, trained under version 3, lifts 11 of those 12 where replay lifts 7).
DEMO_SEED = 1


def run_demo(out: Path, seed: int = DEMO_SEED, render: bool = True) -> dict:
    import unidex_bench  # noqa: F401  (registers the agent and the scene)

    out.mkdir(parents=True, exist_ok=True)
    kwargs = dict(num_envs=1)
    if render:
        kwargs.update(render_mode="rgb_array", render_backend="cpu")
    env = gym.make("UniDexRobotTable-v1", **kwargs)
    env.reset(seed=seed)
    agent = env.unwrapped.agent
    ctrl = agent.controller
    results, frames = [], []
    print(f"panda_allegro: {int(agent.robot.dof[0])} joints, control mode {agent.control_mode}, "
          f"{ctrl.single_action_space.shape[0]}-D action")
    print(f"{'phase':<12} {'steps':>5} {'wrist mm':>9} {'wrist deg':>9} {'tip mm':>7} {'IK ms':>6}  contact bits "
          f"({'/'.join(FINGER_NAMES)})")
    for name, target, steps in _script(agent, agent.current_target()[0]):
        ik_time = 0.0
        for _ in range(steps):
            t = time.perf_counter()
            ctrl.solve(target[None].double(), ctrl._ik_qpos)  # timed separately: the step repeats it
            ik_time += time.perf_counter() - t
            env.step(target.numpy())
        now = agent.current_target()[0]
        wrist_mm = float((now[:3] - target[:3]).norm()) * 1e3
        wrist_deg = math.degrees(float(rotation_angle(rotation_6d_to_matrix(now[3:9]), rotation_6d_to_matrix(target[3:9]))))
        tip_mm = float((now[9:].reshape(4, 3) - target[9:].reshape(4, 3)).norm(dim=-1).max()) * 1e3
        bits = agent.contact_sensor.bits()[0].int().tolist()
        row = dict(phase=name, steps=steps, wrist_mm=wrist_mm, wrist_deg=wrist_deg, tip_mm=tip_mm,
                   ik_ms=ik_time / steps * 1e3, contact=bits)
        results.append(row)
        print(f"{name:<12} {steps:>5} {wrist_mm:>9.1f} {wrist_deg:>9.2f} {tip_mm:>7.1f} {row['ik_ms']:>6.2f}  {bits}")
        if render:
            frames.append(_frame(env))
    if render:
        from PIL import Image

        rows = [np.concatenate(frames[i : i + 3], axis=1) for i in range(0, len(frames), 3)]
        Image.fromarray(np.concatenate(rows, axis=0).astype(np.uint8)).save(out / "robot.png")
        print(f"saved {out / 'robot.png'} (the end of each phase, left to right, top to bottom)")
    env.close()
    grasp = run_grasp_demo(out, seed=seed, render=render)
    # mapped human references often fail on the robot: the residual specialist exists to correct them
    from unidex_bench.evaluation.submission import load_policy

    corrected = run_grasp_demo(out, seed=seed, render=render, policy=load_policy(str(SHIPPED_SPECIALIST)),
                               label="the published residual specialist", image="grasp_lift_specialist.png")
    return dict(phases=results, grasp=grasp, specialist=corrected)


# A small visuo-tactile ACT (PCD+Contact) trained at the cpu scale, weights in float16 (see its config.json)
SHIPPED_GENERALIST = REPO_ROOT / "assets" / "checkpoints" / "act_pcd_contact_cpu"
# The soup-can residual specialist trained on synthesized-v2, whose soup-can references the default set keeps
# (published in leaderboards/specialists/005_tomato_soup_can_v2/, its checkpoint shipped here)
SHIPPED_SPECIALIST = REPO_ROOT / "assets" / "checkpoints" / "specialist_005_tomato_soup_can_v2_u100"


def run_main_job(out: Path, seeds: int = 1, trials: int = 10, objects=None, workers: int = 2, render: bool = True,
                 grasp_seed: int | None = None):
    """The main job on the embedded defaults: the robot script, the synthesized references, then reference
    replay and random (the floor) on the seeded protocol (smoke scale by default; flags scale it to the
    full 5 seeds x 100 trials), the per-object tables and the leaderboard page and plot."""
    from unidex_bench.references.sets import DEFAULT_REFERENCE_SET, write_reference_set

    run_demo(out, seed=DEMO_SEED if grasp_seed is None else grasp_seed, render=render)
    print()
    print(write_reference_set(DEFAULT_REFERENCE_SET, out / "references"))
    board = out / "leaderboard"
    tables = {}
    from unidex_bench.evaluation.run import run_evaluation

    for policy in ("reference_replay", "random"):
        tables[policy] = run_evaluation(policy, objects, seeds, trials, workers, board)
    # the shipped generalist (visuo-tactile ACT, PCD+Contact), on the objects it was trained on
    trained_on = json.loads((SHIPPED_GENERALIST / "config.json").read_text())["training"]["dataset"]["objects"]
    mine = [o for o in (objects or trained_on) if o in trained_on] or trained_on
    # the default run name ends in the evaluation's identity hash: a new shipped checkpoint is a new run
    tables["act_pcd_contact"] = run_evaluation(str(SHIPPED_GENERALIST), mine, seeds, trials, workers, board)
    from unidex_bench.leaderboards.board import rebuild

    rebuild(board)
    print(f"\nleaderboard page: {board / 'index.html'} (plot {board / 'success.png'})")
    return tables


def run_grasp_demo(out: Path, seed: int = 0, render: bool = True, object_id: str = "005_tomato_soup_can",
                   policy=None, label: str = "reference replay", image: str = "grasp_lift.png") -> list:
    """One episode of a task on the default references, phase by phase (approach, pre-shape, close,
    lift, hold): reference replay (the zero residual in pd_wrist_fingertip_residual follows the
    episode's HOI reference) or a residual ``policy`` correcting it."""
    kwargs = dict(obs_mode="state", control_mode="pd_wrist_fingertip_residual", reconfiguration_freq=1)
    if render:
        kwargs.update(render_mode="rgb_array", render_backend="cpu")
    env = gym.make(f"UniDexGraspLift-{object_id}-v1", **kwargs)
    obs, _ = env.reset(seed=seed)
    if policy is not None:
        policy.reset(1, [trial_key(b"demo", seed)])  # a key, never the seed (protocol version 3)
    u = env.unwrapped
    ref = u._reference_pools[object_id][int(u.ref_index[0])]
    starts = ref.provenance["phase_starts"]
    ends = dict(zip(starts, list(starts.values())[1:] + [200]))
    print(f"\nUniDexGraspLift-{object_id}-v1, seed {seed}, reference {int(u.ref_index[0])} of {u.reference_set.id} "
          f"({ref.provenance.get('family', 'top')} grasp): {label}")
    print(f"{'phase':<10} {'steps':>5} {'lift m':>7} {'held steps':>10} {'succeeded':>9}  contact bits")
    rows, frames, zero, succeeded = [], [], torch.zeros(18), False
    for name, end in ends.items():
        steps = end - int(u.elapsed_steps[0])
        for _ in range(steps):
            action = zero if policy is None else torch.as_tensor(policy.act(obs.numpy()))
            obs, _, _, _, info = env.step(action)
            succeeded |= bool(info["success"][0])  # lifted 0.20 m and held 3 s, at any step so far
        row = dict(phase=name, lift=float(info["lift_height"][0]), held=int(info["hold_steps"][0]),
                   success=succeeded, contact=u.contact_bits[0].int().tolist())
        rows.append(row)
        print(f"{name:<10} {steps:>5} {row['lift']:>7.3f} {row['held']:>10} {str(succeeded):>9}  {row['contact']}")
        if render:
            frames.append(_frame(env))
    if render:
        from PIL import Image

        Image.fromarray(np.concatenate(frames, axis=1).astype(np.uint8)).save(out / image)
        print(f"saved {out / image}")
    env.close()
    return rows
