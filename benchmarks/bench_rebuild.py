"""Rebuilding demonstrations from their kept seeds against collecting them, in one run on this machine.

The reference is collection as the scaling curve runs it: candidates in seed order, each successful one
verified by 5 perturbed rollouts, until ``--kept`` are kept. The rebuild (``regenerate_object``) rolls the
kept seeds out once each, recorded, as a machine without the dataset does from an archived manifest. Both
use the scaling curve's cpu teacher of ``--object`` (the published cpu reproduction's specialist), task
version and references, one process each, one after the other. Prints kept per minute for each, the
ratio rebuild / collect, and whether the rebuilt trajectories are the collected ones bit for bit (their
content hash); writes the same as JSON with the code's provenance to ``--out``.

    .venv/bin/python benchmarks/bench_rebuild.py [--object 036_wood_block] [--kept 20] [--out outputs/bench_rebuild]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--object", default="036_wood_block")
    parser.add_argument("--kept", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_rebuild"))
    args = parser.parse_args()

    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.paths import atomic_write_text
    from unidex_bench.reproduction.scaling import ScalingCurve, _teacher_dir, get_scale
    from unidex_bench.specialists.collect import (
        CollectConfig, VerificationConfig, collect_object, regenerate_object, trajectories_sha256,
    )
    from unidex_bench.utils.provenance import provenance

    scale = get_scale("cpu")
    work = args.out / "work"
    shutil.rmtree(work, ignore_errors=True)  # both paths from nothing: neither resumes an earlier run
    teacher = ScalingCurve(scale, work / "curve", progress=False).teachers()[args.object]
    policy = _teacher_dir(teacher)
    cfg = CollectConfig(per_object=args.kept, max_candidates=scale.max_candidates_per_kept * args.kept,
                        references=scale.references, task_version=scale.task_version,
                        verification=VerificationConfig(rollouts=scale.verification_rollouts))
    t0 = time.monotonic()
    collected = collect_object(args.object, policy, work / "collected", cfg, load_policy=load_policy)
    collect_s = time.monotonic() - t0
    t0 = time.monotonic()
    rebuilt = regenerate_object(args.object, policy, work / "rebuilt", collected["kept_seeds"], cfg, load_policy=load_policy)
    rebuild_s = time.monotonic() - t0
    same = trajectories_sha256(work / "collected" / args.object) == trajectories_sha256(work / "rebuilt" / args.object)
    result = dict(object_id=args.object, kept=collected["kept"], candidates=collected["candidates"],
                  verification_rollouts=collected["verification_rollouts"],
                  collect=dict(seconds=round(collect_s, 1), kept_per_min=round(60 * collected["kept"] / collect_s, 2)),
                  rebuild=dict(seconds=round(rebuild_s, 1), kept_per_min=round(60 * rebuilt["kept"] / rebuild_s, 2)),
                  ratio_rebuild_over_collect=round(collect_s / rebuild_s, 2), same_trajectories=same,
                  teacher_sha256=teacher["sha256"], code=provenance())
    print(f"{args.object}: {collected['kept']} kept of {collected['candidates']} candidates "
          f"({collected['verification_rollouts']} verification rollouts)")
    print(f"collect  {result['collect']['kept_per_min']:7.2f} kept/min  ({collect_s:.0f} s)   reference")
    print(f"rebuild  {result['rebuild']['kept_per_min']:7.2f} kept/min  ({rebuild_s:.0f} s)   "
          f"{result['ratio_rebuild_over_collect']:.2f}x; same trajectories bit for bit: {same}")
    atomic_write_text(args.out / f"{args.object}_{args.kept}.json", json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
