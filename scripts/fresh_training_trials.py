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


def chosen_row(run: Path) -> tuple[dict, list]:
    """The row of the checkpoint a run's selection chose, and the objects it was selected on."""
    path = run / "selection" / "selection.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run}: no selection/selection.json; run `unidex-bench select {run} --objects ...` first")
    selection = json.loads(path.read_text())
    return next(r for r in selection["checkpoints"] if r["checkpoint"] == selection["chosen"]), selection["objects"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, metavar="NAME=RUN", help="training runs, the first the reference")
    ap.add_argument("--trials", type=int, default=20, help="trials per object")
    ap.add_argument("--block", type=int, default=FRESH_BLOCK)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("outputs/fresh_trials"))
    args = ap.parse_args()
    from unidex_bench.evaluation.compare import compare_records
    from unidex_bench.evaluation.fall_check import FALL_CHECK_BLOCK, rescore_selected
    from unidex_bench.evaluation.runner import Simulations
    from unidex_bench.evaluation.select import SELECTION_BLOCK
    from unidex_bench.evaluation.stats import paired_difference_interval
    from unidex_bench.paths import atomic_write_text, repository_relative

    if args.block in (SELECTION_BLOCK, FALL_CHECK_BLOCK) or args.block >= 1000:
        raise ValueError(f"--block {args.block}: choose a block of training seeds (< 1000) other than selection's "
                         f"({SELECTION_BLOCK}) and the fall check's ({FALL_CHECK_BLOCK})")
    runs = {name: Path(run) for name, run in (item.split("=", 1) for item in args.runs)}
    chosen = {name: chosen_row(run) for name, run in runs.items()}
    objects = {tuple(selected_on) for _, selected_on in chosen.values()}
    if len(objects) != 1:
        raise ValueError(f"the runs were selected on different objects ({sorted(objects)}); compare runs selected alike")
    objects = list(objects.pop())
    with Simulations() as simulations:
        scored = {name: rescore_selected(runs[name], row, objects, args.trials, args.out, name, None, args.workers,
                                         True, simulations, args.block) for name, (row, _) in chosen.items()}
    first, *others = list(runs)
    result = dict(block=args.block, trials_per_object=args.trials, objects=objects,
                  scored={n: dict(checkpoint=repository_relative(str(Path(s["path"]).resolve())),
                                  temporal_ensemble=chosen[n][0].get("temporal_ensemble"),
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
