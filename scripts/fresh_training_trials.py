"""Score the checkpoints that selection chose for two or more training runs on fresh training-seed trials,
paired, to compare the runs without the upward bias of a maximum taken over the selection trials.

Each run's chosen checkpoint and ensembling come from its ``selection/selection.json``; every run is
scored on the same trials (seeds ``block * 1000 + i`` per object, a block of training seeds that neither
selection, 700, nor the fall check, 710, uses), and the first run is compared with each other run by the
paired exact test. Records land under ``<out>/records/<name>.jsonl`` (resumable).

    .venv/bin/python scripts/fresh_training_trials.py --trials 20 --out outputs/fresh_trials \\
        --runs paper_recipe=outputs/scaling/cpu/runs/act_pcd_contact_200per_object \\
               proprio_dropout_0.5=outputs/dev/act_pcd_contact_200per_object_pd05
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

FRESH_BLOCK = 730  # trial seeds 730000 + i


def chosen_checkpoint(run: Path) -> tuple[Path, bool | None, dict]:
    """The folder of the checkpoint a run's selection chose, its ensembling, and the selection."""
    from unidex_bench.evaluation.fall_check import checkpoint_dir

    path = run / "selection" / "selection.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run}: no selection/selection.json; run `unidex-bench select {run} --objects ...` first")
    selection = json.loads(path.read_text())
    row = next(r for r in selection["checkpoints"] if r["checkpoint"] == selection["chosen"])
    return checkpoint_dir(run, row["checkpoint"]), row.get("temporal_ensemble"), selection


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, metavar="NAME=RUN", help="training runs, the first the reference")
    ap.add_argument("--trials", type=int, default=20, help="trials per object")
    ap.add_argument("--block", type=int, default=FRESH_BLOCK)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("outputs/fresh_trials"))
    args = ap.parse_args()
    from unidex_bench.evaluation.compare import compare_records
    from unidex_bench.evaluation.runner import Simulations
    from unidex_bench.evaluation.select import SELECTION_BLOCK, score_checkpoint
    from unidex_bench.evaluation.stats import paired_difference_interval
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.paths import atomic_write_text
    from unidex_bench.references.sets import reference_set_for_policy

    if args.block in (SELECTION_BLOCK, 710) or args.block >= 1000:
        raise ValueError(f"--block {args.block}: choose a block of training seeds (< 1000) other than selection's "
                         f"({SELECTION_BLOCK}) and the fall check's (710)")
    runs = dict(item.split("=", 1) for item in args.runs)
    chosen = {name: chosen_checkpoint(Path(run)) for name, run in runs.items()}
    objects = {tuple(sel["objects"]) for _, _, sel in chosen.values()}
    if len(objects) != 1:
        raise ValueError(f"the runs were selected on different objects ({sorted(objects)}); compare runs selected alike")
    objects = list(objects.pop())
    scored = {}
    with Simulations() as simulations:
        for name, (folder, ensemble, selection) in chosen.items():
            policy = load_policy(str(folder))
            if ensemble is not None:
                policy.temporal_ensemble = ensemble
            row = next(r for r in selection["checkpoints"] if r["checkpoint"] == selection["chosen"])
            scored[name] = score_checkpoint(policy, str(folder), name, objects, args.trials, args.out,
                                            reference_set_for_policy(policy, None), args.workers, True, simulations,
                                            row["task_version"], block=args.block)
    first, *others = list(runs)
    result = dict(block=args.block, trials_per_object=args.trials, objects=objects,
                  scored={n: dict(checkpoint=str(chosen[n][0]), temporal_ensemble=chosen[n][1],
                                  successes=s["successes"], trials=s["trials"]) for n, s in scored.items()},
                  paired={})
    for other in others:
        s = compare_records(args.out / "records" / f"{other}.jsonl", args.out / "records" / f"{first}.jsonl")["all"]
        lo, hi = paired_difference_interval(s["only_a"], s["only_b"], s["trials"])
        result["paired"][f"{other} - {first}"] = dict(difference=(s["a"] - s["b"]) / s["trials"], ci95=[lo, hi],
                                                      only_a=s["only_a"], only_b=s["only_b"], p_value=s["p_value"],
                                                      trials=s["trials"])
    atomic_write_text(args.out / "fresh_trials.json", json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
