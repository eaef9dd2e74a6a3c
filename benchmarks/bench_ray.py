"""The Ray executor's overhead on one machine: trials per minute of reference replay (state observations,
trials that end once decided) on a local two-node Ray cluster, one CPU per node (`LocalCluster`),
against the reference, the local evaluator with 2 worker processes (``evaluate_in_workers``), in the
same run. Goal: >= 0.9x (the engine costs under 10%).

Each path runs 1 and n trials per object in each of several interleaved rounds; the fastest of each is
kept (this host's neighbours slow single runs by up to a third) and the steady-state rate is the slope
between the two, so per-run start-up (worker processes, scenes) is not counted per trial. The cluster
is started once, before the rounds: a lab pays that once per cluster, not per evaluation. The records
of the two paths are checked equal.
Run: .venv/bin/python benchmarks/bench_ray.py [--trials 20] [--rounds 2] [--shard-size 10]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from unidex_bench.evaluation.distributed import LocalCluster, evaluate_on_ray
from unidex_bench.evaluation.policy import ReferenceReplayPolicy
from unidex_bench.evaluation.protocol import trials
from unidex_bench.evaluation.runner import evaluate_in_workers

OBJECTS = ["005_tomato_soup_can", "021_bleach_cleanser"]
REFERENCES = "scripted-v1"  # the set the published ratios were measured on


def run(on_ray: bool, n: int, shard_size: int) -> tuple[float, dict]:
    recipe, ts = dict(spec="reference_replay"), trials(OBJECTS, 1, n)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        if on_ray:
            recs = evaluate_on_ray(recipe, ReferenceReplayPolicy(), ts, Path(tmp) / "r.jsonl", shard_size=shard_size,
                                   progress=False, references=REFERENCES)
        else:
            recs = evaluate_in_workers(recipe, ReferenceReplayPolicy(), ts, Path(tmp) / "r.jsonl", workers=2,
                                       progress=False, references=REFERENCES)
        return time.perf_counter() - t, recs


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=20, help="trials per object of the long run")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved repetitions; the fastest counts")
    parser.add_argument("--shard-size", type=int, default=10)
    args = parser.parse_args()
    paths = {"local evaluator, 2 workers (reference)": False, "Ray, 2 local nodes x 1 CPU": True}
    best = {name: [float("inf"), float("inf")] for name in paths}
    records = {}
    with LocalCluster(nodes=2, cpus_per_node=1):
        for _ in range(args.rounds):
            for name, on_ray in paths.items():
                for j, n in enumerate((1, args.trials)):
                    seconds, records[name] = run(on_ray, n, args.shard_size)
                    best[name][j] = min(best[name][j], seconds)
    local, distributed = records.values()
    assert local == distributed, "the two executors' records differ"
    rates = {}
    for name, (t_short, t_long) in best.items():
        per_trial = (t_long - t_short) / (len(OBJECTS) * (args.trials - 1))
        rates[name] = 60.0 / per_trial
        print(f"{name:<40} {rates[name]:6.1f} trials/min, start-up {t_short - per_trial * len(OBJECTS):.0f} s")
    ratio = rates["Ray, 2 local nodes x 1 CPU"] / rates["local evaluator, 2 workers (reference)"]
    print(f"Ray / local: {ratio:.2f}x  (goal >= 0.9x); records equal trial for trial")


if __name__ == "__main__":
    main()
