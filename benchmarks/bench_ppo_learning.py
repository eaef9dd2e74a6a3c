"""Specialist training, worker rollouts against TorchRL's collector: the same transitions, faster, and no
worse learning.

Trains one specialist per loop and training seed at the same configuration and for the same number of
transitions (``train(..., loop="collector")`` is the loop before worker rollouts, kept here as the
reference; ``loop="workers"`` is the default), then evaluates each last checkpoint on the same 50
training-seed trials (the selection block, seeds 700000 + i; never evaluation seeds). Prints, per run,
the transitions/s between the first update's end and the last, the successes with a Wilson interval,
and per loop the mean over training seeds; the goal is the worker loop's mean within 5 points of the
collector's, or above it. With 50 trials per run and 2 training seeds per loop, a difference of a few
points is inside the noise of either: the intervals say which differences the runs support.

The default configuration is the soup-can specialist's published CPU recipe (domain randomization and
reference augmentation off, actor rate 1e-5, 800 steps per worker per update, 2 workers) on the default
reference set, for 50 updates (80,000 transitions). Runs resume: rerunning the command with the same
``--out`` trains nothing that is finished and evaluates nothing that is recorded.

    .venv/bin/python benchmarks/bench_ppo_learning.py [--object 005_tomato_soup_can] [--updates 50]
        [--rollout-steps 800] [--seeds 0 1] [--trials 50] [--out outputs/bench_ppo_learning]

Measured with ``--seeds 0 1 2`` at ``6395f4b`` (``benchmarks/results/ppo_learning/``): collector 46, 37, 38
of 50, workers 25, 40, 37 (means 80.7% and 68.0%, -12.7 points: the goal is not met as measured). The
spread between training seeds of one loop is as large (Welch's t = 1.17, p = 0.32), and the training
curves of the last 20 updates average 0.63 and 0.57, so these runs do not separate the loops, which
gave the same batch bit for bit with one worker (tests). With ``--seeds 0 1`` at ``167913a`` (the
workers' forward in numpy, fused Adam; ``benchmarks/results/ppo_learning_167913a/``): collector 39, 35,
workers 28, 39 (74.0% and 67.0%, -7.0 points: not met as measured; pooled 74/100 against 67/100,
Fisher's p = 0.35); resumed with ``--seeds 0 1 2``: collector 39, 35, 37, workers 28, 39, 38 (74.0% and
70.0%, -4.0 points, within 5; pooled 111/150 against 105/150, Fisher's p = 0.52). Then a replication on
two fresh seeds, written down before the run, ``--seeds 3 4`` at ``a58990c``
(``benchmarks/results/ppo_learning_a58990c/``): collector 45, 28, workers 50, 39 (73.0% and 89.0%, +16.0
points: met; Welch's p over the seeds 0.52). Over all five seeds: collector 184/250 (73.6%), workers
194/250 (77.6%), +4.0 points, Fisher's p = 0.35.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

LOOPS = ("collector", "workers")  # the reference loop first


def config(object_id: str, updates: int, rollout_steps: int, seed: int):
    from unidex_bench.specialists.config import SpecialistConfig

    return SpecialistConfig(object_ids=[object_id], num_envs=2, rollout_steps=rollout_steps, updates=updates,
                            seed=seed, lr=1e-5, domain_randomization=False, augment_references=False,
                            save_every=10, snapshot_every=0)


def rate(run: Path) -> tuple[float, float]:
    """(transitions/s, s per update) from the learning curve, between the first update's end and the last."""
    from unidex_bench.specialists.curves import read_progress

    rows = read_progress(run)
    frames = float(rows[-1]["frames"]) - float(rows[0]["frames"])
    wall = float(rows[-1]["wall_s"]) - float(rows[0]["wall_s"])
    return frames / wall, wall / (len(rows) - 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--object", default="005_tomato_soup_can")
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--rollout-steps", type=int, default=800)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="training seeds, one run per loop each")
    ap.add_argument("--trials", type=int, default=50, help="training-seed trials per run (selection block)")
    ap.add_argument("--out", type=Path, default=Path("outputs/bench_ppo_learning"))
    args = ap.parse_args(argv)

    from unidex_bench.evaluation.runner import evaluate
    from unidex_bench.runs.identity import evaluation_identity
    from unidex_bench.evaluation.select import SELECTION_BLOCK, selection_trials
    from unidex_bench.evaluation.stats import wilson_interval
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.paths import atomic_write_text
    from unidex_bench.references.sets import reference_set_for_policy
    from unidex_bench.specialists.ppo import train
    from unidex_bench.utils.provenance import provenance

    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "command.json", json.dumps(dict(argv=sys.argv, **{k: str(v) for k, v in vars(args).items()},
                                                                 **provenance()), indent=1))
    rows = []
    for loop in LOOPS:
        for seed in args.seeds:
            run = args.out / f"{loop}_seed{seed}"
            cfg = config(args.object, args.updates, args.rollout_steps, seed)
            train(cfg, run, loop=loop, name=f"{loop} seed {seed}")
            policy = load_policy(str(run))
            used = reference_set_for_policy(policy, None)  # the set it was trained on
            identity = dict(evaluation_identity(policy, str(run), [args.object], used), selection_block=SELECTION_BLOCK)
            recs = evaluate(policy, selection_trials([args.object], args.trials), args.out / "records" / f"{run.name}.jsonl",
                            workers=2, identity=identity, references=used)
            k, n = sum(bool(r["success_once"]) for r in recs.values()), len(recs)
            per_s, per_update = rate(run)
            lo, hi = wilson_interval(k, n)
            rows.append(dict(loop=loop, seed=seed, transitions=args.updates * cfg.frames_per_batch, transitions_per_s=per_s,
                             s_per_update=per_update, successes=k, trials=n, ci_low=lo, ci_high=hi,
                             checkpoint_sha256=policy.checkpoint_sha256))
    print(f"\n{args.object}, {args.updates} updates x {2 * args.rollout_steps} transitions, last checkpoints on "
          f"{args.trials} training-seed trials each")
    print(f"{'loop':<10} {'seed':>4} {'transitions/s':>13} {'s/update':>8} {'success':>8} {'Wilson 95%':>14}")
    for r in rows:
        print(f"{r['loop']:<10} {r['seed']:>4} {r['transitions_per_s']:>13.1f} {r['s_per_update']:>8.2f} "
              f"{r['successes']:>4}/{r['trials']:<3} [{100 * r['ci_low']:4.1f}, {100 * r['ci_high']:4.1f}]")
    mean = {loop: sum(100 * r["successes"] / r["trials"] for r in rows if r["loop"] == loop) / len(args.seeds) for loop in LOOPS}
    speed = {loop: sum(r["transitions_per_s"] for r in rows if r["loop"] == loop) / len(args.seeds) for loop in LOOPS}
    diff = mean["workers"] - mean["collector"]
    print(f"mean success: collector {mean['collector']:.1f}%, workers {mean['workers']:.1f}% ({diff:+.1f} points); "
          f"goal (within 5 points or better): {'met' if diff >= -5 else 'NOT met'}")
    print(f"mean transitions/s: collector {speed['collector']:.1f}, workers {speed['workers']:.1f} "
          f"({speed['workers'] / speed['collector']:.2f}x)")
    atomic_write_text(args.out / "summary.json", json.dumps(dict(object=args.object, updates=args.updates,
                                                                 rollout_steps=args.rollout_steps, runs=rows,
                                                                 mean_success=mean, mean_transitions_per_s=speed,
                                                                 difference_points=diff), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
