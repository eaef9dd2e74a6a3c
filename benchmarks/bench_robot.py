"""Control steps/s of panda_allegro under pd_wrist_fingertip_target (IK included) against ManiSkill's
RotateSingleObjectInHandLevel0-v1, measured in the same run, plus the IK time per control step.

Targets (issue "Foundation"): ratio >= 1.5x; arm + hand IK <= 2 ms per control step on one core.
Run: .venv/bin/python benchmarks/bench_robot.py [--steps 400]
"""

from __future__ import annotations

import argparse
import math
import time

import gymnasium as gym
import numpy as np
import torch

import mani_skill.envs  # noqa: F401
import unidex_bench  # noqa: F401


def steps_per_second(env, actions: list, warmup: int = 20) -> float:
    """Control steps/s over ``actions`` after ``warmup`` untimed steps."""
    for a in actions[:warmup]:
        env.step(a)
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    return len(actions) / (time.perf_counter() - t)


def bench_reference(steps: int) -> float:
    env = gym.make("RotateSingleObjectInHandLevel0-v1", num_envs=1, obs_mode="state")
    env.reset(seed=0)
    env.action_space.seed(0)
    rate = steps_per_second(env, [env.action_space.sample() for _ in range(steps)])
    env.close()
    return rate


def moving_targets(agent, steps: int, fingers: bool = True) -> list:
    """A moving 21-D target: the wrist circles 5 cm; with ``fingers`` the fingers open and close 2 cm."""
    start = agent.current_target()[0]
    targets = []
    for i in range(steps):
        a = start.clone()
        phase = 2 * math.pi * i / 100
        a[0] += 0.05 * math.cos(phase) - 0.05
        a[1] += 0.05 * math.sin(phase)
        if fingers:
            tips = a[9:].reshape(4, 3)
            tips[1:, 0] += 0.01 * (1 - math.cos(phase))
            a[9:] = tips.reshape(-1)
        targets.append(a.numpy())
    return targets


def bench_ours(steps: int) -> tuple[float, float]:
    env = gym.make("UniDexRobotTable-v1", num_envs=1, obs_mode="state", control_mode="pd_wrist_fingertip_target")
    env.reset(seed=0)
    ctrl = env.unwrapped.agent.controller
    targets = moving_targets(env.unwrapped.agent, steps)
    ik_time = 0.0
    solve = ctrl.solve

    def timed_solve(*args, **kw):
        nonlocal ik_time
        t0 = time.perf_counter()
        out = solve(*args, **kw)
        ik_time += time.perf_counter() - t0
        return out

    ctrl.solve = timed_solve
    rate = steps_per_second(env, targets)
    timed_steps = len(targets) + 20  # the warm-up steps solve IK too
    env.close()
    return rate, ik_time / timed_steps * 1e3


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400)
    args = parser.parse_args()
    torch.set_num_threads(1)  # one core, as the targets are stated
    ref = bench_reference(args.steps)
    ours, ik_ms = bench_ours(args.steps)
    print(f"RotateSingleObjectInHandLevel0-v1 (reference): {ref:8.1f} control steps/s")
    print(f"UniDexRobotTable-v1 pd_wrist_fingertip_target: {ours:8.1f} control steps/s")
    print(f"ratio ours/reference: {ours / ref:.2f}x  (target >= 1.5x)")
    print(f"arm + hand IK per control step: {ik_ms:.3f} ms  (target <= 2 ms)")


if __name__ == "__main__":
    main()
