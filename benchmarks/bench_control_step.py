"""The task's control step, this checkout against a reference commit, in one run on this machine.

What a control step of ``UniDexGraspLift`` costs in the shape evaluations and collection run it: the
soup can, state observations, ``pd_wrist_fingertip_residual`` with a zero residual (reference replay),
no reward, no renderer, one process. Each path runs in a fresh interpreter and times every step of
``--episodes`` full episodes (resets excluded), and the part of it spent in the scene's physics step
(``scene.step``: PhysX's own five substeps; the controllers' per-substep work, where version 4's shaping
runs, is outside it, in ``before_simulation_step``). With ``sim_freq``, substeps and PhysX's settings
unchanged, that share is a floor: reference / (v4's physics) is the most any faster controller, IK or
observation code could reach, and the script prints it beside the goal.

Paths, alternated for ``--rounds`` rounds (this host's speed drifts by tens of percent within minutes;
a round runs every path once, back to back), each ratio judged on the median of the rounds':
- ``reference``: ``REFERENCE_COMMIT``'s code (``git archive`` into a temporary folder), task version 3;
- ``v3``: this checkout, ``task_version=3`` (targets straight to the drives);
- ``v4``: this checkout, ``task_version=4`` (the current task: shaped targets).
Printed per round and as medians: ms per step and its physics share for each path, and
reference / v4 (the goal for a faster step: >= 1.5x, with ``sim_freq``, substeps and PhysX's solver
settings unchanged) and v3 / v4 (what shaping itself costs).

    .venv/bin/python benchmarks/bench_control_step.py [--rounds 5] [--episodes 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import _median, reference_tree  # noqa: E402  (shared with bench_pipeline)

REFERENCE_COMMIT = "7ad746b"  # the last commit of task version 3
OBJECT = "005_tomato_soup_can"

# Runs in the path's own interpreter; ``TASK_KWARGS`` is filled in per path.
TIMER = r"""
import json, time
import numpy as np, gymnasium as gym, torch
import unidex_bench
torch.set_num_threads(1)
env = gym.make("UniDexGraspLift-v1", object_ids=[OBJECT], obs_mode="state", reward_mode="none",
               control_mode="pd_wrist_fingertip_residual", render_backend="none", reconfiguration_freq=1,
               **TASK_KWARGS)
u = env.unwrapped
physics = [0.0]

def timed(scene_step):
    def timed_scene_step():
        t = time.perf_counter()
        scene_step()
        physics[0] += time.perf_counter() - t
    return timed_scene_step

zero = np.zeros(env.action_space.shape, np.float32)
total, steps, successes = 0.0, 0, 0
for seed in SEEDS:
    env.reset(seed=seed)
    u.scene.step = timed(u.scene.step)  # each reset builds a new scene
    success = False
    for _ in range(200):
        t = time.perf_counter()
        _, _, _, _, info = env.step(zero)
        total += time.perf_counter() - t
        steps += 1
        success = success or bool(info["success"])
    successes += success
print("RESULT " + json.dumps(dict(ms=1e3 * total / steps, physics_ms=1e3 * physics[0] / steps, steps=steps,
                                  successes=successes)))
"""


def run_path(tree: Path, task_kwargs: dict, seeds: list[int]) -> dict:
    code = (f"OBJECT = {OBJECT!r}\nSEEDS = {seeds!r}\nTASK_KWARGS = {task_kwargs!r}\n" + TIMER)
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=tree, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"the path at {tree} {task_kwargs} failed:\n{done.stderr[-4000:]}")
    return json.loads([line for line in done.stdout.splitlines() if line.startswith("RESULT ")][-1][7:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=3, help="full 200-step episodes per path and round")
    ap.add_argument("--reference-commit", default=REFERENCE_COMMIT)
    args = ap.parse_args()
    seeds = list(range(100, 100 + args.episodes))  # training seeds
    here = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        reference = reference_tree(args.reference_commit, Path(tmp))
        paths = {"reference": (reference, {}), "v3": (here, dict(task_version=3)), "v4": (here, dict(task_version=4))}
        rows = {name: [] for name in paths}
        print(f"control step, {OBJECT}, zero-residual replay, {args.episodes} x 200 steps per path and round; "
              f"reference = {args.reference_commit} (task version 3)")
        for k in range(args.rounds):
            for name, (tree, kwargs) in paths.items():
                rows[name].append(run_path(tree, kwargs, seeds))
            r = {name: rows[name][-1] for name in paths}
            print(f"round {k + 1}: " + ", ".join(f"{n} {x['ms']:.2f} ms (physics {x['physics_ms']:.2f})" for n, x in r.items())
                  + f"; reference / v4 {r['reference']['ms'] / r['v4']['ms']:.2f}x, v3 / v4 {r['v3']['ms'] / r['v4']['ms']:.2f}x",
                  flush=True)
    if [x["successes"] for x in rows["reference"]] != [x["successes"] for x in rows["v3"]]:
        sys.exit("the reference and this checkout's version 3 lifted different episodes: version 3 changed")
    med = {name: _median([x["ms"] for x in rows[name]]) for name in paths}
    ref_v4 = _median([a["ms"] / b["ms"] for a, b in zip(rows["reference"], rows["v4"])])
    v3_v4 = _median([a["ms"] / b["ms"] for a, b in zip(rows["v3"], rows["v4"])])
    print("median ms per step: " + ", ".join(f"{n} {m:.2f}" for n, m in med.items()))
    print(f"median reference / v4: {ref_v4:.2f}x (goal >= 1.5x: {'met' if ref_v4 >= 1.5 else 'not met'}); "
          f"median v3 / v4: {v3_v4:.2f}x (what shaping costs or saves)")
    physics = _median([x["physics_ms"] for x in rows["v4"]])
    print(f"ceiling with PhysX unchanged: reference / v4's physics = {med['reference'] / physics:.2f}x; 1.5x leaves "
          f"{med['reference'] / 1.5 - physics:.2f} ms a step for everything else, which takes {med['v4'] - physics:.2f} ms now")


if __name__ == "__main__":
    main()
