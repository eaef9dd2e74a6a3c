"""Evaluator throughput: trials per minute of reference replay with state observations on this machine,
and the projected time of the full protocol (10 objects x 5 seeds x 100 trials), against the 1-hour
target on 2 cores. Each path runs 1 and n trials per object in each of several interleaved rounds; the
fastest of each is kept (this host's neighbours slow single runs by up to a third), and the steady-state
rate is the slope between the two, so the worker start-up, paid once per protocol, is not counted per
trial. The mean steps per trial, read from the records, say how much of an episode each path runs: a
count that no timing noise moves. Timed in the same run:
- the reference: a single process running every trial's full 200 steps;
- the previous shipped path: the policy inside each worker (``evaluate_in_workers``), full episodes;
- the shipped path: the same, each trial ending once its outcome is decided (what ``unidex-bench
  evaluate`` runs for a local policy; the same success_once, tested);
- the policy in this process beside an AsyncVectorEnv (``evaluate``: remote policies and the Python
  API), trials ending once decided.
The projection uses the shipped path.
Run: .venv/bin/python benchmarks/bench_evaluate.py [--trials 20] [--workers 2] [--rounds 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from unidex_bench.evaluation.policy import ReferenceReplayPolicy
from unidex_bench.evaluation.protocol import trials
from unidex_bench.evaluation.runner import evaluate, evaluate_in_workers

FULL_PROTOCOL = 10 * 5 * 100
# the set the published rates were measured on: the steps per trial depend on how often replay succeeds
REFERENCES = "scripted-v1"


def run(workers: int, n: int, objects, in_workers: bool, stop_when_decided: bool) -> tuple[float, float]:
    """(seconds, mean steps per trial) of one evaluation of n trials per object."""
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        if in_workers:
            recs = evaluate_in_workers(dict(spec="reference_replay"), ReferenceReplayPolicy(), trials(objects, 1, n),
                                       Path(tmp) / "r.jsonl", workers=workers, progress=False,
                                       stop_when_decided=stop_when_decided, references=REFERENCES)
        else:
            recs = evaluate(ReferenceReplayPolicy(), trials(objects, 1, n), Path(tmp) / "r.jsonl", workers=workers,
                            progress=False, stop_when_decided=stop_when_decided, references=REFERENCES)
        return time.perf_counter() - t, sum(r["steps"] for r in recs.values()) / len(recs)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=20, help="trials per object of the long run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2, help="interleaved repetitions; the fastest counts")
    args = parser.parse_args()
    objects = ["005_tomato_soup_can", "021_bleach_cleanser"]
    paths = {  # name: (workers, policy inside the workers, end when decided)
        "single process, full episodes (reference)": (1, False, False),
        f"{args.workers} workers, policy inside, full episodes": (args.workers, True, False),
        f"{args.workers} workers, policy inside, end when decided": (args.workers, True, True),
        f"{args.workers} workers, policy beside, end when decided": (args.workers, False, True),
    }
    best = {name: [float("inf"), float("inf")] for name in paths}
    steps = {}
    for _ in range(args.rounds):
        for name, (workers, inside, decided) in paths.items():
            for j, n in enumerate((1, args.trials)):
                seconds, steps[name] = run(workers, n, objects, inside, decided)
                best[name][j] = min(best[name][j], seconds)
    rates, startup = {}, {}
    for name, (t_short, t_long) in best.items():
        per_trial = (t_long - t_short) / (len(objects) * (args.trials - 1))
        rates[name], startup[name] = 60.0 / per_trial, t_short - per_trial * len(objects)
    names = list(paths)
    reference, previous, shipped = rates[names[0]], rates[names[1]], rates[names[2]]
    for name in names:
        extra = f", {rates[name] / previous:.2f}x full episodes" if name == names[2] else ""
        print(f"{name:<56} {rates[name]:6.1f} trials/min  ({rates[name] / reference:.2f}x the reference{extra}), "
              f"{steps[name]:.0f} steps per trial, start-up {startup[name]:.0f} s")
    minutes = FULL_PROTOCOL / shipped + startup[names[2]] / 60
    print(f"projected full protocol ({FULL_PROTOCOL} trials): {minutes:.0f} min  (target <= 60 min on 2 cores)")


if __name__ == "__main__":
    main()
