"""Evaluator throughput: trials per minute of reference replay with state observations on this machine,
and the projected time of the full protocol (10 objects x 5 seeds x 100 trials), against the 1-hour
target on 2 cores; the reference is a single-process evaluation of the same trials, measured in the
same run, so the printed ratio is the parallel speed-up.
Run: .venv/bin/python benchmarks/bench_evaluate.py [--trials 20] [--workers 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from unidex_bench.evaluation.policy import ReferenceReplayPolicy
from unidex_bench.evaluation.protocol import trials
from unidex_bench.evaluation.runner import evaluate

FULL_PROTOCOL = 10 * 5 * 100


def rate(workers: int, n: int, objects) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        evaluate(ReferenceReplayPolicy(), trials(objects, 1, n), Path(tmp) / "r.jsonl", workers=workers, progress=False)
        return len(objects) * n / (time.perf_counter() - t) * 60


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=20, help="trials per object")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    objects = ["005_tomato_soup_can", "021_bleach_cleanser"]
    single = rate(1, args.trials, objects)
    parallel = rate(args.workers, args.trials, objects)
    hours = FULL_PROTOCOL / parallel / 60
    print(f"single process (reference): {single:6.1f} trials/min")
    print(f"{args.workers} workers:                {parallel:6.1f} trials/min  (speed-up {parallel / single:.2f}x)")
    print(f"projected full protocol ({FULL_PROTOCOL} trials): {hours * 60:.0f} min  (target <= 60 min on 2 cores)")


if __name__ == "__main__":
    main()
