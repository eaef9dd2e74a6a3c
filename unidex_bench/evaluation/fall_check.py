"""`unidex-bench fall-check`: did a training run fall back from its best snapshot by its last checkpoint?

Selection (``select``) scores every snapshot and the last checkpoint on the same selection trials (seeds
700000 + i) and keeps the most successes. The best of several scores on those trials is biased upward
(the maximum of noisy estimates), so "the last is as good as the best" cannot be read off them. This
scores the best earlier snapshot (as selection ranked them, with the setting chosen for it) and the last
checkpoint (with its own setting chosen the same way) again on fresh trials: seeds FALL_CHECK_BLOCK *
1000 + i, training seeds in a block that neither selection nor any evaluation uses. The two are paired
trial by trial, per object and pooled: the difference last - best with its 95% interval and the exact
McNemar p. "No fall" is the specialists' criterion: the last within ``tolerance`` (5 points) of the best,
on the point estimate; measure it on a run trained with early stopping off, which otherwise ends the run
at its best. Records go to ``<run>/fall_check/records/``, the result to ``<run>/fall_check/fall_check.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

from unidex_bench.evaluation.compare import compare_records
from unidex_bench.evaluation.runner import Simulations
from unidex_bench.evaluation.select import best_row, score_checkpoint
from unidex_bench.evaluation.stats import paired_difference_interval
from unidex_bench.evaluation.submission import load_policy
from unidex_bench.paths import atomic_write_text
from unidex_bench.references.pool import reference_set_info
from unidex_bench.references.sets import reference_set_for_policy

FALL_CHECK_BLOCK = 710  # trial seeds 710000 + i: training seeds, fresh to selection (700000 + i)
TOLERANCE = 0.05


def checkpoint_dir(run: Path, label: str) -> Path:
    """The folder of a selection row's checkpoint: ``last`` is the run, a snapshot is under snapshots/ (an
    ACT row's label carries its ensembling setting, ``_ensembled`` or ``_not_ensembled``)."""
    name = label.removesuffix("_not_ensembled").removesuffix("_ensembled")
    return run if name == "last" else run / "snapshots" / name


def rescore_selected(run: Path, row: dict, objects: list, trials: int, out: Path, label: str, references,
                     workers: int, progress: bool, simulations, block: int) -> dict:
    """Score one row of ``run``'s selection again, with the ensembling selection chose for it, on the
    trials of seed block ``block``; refuses a reference set other than the one its selection ran on."""
    folder = checkpoint_dir(run, row["checkpoint"])
    policy = load_policy(str(folder))
    if row.get("temporal_ensemble") is not None:
        policy.temporal_ensemble = row["temporal_ensemble"]
    used = reference_set_for_policy(policy, references)
    used_id = reference_set_info(objects, used)["id"]
    if used_id != row["references"]["id"]:
        raise ValueError(f"{run}: {row['checkpoint']} was selected on the reference set {row['references']['id']!r}, "
                         f"not on {used_id!r}; pass the set its selection ran on (--references, as given to `select`)")
    return score_checkpoint(policy, str(folder), label, objects, trials, out, used, workers, progress, simulations,
                            row["task_version"], block=block)


def fall_check(run: Path, trials: int = 200, workers: int = 2, progress: bool = True, references=None,
               tolerance: float = TOLERANCE) -> dict:
    """Score the best earlier snapshot and the last checkpoint of ``run`` (as its selection ranked them) on
    ``trials`` fresh training-seed trials per selected object; write and return fall_check.json."""
    run = Path(run)
    path = run / "selection" / "selection.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run}: no selection/selection.json; run `unidex-bench select {run} --objects ...` "
                                "first: the fall check scores again the best snapshot that selection found")
    selection = json.loads(path.read_text())
    rows = selection["checkpoints"]
    last_rows = [r for r in rows if checkpoint_dir(run, r["checkpoint"]) == run]
    earlier = [r for r in rows if r not in last_rows]
    if not last_rows or not earlier:
        raise ValueError(f"{run}: its selection scored {'no last checkpoint' if not last_rows else 'no snapshot before the last'}; "
                         "the fall check compares the last with the best earlier snapshot (train with snapshots on, "
                         "e.g. --snapshot-every, and select again)")
    chosen = dict(best=best_row(earlier), last=best_row(last_rows))
    objects, out = list(selection["objects"]), run / "fall_check"
    scored = {}
    with Simulations() as simulations:
        for role, row in chosen.items():
            scored[role] = rescore_selected(run, row, objects, trials, out, f"{role}_{row['checkpoint']}", references,
                                            workers, progress, simulations, FALL_CHECK_BLOCK)
    paired = compare_records(out / "records" / f"last_{chosen['last']['checkpoint']}.jsonl",
                             out / "records" / f"best_{chosen['best']['checkpoint']}.jsonl")

    def verdict(s: dict) -> dict:
        n = s["trials"]
        difference = (s["a"] - s["b"]) / n
        lo, hi = paired_difference_interval(s["only_a"], s["only_b"], n)
        return dict(last=s["a"], best=s["b"], trials=n, only_last=s["only_a"], only_best=s["only_b"],
                    difference=round(difference, 4), interval=[round(lo, 4), round(hi, 4)],
                    p_value=s["p_value"], within_tolerance=difference >= -tolerance)

    result = dict(run=run.name, objects=objects, trials_per_object=trials,
                  seeds=[FALL_CHECK_BLOCK * 1000, FALL_CHECK_BLOCK * 1000 + trials - 1],
                  best=dict(checkpoint=chosen["best"]["checkpoint"], temporal_ensemble=chosen["best"].get("temporal_ensemble"),
                            selection_successes=chosen["best"]["successes"], selection_trials=chosen["best"]["trials"]),
                  last=dict(checkpoint=chosen["last"]["checkpoint"], temporal_ensemble=chosen["last"].get("temporal_ensemble"),
                            selection_successes=chosen["last"]["successes"], selection_trials=chosen["last"]["trials"]),
                  references=scored["last"]["references"], task_version=scored["last"]["task_version"],
                  tolerance=tolerance, per_object={o: verdict(s) for o, s in paired["objects"].items()},
                  pooled=verdict(paired["all"]),
                  rule=f"the best earlier snapshot and the last checkpoint, as the selection ranked them, scored again "
                       f"on fresh training-seed trials; no fall where last - best >= -{tolerance:g}")
    atomic_write_text(out / "fall_check.json", json.dumps(result, indent=1))
    return result
