"""Pipeline throughput, in one run on this machine: demonstration collection in kept trajectories per
minute, and specialist training in PPO transitions per second, each path against a reference path
measured in the same run and against the sim-bound rate.

The reference paths run the code of ``REFERENCE_COMMIT`` (exported with ``git archive`` into a temporary
folder, imported from there in fresh interpreters): the pipeline as it stood before its speed work, task
step included. Each is that commit's own ``bench_pipeline`` function:
- collection: every verification rollout run to its 200 steps (``run_path(..., stop_when_decided=False)``);
- training: TorchRL's collector over ``GraspLiftTorchRLEnv``'s AsyncVectorEnv (``ppo_rate(..., "collector")``).
The shipped paths run this checkout's code. The paths alternate for ``--rounds`` rounds (this host's
speed drifts by tens of percent within minutes; a round runs every path once, back to back) and each
goal is judged on the median of the rounds' ratios. The benchmark checks that collection keeps the same
trajectories from the same candidate seeds on both commits in every round (the task step's outcomes
are the same bit for bit), and prints per round and then as the median

    fast kept/min, reference kept/min, fast / reference      (goal: >= 1.5x)
    shipped transitions/s, reference transitions/s, ratio     (goal: >= 2x)
    each as a fraction of its sim-bound: today's bare task stepping in the same processes (collection:
    kept/min if every rollout ran all 200 steps at the state-observation rate; training: two processes
    stepping the training env with random residuals, no network)

plus, for training, TorchRL's collector on today's task step (what the task step alone gained).

Where today's control step goes (the training env on the soup can, randomization on, one process,
cProfile and timers; this 2-core Xeon, session 29): ~4.8-5.5 ms a step, of which PhysX's 5 substeps
~1.8 ms; the controller ~1.9 ms (the arm's and fingers' DLS IK ~1.2 ms: Pinocchio FK and Jacobians,
numpy's batched solve; the residual's EMA and rotation ~0.45 ms); the contact sensor, fingertip
velocities and hold counter ~0.5 ms; the dense reward ~0.45 ms; the state observation ~0.35 ms;
ManiSkill's step bookkeeping the rest; a reset with a fresh scene ~80 ms (the URDF's parse ~45 ms of
it), once per 200-step episode (34 ms at ``0cc319a`` on a 2-core AMD EPYC; with the robot's URDF parsed
once per process and its builders reused, 18.5 ms, the scenes the same bit for bit). The reference commit's step was ~6.6-7.4 ms on the same host in
alternating runs (1.36x). What went: ManiSkill's batched Pose objects for link, wrist and object poses
(~30 us each, read ~10 times a step), its per-joint drive-target setter (23 conversions), the arm base's
pose read and inverted every step, per-step rotation conversions in the reward (its goals are now
computed once per episode), np.cross's axis moves in the IK's orientation error, the nested flattening
of the state dict, the distribution objects of each action draw, and per-episode rebuilds of the robot
description and Pinocchio models. Each keeps its numbers bit for bit (tests/test_fast_paths.py); the
reward's rotation errors changed in their last digits (they come from quaternions now).

In a PPO worker (2 at once, shipped configuration) a step costs ~8 ms: the env's ~5.8 ms when two run
side by side, the actor's forward at batch 1 ~0.9 ms and the action draw, and the env's step is
~1 ms slower next to the 7 MB actor than next to a small one (the actor's weights evict the simulator's
working set from the 2 MB L2 caches). Per update of 800 transitions: 400 such steps (~3.2 s) and the PPO
update (~0.6 s: 4 epochs x 4 minibatches of 200 on two [1024, 1024, 512, 256] MLPs, compute-bound).
Timed around the loop's two phases at ``0cc319a`` (the AMD EPYC, 2 workers, 400 steps each): 2.4-2.6 s
collecting and 0.66-0.70 s updating per update. Of the update, torch's per-tensor Adam (its CPU default)
took 13.9 ms a step for the two networks; its fused kernel takes 2.5 ms. Of the step, torch's forward
at batch 1 runs MKL's sgemv, which on this AMD processor takes 97 us for a 1024 x 1024 layer where
numpy's OpenBLAS takes 44 us; the workers' forward is now numpy's (``ActorInference``, BLAS at one
thread: at two per worker a step took 19 ms), and interleaved in two side-by-side processes a step
took 7.5-7.9 ms against 8.2-8.4 ms with torch's forward.

Measured at the clean ``aebb0cf`` against ``9134668`` (``benchmarks/results/pipeline/``, 3 rounds, 4
updates per training run, a 2-core AMD EPYC): collection 13.9-17.8 kept/min against 10.3-11.7, 1.22-1.52x,
median 1.35x (the 1.5x goal not met; the fast path at 0.71-1.17 of the sim-bound); training 198-240
transitions/s against 109-125, 1.71-2.07x, median 1.82x (the 2x goal not met; the worker loop at 0.60-0.80
of the sim-bound); TorchRL's collector on today's step 1.25x. At ``454fb9f`` (a 2-core Xeon, each ratio
against the reference in its own rounds): collection 1.28-1.58x (median 1.45x), training 1.56-1.97x (median 1.59x). Between
the two, the contact sensor skips zero-impulse contact points (about 9 in 10) and the CPU training,
collection and evaluation envs build no render bodies; both keep every outcome bit for bit (the
cpu reproduction's 300-trajectory dataset regenerated at ``aebb0cf`` hashes the same as at ``09f1578``).
With 3 kept trajectories per object a collection round lasts ~25 s, so its ratio moved by 0.3 between
rounds; with 6 (the default since), in a second run at ``aebb0cf`` on the same host with nothing beside
it (``--per-object 6 --ppo-updates 0``): 15.7-17.6 kept/min against 10.9-12.5, 1.37-1.45x, median 1.43x
(the fast path at 0.85-0.88 of the sim-bound): the goal still not met. Training's rounds move by 0.35.
At ``167913a`` (the once-parsed URDF, the numpy forward, fused Adam; the same host type, nothing beside
it, ``bench_pipeline_167913a.txt``): collection 16.1-18.2 kept/min against 10.7-12.0, 1.42-1.56x, median
1.51x; training 226-242 transitions/s against 113-121, 2.00-2.01x, median 2.00x. Then 5 rounds on the
same code (``8785595``, ``bench_pipeline_8785595_rounds5.txt``): collection 17.5-19.8 kept/min against
12.3-12.9, 1.37-1.54x, median 1.48x (the goal not met; over the 8 rounds of both runs the median is
1.49x, at 0.83-1.01 of the sim-bound); training 220-238 transitions/s against 108-131, 1.71-2.21x,
median 2.04x (met; the worker loop at 0.64-0.83 of the sim-bound). Then the CPU IK's cuts (``b58b25c``):
each solve's first FK is looked up, since the controller starts it from the previous solution (about
half the FK evaluations of a rollout were repeats), a batch of one branches in Python instead of
numpy's where, np.clip runs as maximum and minimum, and the hand skips its Jacobians' unused angular
rows; every solve keeps its bits (tested against the batched solver; 2,400 solves recorded at
``a58990c`` from six episodes replayed at ``b58b25c``: none differed). Replayed alternately, three runs
each, nothing beside them: the wrist's solve 281-305 us before, 244-260 after; the fingertips' 616-687 us
before, 455-685 after (two runs at 455-472). In collection's env (reference replay, the soup can, timers
around the step's parts, two alternating runs each): a step 4.95-4.97 ms before, 4.66-4.90 after; the
IK 1.39-1.42 ms before (fingertips 0.80-0.82, wrist 0.38), 1.08-1.13 after (fingertips 0.54-0.55); PhysX
2.12-2.19 ms in both. In 8 rounds at ``b58b25c``
(``bench_pipeline_b58b25c_rounds8.txt``): collection 16.6-20.2 kept/min against 9.0-13.0, 1.44-1.86x,
median 1.56x (met; two rounds below 1.5x; the same kept set in every round; at 0.76-1.07 of the
sim-bound); training 173-231 transitions/s against 87-112, 1.90-2.21x, median 2.05x (met; this host
ran slower in these rounds than in the earlier runs, every path alike).

Where a multi-task RL update goes at the cpu scale (2 workers, 1,200 steps each, 2,400 transitions;
py-spy on the running ``reproduce`` job at ``aebb0cf``, nothing beside it): 10.3-10.6 s an update. Each
worker steps for ~7.6 s (6.3 ms a step: the env's step ~78% of it, of which PhysX ~26 points, the
controller and its IK ~29, the reward ~7, the observation ~4, resets ~4; the actor's forward at batch 1
~13%), then waits while the main process runs the PPO update (~2.3 s: backward ~50%, forward ~40%,
GAE ~10%; torch's two intra-op threads each near 100% in ``top -H``). Every core is busy in both phases,
so overlapping them would not shorten an update on 2 cores; only less arithmetic per transition would.

Collection per kept trajectory (reference replay, 5 verification rollouts): the rollouts are ~98% of the
loop; per rollout a fresh scene (~80 ms); per recorded candidate step the demonstration observation
(ray-cast cloud, labels) ~5 ms. Verification rollouts end at their first success and any rollout once
the hold can no longer reach 3 s (the same kept set).

    .venv/bin/python benchmarks/bench_pipeline.py [--per-object 6] [--policy OBJ=SPEC ...] [--profile]
                                                  [--ppo-updates 4] [--ppo-rollout-steps 400] [--no-collection]
                                                  [--rounds 3] [--reference-commit COMMIT]

``benchmarks/bench_ppo_learning.py`` checks that the worker loop learns no worse.
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

# Reference replay (the zero residual): the published bleach specialist predates task version 3's
# rotation residual and keeps nothing under today's controller (0 of 60 candidates), so it cannot time
# a collection; pass --policy OBJ=<checkpoint> for a specialist trained on the current task.
DEFAULT_POLICIES = ["005_tomato_soup_can=reference_replay", "004_sugar_box=reference_replay"]
# The reference paths run this commit's code: the pipeline before its speed work (TorchRL's collector
# over AsyncVectorEnv workers, every verification rollout run to its 200 steps, the task step before its
# CPU fast paths). Its own bench_pipeline gives the functions called there.
REFERENCE_COMMIT = "9134668"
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

    from unidex_bench.specialists.config import SpecialistConfig
    from unidex_bench.specialists.curves import read_progress
    from unidex_bench.specialists.ppo import train

    out = root / f"ppo_{loop}"
    shutil.rmtree(out, ignore_errors=True)
    cfg = SpecialistConfig(object_ids=[object_id], num_envs=2, rollout_steps=rollout_steps, updates=updates,
                           save_every=updates, snapshot_every=updates)
    train(cfg, out, progress_bar=False, loop=loop)
    rows = read_progress(out)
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


def reference_tree(commit: str, root: Path) -> Path:
    """This repository's files at ``commit`` (``git archive``), where the reference paths run."""
    repo = Path(__file__).resolve().parents[1]
    tree = root / f"reference_{commit}"
    tree.mkdir(parents=True)
    try:
        archive = subprocess.run(["git", "-C", str(repo), "archive", commit], check=True, capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        sys.exit(f"cannot export the reference commit {commit} ({err}); run this benchmark in a git clone with "
                 "its history, or pass --reference-commit")
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(tree, filter="data")
    return tree


def in_reference_tree(tree: Path, call: str):
    """``call``, a Python expression over that tree's copy of this benchmark (imported as ``b``), evaluated
    in a fresh interpreter whose ``unidex_bench`` is the tree's (its worker processes inherit the path);
    returns the expression's value through JSON."""
    code = ("import json, unidex_bench, bench_pipeline as b\n"
            f"assert unidex_bench.__file__.startswith({str(tree)!r}), unidex_bench.__file__\n"
            f"print('RESULT ' + json.dumps({call}, default=str))\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), str(tree / "benchmarks")])}
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=tree, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"the reference path failed at {tree.name}:\n{done.stderr[-4000:]}")
    return json.loads([line for line in done.stdout.splitlines() if line.startswith("RESULT ")][-1][7:])


def _same_kept_set(paths: dict[str, list[dict]]) -> None:
    (first, a_rows), *others = paths.items()
    for name, rows in others:
        for a, b in zip(a_rows, rows):
            if a["kept_seeds"] != b["kept_seeds"] or a["candidates"] != b["candidates"]:
                sys.exit(f"{a['object_id']}: {name} kept {b['kept_seeds']} of {b['candidates']} candidates, {first} "
                         f"{a['kept_seeds']} of {a['candidates']}: outcomes differ")


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[len(xs) // 2] if len(xs) % 2 else (xs[len(xs) // 2 - 1] + xs[len(xs) // 2]) / 2


def collection_rounds(args, jobs, tree: Path, root: Path) -> None:
    objects = [o for o, _ in jobs]
    ratios, rows = [], []
    for r in range(args.rounds):
        # the bare task's rate in this round, today's and the reference commit's, both processes at once
        with ProcessPoolExecutor(len(jobs), mp_context=mp.get_context("spawn")) as pool:
            rates = list(pool.map(_state_rate, objects))
        # the reference commit's own _state_rate, in as many processes at once
        ref_rates = in_reference_tree(tree, "list(__import__('concurrent.futures').futures.ProcessPoolExecutor("
                                            f"{len(objects)}, mp_context=b.mp.get_context('spawn')).map(b._state_rate, {objects!r}))")
        ref = in_reference_tree(tree, f"b.run_path({jobs!r}, {args.per_object}, False, "
                                      f"__import__('pathlib').Path({str(root / 'ref')!r}))")
        new = run_path(jobs, args.per_object, True, root)
        _same_kept_set({f"reference ({args.reference_commit})": ref, "fast": new})
        kept = sum(x["kept"] for x in ref)
        # the workers run side by side: a path's wall is its slowest worker's
        ref_wall, fast_wall = max(x["wall"] for x in ref), max(x["wall"] for x in new)
        bound_wall = max(_sim_steps(x) / rate for x, rate in zip(ref, rates))
        ref_rate, fast_rate, bound_rate = (60 * kept / w for w in (ref_wall, fast_wall, bound_wall))
        ratios.append(fast_rate / ref_rate)
        print(f"round {r + 1}: task step {', '.join(f'{o} {a:.0f} steps/s (reference {b:.0f})' for o, a, b in zip(objects, rates, ref_rates))}; "
              f"collection {fast_rate:.1f} kept/min ({fast_rate / bound_rate:.2f} of sim-bound) against the reference's "
              f"{ref_rate:.1f} ({ref_rate / bound_rate:.2f}): {ratios[-1]:.2f}x; same kept set "
              f"({', '.join('%s %d of %d' % (x['object_id'], x['kept'], x['candidates']) for x in new)})")
        rows.append((ref, new))
    print(f"goal (collection >= 1.5x the reference path, same kept set): median of {args.rounds} rounds "
          f"{_median(ratios):.3f}x -> {'met' if _median(ratios) >= 1.5 else 'NOT met'}")
    if args.profile:
        profile_collection(*jobs[0], args.per_object, root)


def training_rounds(args, jobs, tree: Path, root: Path) -> None:
    ppo_object = jobs[0][0]
    ppo = (ppo_object, args.ppo_updates, args.ppo_rollout_steps)
    ref_name = f"reference ({args.reference_commit}): TorchRL's collector, the task step then"
    labels = {"reference": ref_name, "collector": "TorchRL's collector on today's task step",
              "workers": "worker rollouts (shipped)"}
    rates = {k: [] for k in labels}
    for r in range(args.rounds):
        with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
            bound = sum(pool.map(_training_env_rate, [ppo_object] * 2))
        rates["reference"].append(in_reference_tree(tree, f"b.ppo_rate(*{ppo!r}, __import__('pathlib').Path("
                                                          f"{str(root / 'ref')!r}), 'collector')")[0])
        rates["collector"].append(ppo_rate(*ppo, root, "collector")[0])
        rates["workers"].append(ppo_rate(*ppo, root, "workers")[0])
        print(f"round {r + 1}: specialist training, {ppo_object}, 2 workers, {2 * args.ppo_rollout_steps} transitions "
              f"per update: " + "; ".join(f"{labels[k]} {v[-1]:.0f}/s ({v[-1] / bound:.2f} of the sim-bound)"
                                          for k, v in rates.items())
              + f"; sim-bound {bound:.0f}/s (2 processes at today's training env rate, random residuals); "
              f"shipped / reference {rates['workers'][-1] / rates['reference'][-1]:.2f}x")
    ratio = _median([w / q for w, q in zip(rates["workers"], rates["reference"])])
    step_only = _median([c / q for c, q in zip(rates["collector"], rates["reference"])])
    print(f"the task step alone (the reference loop on today's step): median {step_only:.2f}x")
    print(f"goal (training >= 2x the reference loop, same configuration): median of {args.rounds} rounds "
          f"{ratio:.3f}x -> {'met' if ratio >= 2 else 'NOT met'}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", nargs="+", default=DEFAULT_POLICIES, help="OBJECT=POLICY, one worker each")
    ap.add_argument("--per-object", type=int, default=6,
                    help="kept trajectories per object and path in each round (3 made ~25 s rounds whose ratio moved by 0.3)")
    ap.add_argument("--profile", action="store_true", help="also cProfile the first object's fast path")
    ap.add_argument("--ppo-updates", type=int, default=4, help="PPO updates to time per run (0: skip training)")
    ap.add_argument("--ppo-rollout-steps", type=int, default=400, help="control steps per worker per update")
    ap.add_argument("--no-collection", action="store_true", help="time specialist training only")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternate the paths this many times; the ratio is the median of the rounds' (this host's "
                         "speed drifts by tens of percent within minutes)")
    ap.add_argument("--reference-commit", default=REFERENCE_COMMIT,
                    help="the commit whose code the reference paths run (default: the pipeline before its speed work)")
    args = ap.parse_args()
    jobs = [tuple(p.split("=", 1)) for p in args.policy]
    root = Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    try:
        tree = reference_tree(args.reference_commit, root)
        if not args.no_collection:
            collection_rounds(args, jobs, tree, root)
        if args.ppo_updates:
            training_rounds(args, jobs, tree, root)
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
