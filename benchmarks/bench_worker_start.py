"""How long PPO's rollout workers take to start (``WorkerRollouts``: built, each env made and its
observation size reported, then closed), forked from the fork server that has imported their stack
(``utils.processes.preloaded_context``, the default) against the reference, each worker a fresh
spawned interpreter, in the same run. Goal: >= 3x (a short run, a sweep's next object or a
fine-tuning's start waits seconds, not tens of seconds, before its first rollout).

The fork server imports once, at the first forked start; that start is reported on its own, and the
rate compares the later starts, which are what every run after the first in a process gets. The two
ways are interleaved round by round; the fastest of each counts (this host's neighbours slow single
runs by up to a third). Both build the same envs and report the same observation sizes (checked).
Run: .venv/bin/python benchmarks/bench_worker_start.py [--workers 2] [--rounds 3]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import unidex_bench.specialists.rollouts as rollouts

OBJECT = "005_tomato_soup_can"
KWARGS = dict(domain_randomization=False, augment_references=False, reference="scripted-v1")
FORKED = rollouts.preloaded_context


def start_and_close(spawned: bool, workers: int) -> tuple[float, int]:
    rollouts.preloaded_context = (lambda modules: mp.get_context("spawn")) if spawned else FORKED
    try:
        t = time.perf_counter()
        started = rollouts.WorkerRollouts([OBJECT], workers, seed=0, **KWARGS)
        obs_dim = started.obs_dim
        started.close()
        return time.perf_counter() - t, obs_dim
    finally:
        rollouts.preloaded_context = FORKED


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2, help="rollout workers per start (the cpu recipe's 2)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved repetitions; the fastest counts")
    args = parser.parse_args()
    first, dims = start_and_close(False, args.workers)  # the fork server's own start: its imports
    print(f"first forked start (the fork server imports its stack): {first:.1f} s")
    names = {"spawned, a fresh interpreter each (reference)": True, "forked from the preloaded server": False}
    best = {name: float("inf") for name in names}
    for _ in range(args.rounds):
        for name, spawned in names.items():
            seconds, obs_dim = start_and_close(spawned, args.workers)
            assert obs_dim == dims, f"{name}: observation size {obs_dim}, not {dims}"
            best[name] = min(best[name], seconds)
    for name, seconds in best.items():
        print(f"{name:<48} {seconds:6.2f} s to start and close {args.workers} workers")
    ratio = best["spawned, a fresh interpreter each (reference)"] / best["forked from the preloaded server"]
    print(f"forked / spawned start speed: {ratio:.1f}x  (goal >= 3x); the same observation size ({dims})")


if __name__ == "__main__":
    main()
