"""Evaluator throughput: trials per minute of reference replay with state observations on this machine,
and the projected time of the full protocol (10 objects x 5 seeds x 100 trials), against the 1-hour
target on 2 cores. The steady-state rate is the slope between a short and a long run (so the worker
start-up, paid once per protocol, is not counted per trial). Timed in the same run:
- the reference: a single process running every trial's full 200 steps;
- the previous shipped path: the policy inside each worker (``evaluate_in_workers``), full episodes;
- the shipped path: the same, each trial ending once its outcome is decided (what ``unidex-bench
  evaluate`` runs for a local policy; the same success_once, tested);
- the policy in this process beside an AsyncVectorEnv (``evaluate``: remote policies and the Python
  API), trials ending once decided.
The projection uses the shipped path.
Run: .venv/bin/python benchmarks/bench_evaluate.py [--trials 20] [--workers 2]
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


def seconds(workers: int, n: int, objects, in_workers: bool, stop_when_decided: bool) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        if in_workers:
            evaluate_in_workers(dict(spec="reference_replay"), ReferenceReplayPolicy(), trials(objects, 1, n),
                                Path(tmp) / "r.jsonl", workers=workers, progress=False,
                                stop_when_decided=stop_when_decided)
        else:
            evaluate(ReferenceReplayPolicy(), trials(objects, 1, n), Path(tmp) / "r.jsonl", workers=workers,
                     progress=False, stop_when_decided=stop_when_decided)
        return time.perf_counter() - t


def rate(workers: int, n: int, objects, in_workers: bool = False, stop_when_decided: bool = True) -> tuple[float, float]:
    """(steady-state trials/min, start-up seconds) from a run of n/4 and a run of n trials per object."""
    short, long_ = max(1, n // 4), n
    t_short, t_long = (seconds(workers, k, objects, in_workers, stop_when_decided) for k in (short, long_))
    per_trial = (t_long - t_short) / (len(objects) * (long_ - short))
    return 60.0 / per_trial, t_short - per_trial * len(objects) * short


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=20, help="trials per object")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    objects = ["005_tomato_soup_can", "021_bleach_cleanser"]
    single, _ = rate(1, args.trials, objects, stop_when_decided=False)
    previous, _ = rate(args.workers, args.trials, objects, in_workers=True, stop_when_decided=False)
    parallel, startup = rate(args.workers, args.trials, objects, in_workers=True)
    beside, _ = rate(args.workers, args.trials, objects)
    minutes = FULL_PROTOCOL / parallel + startup / 60
    print(f"single process, full episodes (reference): {single:6.1f} trials/min")
    print(f"{args.workers} workers, policy inside, full episodes:  {previous:6.1f} trials/min  "
          f"({previous / single:.2f}x the reference)")
    print(f"{args.workers} workers, policy inside, end when decided: {parallel:6.1f} trials/min  "
          f"({parallel / single:.2f}x the reference, {parallel / previous:.2f}x full episodes), start-up {startup:.0f} s")
    print(f"{args.workers} workers, policy beside, end when decided: {beside:6.1f} trials/min  "
          f"({beside / single:.2f}x the reference)")
    print(f"projected full protocol ({FULL_PROTOCOL} trials): {minutes:.0f} min  (target <= 60 min on 2 cores)")


if __name__ == "__main__":
    main()
