"""Pipeline throughput, in one run on this machine: demonstration collection in kept trajectories per
minute, and specialist training in PPO transitions per second, each path against a reference path
measured in the same run and against the sim-bound rate.

Collection runs ``unidex-bench collect``'s function on two objects in two worker processes (one object
each, as ``collect --workers 2`` does), once on the shipped path and once on the reference path kept
here: every rollout runs its 200 steps (``CollectConfig(stop_when_decided=False)``, the behaviour before
rollouts ended once their outcome was decided). Both paths collect from the same candidate seeds into
fresh folders; the benchmark checks that they keep the same trajectories and prints

    fast kept/min, reference kept/min, fast / reference      (goal: >= 1.5x)
    each path as a fraction of the sim-bound rate: kept/min if every simulated control step ran at the
    bare task's state-observation rate (measured here, in both processes at once, as bench_tasks does)

Where a kept trajectory's time goes (reference replay on the soup can, 5 verification rollouts; py-spy
sampling of the task's step loop and cProfile of ``collect_object``, this 2-core Xeon, session 22):
- the rollouts are the cost: 24 rollouts per 4 kept, ~98% of the collection loop; HDF5 writes, the
  collection state and verification bookkeeping are under 1%;
- one control step of the task (~7-9 ms with the residual controller, state observations, an object in
  the hand) splits into PhysX's 5 substeps 36%, the controller 37% (arm DLS IK ~6%, fingertip IK ~10%,
  the residual's rotation conversions ~6%, ManiSkill's action plumbing and drive targets the rest),
  the state observation 14% (the privileged extras 6%, proprioception twice 6%), the contact sensor
  and fingertip velocities after the step 6%, ManiSkill's step bookkeeping the rest;
- per rollout: a reset with a fresh scene, ~0.12 s (6% of a 200-step rollout);
- per recorded candidate step: the demonstration observation (ray-cast cloud, labels) ~5 ms.
So the collection loop already runs at ~0.9 of this benchmark's sim-bound rate, which is the task's
own control step. The shipped path saves steps, not overhead: verification rollouts end at their
first success (about step 165 of 200 for reference replay) and any rollout ends once the hold can no
longer reach 3 s (step 141 for one never lifted), which keeps the same kept set. ``bench_tasks.py``'s
state rate (~330 steps/s on an earlier machine) moves the robot in free space toward targets its IK
reaches at once, so it bounds a grasping rollout's step from far below.

Specialist training runs ``train-specialist``'s loop (2 workers, domain randomization and reference
augmentation on, as shipped) for a few updates, once with the shipped CPU loop (worker processes that
own an env and a copy of the actor and return whole rollouts) and once with the reference loop kept
here (``train(..., loop="collector")``: TorchRL's collector over ``GraspLiftTorchRLEnv``'s AsyncVectorEnv,
the loop before worker rollouts), and prints their transitions/s between the first update's end and
the last, their ratio, and each against the sim-bound: two processes stepping the training env itself
(the dense reward, randomization, auto-resets; random residuals, no network).

Where a PPO update went on the reference loop (cProfile of ``train`` at the shipped CPU configuration:
400 steps per worker = 800 transitions per update, bleach cleanser; 4 updates, this 2-core Xeon,
session 26): per vector step of the 2 workers (14.8 ms, 7.4 ms a transition), 9.3 ms waiting for the
workers (AsyncVectorEnv.step_wait: their env step, ~6.6 ms of which is the task's own, and the
hand-off), 1.5 ms sending the actions, ~2.7 ms of policy forward and TensorDict plumbing in the
collector, ~1.3 ms of TorchRL's step-and-reset bookkeeping; per update, 0.88 s of PPO.

The worker loop crosses processes once per rollout. Where its update goes (soup can, shipped
configuration, measured alone on this 2-core Xeon, session 28): per worker step, the training env's
step 5.4 ms, the actor's forward at batch 1 0.48 ms and drawing the tanh-Gaussian action 0.26 ms (one
thread each); per update, 400 such steps side by side (~2.7 s) and the PPO update, 0.64 s (4 epochs x 4
minibatches of 200 on two [1024, 1024, 512, 256] MLPs, compute-bound: ~80 GFLOP at 2 threads). Measured
in one run: reference loop 165 transitions/s (4.8 s per update, 0.51 of the sim-bound 325/s), worker
loop 239/s (3.4 s per update, 0.73 of it): 1.45x. Two more runs within the hour, while the host ran
slower: 108 and 133/s (sim-bound 235/s), 1.23x; 106 and 151/s (sim-bound 190/s), 1.42x. The 2x goal is past what these 2 cores allow at this
configuration: the sim-bound alone is 1.97x the reference loop, before any policy or update. Reaching
it needs a faster task step (physics is ~2 ms of its 5.4; the controller's IK, the dense reward, the
contact sensor and ManiSkill's per-joint drive targets make most of the rest).

    .venv/bin/python benchmarks/bench_pipeline.py [--per-object 3] [--policy OBJ=SPEC ...] [--profile]
                                                  [--ppo-updates 4] [--ppo-rollout-steps 400] [--no-collection]

``benchmarks/bench_ppo_learning.py`` checks that the worker loop learns no worse.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

# Reference replay (the zero residual): the published bleach specialist predates task version 3's
# rotation residual and keeps nothing under today's controller (0 of 60 candidates), so it cannot time
# a collection; pass --policy OBJ=<checkpoint> for a specialist trained on the current task.
DEFAULT_POLICIES = ["005_tomato_soup_can=reference_replay", "004_sugar_box=reference_replay"]
# Reference replay collects on scripted-v1, whose replays lift these objects: the default set's human-like
# references keep few candidates under replay (p^6 of them), too few to time a collection.
REPLAY_REFERENCES = "scripted-v1"


def _collect(object_id: str, spec: str, out: str, per_object: int, stop_when_decided: bool) -> dict:
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.specialists.collect import CollectConfig, collect_object, kept_seeds

    cfg = CollectConfig(per_object=per_object, stop_when_decided=stop_when_decided,
                        references=REPLAY_REFERENCES if spec == "reference_replay" else None)
    t0 = time.perf_counter()
    summary = collect_object(object_id, spec, Path(out), cfg, progress=False, load_policy=load_policy)
    summary["startup"] = time.perf_counter() - t0 - summary["wall_s"]  # imports, scene and policy loading
    summary["wall"] = summary["wall_s"]  # the collection loop alone: what a long collection runs at
    summary["kept_seeds"] = kept_seeds(Path(out) / object_id)
    return summary


def _sim_steps(summary: dict) -> int:
    """Control steps the reference path simulates for this summary's outcomes (every rollout 200)."""
    return 200 * (summary["candidates"] + summary["verification_rollouts"])


def _state_rate(object_id: str, steps: int = 300) -> float:
    """The bare task's control steps/s in collection's own env (state observations), reference replay
    (no policy network)."""
    import torch

    from unidex_bench.specialists.collect import RolloutEnv

    torch.set_num_threads(1)
    rollout = RolloutEnv(object_id, REPLAY_REFERENCES)  # the set reference replay collects on
    env = rollout.env
    env.reset(seed=0)
    zero = torch.zeros(1, 18)
    for _ in range(10):
        env.step(zero)
    t0 = time.perf_counter()
    for i in range(steps):
        env.step(zero)
        if (i + 11) % 200 == 0:
            env.reset(seed=i)
    rate = steps / (time.perf_counter() - t0)
    rollout.close()
    return rate


def _training_env_rate(object_id: str, steps: int = 300) -> float:
    """Transitions/s of one PPO worker's own env (``GraspLiftTorchRLEnv``: the dense reward, domain
    randomization, auto-resets) under random residuals, no network: the sim-bound of specialist training."""
    import torch

    from unidex_bench.specialists.env import GraspLiftTorchRLEnv

    torch.set_num_threads(1)
    env = GraspLiftTorchRLEnv([object_id], num_envs=1, seed=0)
    env.rollout(10, break_when_any_done=False)
    t0 = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def ppo_rate(object_id: str, updates: int, rollout_steps: int, root: Path, loop: str) -> tuple[float, float]:
    """(transitions/s, s per update) of ``unidex-bench train-specialist``'s loop with 2 workers at the CPU
    defaults otherwise, between the end of the first update and the last (start-up not counted).
    ``loop``: "workers" (the shipped CPU loop) or "collector" (the loop before it, the reference)."""
    import csv

    from unidex_bench.specialists.config import SpecialistConfig
    from unidex_bench.specialists.ppo import train

    out = root / f"ppo_{loop}"
    shutil.rmtree(out, ignore_errors=True)
    cfg = SpecialistConfig(object_ids=[object_id], num_envs=2, rollout_steps=rollout_steps, updates=updates,
                           save_every=updates, snapshot_every=updates)
    train(cfg, out, progress_bar=False, loop=loop)
    rows = list(csv.DictReader(open(out / "progress.csv")))
    frames = float(rows[-1]["frames"]) - float(rows[0]["frames"])
    wall = float(rows[-1]["wall_s"]) - float(rows[0]["wall_s"])
    return frames / wall, wall / (len(rows) - 1)


def run_path(jobs: list[tuple[str, str]], per_object: int, stop_when_decided: bool, root: Path) -> list[dict]:
    out = root / ("fast" if stop_when_decided else "reference")
    shutil.rmtree(out, ignore_errors=True)
    with ProcessPoolExecutor(len(jobs), mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_collect, o, s, str(out), per_object, stop_when_decided) for o, s in jobs]
        return [f.result() for f in futures]


def profile_collection(object_id: str, spec: str, per_object: int, root: Path) -> None:
    import cProfile
    import pstats

    out = root / "profile"
    shutil.rmtree(out, ignore_errors=True)
    prof = cProfile.Profile()
    prof.runcall(_collect, object_id, spec, str(out), per_object, True)
    pstats.Stats(prof).sort_stats("cumulative").print_stats(40)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", nargs="+", default=DEFAULT_POLICIES, help="OBJECT=POLICY, one worker each")
    ap.add_argument("--per-object", type=int, default=3)
    ap.add_argument("--profile", action="store_true", help="also cProfile the first object's fast path")
    ap.add_argument("--ppo-updates", type=int, default=4, help="PPO updates to time (0: skip specialist training)")
    ap.add_argument("--ppo-rollout-steps", type=int, default=400, help="control steps per worker per update")
    ap.add_argument("--no-collection", action="store_true", help="time specialist training only")
    args = ap.parse_args()
    jobs = [tuple(p.split("=", 1)) for p in args.policy]
    root = Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    try:
        if not args.no_collection:
            with ProcessPoolExecutor(len(jobs), mp_context=mp.get_context("spawn")) as pool:
                rates = list(pool.map(_state_rate, [o for o, _ in jobs]))
            print(f"sim-bound: {', '.join(f'{o} {r:.0f} steps/s' for (o, _), r in zip(jobs, rates))} "
                  f"(state observations, {len(jobs)} processes at once)")
            results = {}
            for fast in (False, True):
                results[fast] = run_path(jobs, args.per_object, fast, root)
            ref, new = results[False], results[True]
            for a, b in zip(ref, new):
                if a["kept_seeds"] != b["kept_seeds"] or a["candidates"] != b["candidates"]:
                    sys.exit(f"{a['object_id']}: the fast path kept {b['kept_seeds']} of {b['candidates']} candidates, the "
                             f"reference {a['kept_seeds']} of {a['candidates']}: outcomes differ")
            print(f"{'object':<22} {'kept':>4} {'tried':>5} {'verif.':>6} {'ref s':>7} {'fast s':>7} {'start-up s':>10}")
            for a, b in zip(ref, new):
                print(f"{a['object_id']:<22} {a['kept']:>4} {a['candidates']:>5} {a['verification_rollouts']:>6} "
                      f"{a['wall']:>7.1f} {b['wall']:>7.1f} {b['startup']:>10.1f}")
            kept = sum(r["kept"] for r in ref)
            # the workers run side by side: a path's wall is its slowest worker's
            ref_wall, fast_wall = max(r["wall"] for r in ref), max(r["wall"] for r in new)
            bound_wall = max(_sim_steps(r) / rate for r, rate in zip(ref, rates))
            ref_rate, fast_rate, bound_rate = (60 * kept / w for w in (ref_wall, fast_wall, bound_wall))
            print(f"collection, {len(jobs)} workers: reference {ref_rate:.1f} kept/min ({ref_rate / bound_rate:.2f} of "
                  f"sim-bound), fast {fast_rate:.1f} kept/min ({fast_rate / bound_rate:.2f} of sim-bound); sim-bound "
                  f"{bound_rate:.1f} kept/min (all 200 steps of every rollout at the bare task's rate)")
            ratio = fast_rate / ref_rate
            print(f"goal (collection >= 1.5x the reference path, same kept set): {ratio:.2f}x, same kept set -> "
                  f"{'met' if ratio >= 1.5 else 'NOT met'}")
            if args.profile:
                profile_collection(*jobs[0], args.per_object, root)
        if args.ppo_updates:
            ppo_object = jobs[0][0]
            with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
                bound = sum(pool.map(_training_env_rate, [ppo_object] * 2))
            rates = {loop: ppo_rate(ppo_object, args.ppo_updates, args.ppo_rollout_steps, root, loop)
                     for loop in ("collector", "workers")}
            for loop, label in (("collector", "reference loop (TorchRL collector)"), ("workers", "worker rollouts")):
                rate, per_update = rates[loop]
                print(f"specialist training, {ppo_object}, 2 workers, {2 * args.ppo_rollout_steps} transitions per "
                      f"update, {label}: {rate:.0f} transitions/s ({per_update:.1f} s per update), {rate / bound:.2f} "
                      f"of the sim-bound {bound:.0f}/s (2 processes at the training env's own rate, random residuals)")
            ratio = rates["workers"][0] / rates["collector"][0]
            print(f"goal (training >= 2x the reference loop, same configuration): {ratio:.2f}x -> "
                  f"{'met' if ratio >= 2 else 'NOT met'}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
