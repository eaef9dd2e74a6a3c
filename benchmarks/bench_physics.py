"""Physics settings: grasp stability and speed of the scripted top grasp under two contact offsets.

For each setting, every seen object is grasped by `unidex_bench.references.scripted_grasp` on a few seeds;
the script prints the lift-and-hold success and control steps/s, so the task's physics choice
(100 Hz simulation, 20 Hz control, 5 mm contact offset) is measured against ManiSkill's default offset
(2 cm) in the same run.
Run: .venv/bin/python benchmarks/bench_physics.py [--seeds 2]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch

import unidex_bench  # noqa: F401
from unidex_bench.objects.specs import SEEN_OBJECTS
from unidex_bench.references.scripted_grasp import run_top_grasp


def measure(contact_offset: float, seeds: int) -> tuple[dict, float]:
    results, steps, elapsed = {}, 0, 0.0
    for object_id in SEEN_OBJECTS:
        env = gym.make(f"UniDexGraspLift-{object_id}-v1", obs_mode="state",
                       sim_config=dict(scene_config=dict(contact_offset=contact_offset)))
        wins = 0
        for seed in range(seeds):
            t = time.perf_counter()
            info = run_top_grasp(env, seed)
            elapsed += time.perf_counter() - t
            steps += int(env.unwrapped.elapsed_steps[0])
            wins += int(info["success"].item())
        results[object_id] = wins
        env.close()
    return results, steps / elapsed


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = {}
    for offset in (0.005, 0.02):
        rows[offset] = measure(offset, args.seeds)
    print(f"{'object':<24}" + "".join(f"  offset {o * 1000:.0f} mm" for o in rows))
    for object_id in SEEN_OBJECTS:
        print(f"{object_id:<24}" + "".join(f"  {rows[o][0][object_id]:>5}/{args.seeds:<6}" for o in rows))
    for o, (res, rate) in rows.items():
        print(f"contact offset {o * 1000:.0f} mm: {sum(res.values())}/{len(res) * args.seeds} lifted and held, "
              f"{rate:.0f} control steps/s")
    print(f"speed ratio 5 mm / 20 mm: {rows[0.005][1] / rows[0.02][1]:.2f}x")


if __name__ == "__main__":
    main()
