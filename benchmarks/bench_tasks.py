"""Task speed, in one run:
- control steps/s of UniDexGraspLift with state observations against ManiSkill's
  RotateSingleObjectInHandLevel0-v1 (target >= 1.5x);
- the cost of the `visuotactile` observation (ray-cast depth, FPS, labels) against ManiSkill's own
  obs_mode="pointcloud" on the same scene (target <= 5 ms per env step on one core, >= 5x faster).
Run: .venv/bin/python benchmarks/bench_tasks.py [--steps 300] [--object 005_tomato_soup_can]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

import unidex_bench  # noqa: F401
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_robot import bench_reference, moving_targets, steps_per_second  # noqa: E402  (shared with bench_robot)


def bench_state(task: str, steps: int) -> float:
    env = gym.make(task, obs_mode="state")
    env.reset(seed=0)
    rate = steps_per_second(env, moving_targets(env.unwrapped.agent, steps, fingers=False))
    env.close()
    return rate


def bench_obs(task: str, obs_mode: str, steps: int, **kw) -> float:
    """Milliseconds per observation, each taken after a control step (so poses and contacts change)."""
    env = gym.make(task, obs_mode=obs_mode, **kw)
    env.reset(seed=0)
    u = env.unwrapped
    targets = moving_targets(u.agent, steps, fingers=False)
    for a in targets[:5]:
        env.step(a)
    total = 0.0
    for a in targets:
        u.agent.set_action(torch.as_tensor(a[None]))
        for _ in range(u._sim_steps_per_control):
            u.scene.step()
        u._after_control_step()
        t = time.perf_counter()
        u.get_obs()
        total += time.perf_counter() - t
    env.close()
    return total / steps * 1e3


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--object", default="005_tomato_soup_can")
    args = parser.parse_args()
    torch.set_num_threads(1)
    task = f"UniDexGraspLift-{args.object}-v1"
    ref = bench_reference(args.steps)
    ours = bench_state(task, args.steps)
    print(f"RotateSingleObjectInHandLevel0-v1 (reference): {ref:8.1f} control steps/s")
    print(f"{task} state obs:      {ours:8.1f} control steps/s")
    print(f"ratio ours/reference: {ours / ref:.2f}x  (target >= 1.5x)")
    vt = bench_obs(task, "visuotactile", args.steps)
    pc = bench_obs(task, "pointcloud", max(20, args.steps // 10), render_backend="cpu")
    print(f"visuotactile observation (ray-cast):        {vt:7.2f} ms per env step  (target <= 5 ms)")
    print(f"ManiSkill obs_mode='pointcloud' (reference): {pc:7.2f} ms per env step")
    print(f"ratio reference/visuotactile: {pc / vt:.1f}x faster  (target >= 5x)")


if __name__ == "__main__":
    main()
