"""`unidex-bench select`: choose a training run's checkpoint on training seeds, never on the published
evaluation seeds, and keep the records that chose it.

Every snapshot of the run (``snapshots/update_NNNN`` of a specialist, ``snapshots/step_NNNNNN`` of a
baseline) and its last checkpoint are evaluated on the same selection trials: seeds SELECTION_BLOCK *
1000 + i, below the training-seed limit, so they are seeds no evaluation uses. Records go to
``<run>/selection/records/<checkpoint>.jsonl`` (resumable, keyed by identity like every evaluation), and
``<run>/selection/selection.json`` names the chosen checkpoint (the most successes; ties go to the
later one) beside the last one, which is reported too, and beside reference replay (the zero residual)
on the same trials and reference set, the bar a residual specialist has to clear (not a candidate).
"""

from __future__ import annotations

import json
from pathlib import Path

from unidex_bench.evaluation.protocol import MAX_TRIALS_PER_SEED, TRAIN_SEED_LIMIT, Trial
from unidex_bench.evaluation.results import per_object, per_reference
from unidex_bench.evaluation.runner import Simulations, evaluate
from unidex_bench.evaluation.stats import wilson_interval
from unidex_bench.evaluation.submission import load_policy
from unidex_bench.paths import atomic_write_text, file_sha256
from unidex_bench.references.sets import reference_set_for_policy
from unidex_bench.runs.identity import evaluation_identity
from unidex_bench.tasks.versions import TASK_VERSION, task_version_for_policy

SELECTION_BLOCK = 700  # trial seeds 700000 + i
REPLAY_POLICY = "reference_replay"
RESIDUAL_CONTROL = "pd_wrist_fingertip_residual"  # a residual specialist: replay is the zero residual


def selection_trials(objects, trials: int, block: int = SELECTION_BLOCK) -> list[Trial]:
    if not 1 <= trials <= MAX_TRIALS_PER_SEED:
        raise ValueError(f"selection trials per object must be between 1 and {MAX_TRIALS_PER_SEED}, got {trials}")
    if (block + 1) * 1000 > TRAIN_SEED_LIMIT:
        raise ValueError(f"selection block {block} gives seeds at or above the training-seed limit {TRAIN_SEED_LIMIT}")
    return [Trial(o, block, i) for o in objects for i in range(trials)]


def checkpoints(run: Path) -> list[Path]:
    """The run's snapshots in training order, then its last checkpoint (a final snapshot of the same
    weights is not listed twice)."""
    run = Path(run)
    snaps = sorted(p for p in (run / "snapshots").glob("*") if (p / "model.safetensors").is_file())
    if not (run / "model.safetensors").is_file() and not snaps:
        raise FileNotFoundError(f"{run}: no checkpoint (model.safetensors) and no snapshots/ to select from")
    last = [run] if (run / "model.safetensors").is_file() else []
    if last and snaps and file_sha256(snaps[-1] / "model.safetensors") == file_sha256(run / "model.safetensors"):
        snaps = snaps[:-1]  # the snapshot at the last step holds the last checkpoint's weights: scored once, as "last"
    return snaps + last


def score_checkpoint(policy, source: str, label: str, objects, trials: int, out: Path, references, workers: int = 2,
                     progress: bool = True, simulations: Simulations | None = None,
                     task_version: int = TASK_VERSION, block: int = SELECTION_BLOCK) -> dict:
    """One checkpoint on the selection trials: records under ``out/records/<label>.jsonl`` (resumable, so
    a checkpoint scored once, e.g. for early stopping, is not run again by ``select_checkpoint``).
    ``simulations``: reuse the simulation of an earlier call (``runner.Simulations``). ``block``: the
    trials' seed block (seeds block * 1000 + i; another block of training seeds for a fresh score)."""
    objects = list(objects)
    identity = dict(evaluation_identity(policy, source, objects, references, task_version),
                    selection_block=block)
    recs = evaluate(policy, selection_trials(objects, trials, block), Path(out) / "records" / f"{label}.jsonl", workers=workers,
                    progress=progress, identity=identity, references=references, simulations=simulations,
                    task_version=task_version)
    k, n = sum(bool(r["success_once"]) for r in recs.values()), len(recs)
    lo, hi = wilson_interval(k, n)
    table = per_object(recs)
    return dict(checkpoint=label, path=source, checkpoint_sha256=getattr(policy, "checkpoint_sha256", None), successes=k,
                trials=n, rate=k / n, ci_low=lo, ci_high=hi, references=identity["references"], task_version=task_version,
                per_object={r["object_id"]: int(r["successes"]) for _, r in table.iterrows()},
                per_reference={o: {str(i): list(c) for i, c in refs.items()} for o, refs in per_reference(recs).items()})


def best_row(rows: list[dict]) -> dict:
    """The row with the most successes; ties go to the row listed later: the later checkpoint, and at one
    checkpoint the setting listed later (ensembling on)."""
    return max(reversed(rows), key=lambda r: r["successes"])


def select_checkpoint(run: Path, objects, trials: int = 50, workers: int = 2, progress: bool = True,
                      references=None, task_version: int | None = None) -> dict:
    """Evaluate every checkpoint of ``run`` on the selection trials; write and return selection.json.
    ``references``: the reference set (default: the one each checkpoint was trained on); ``task_version``
    likewise (default: the version each was trained on, where its training recorded one; else the current).

    An ACT checkpoint is scored with temporal ensembling off and on, and the setting is chosen with it
    (ensembling has moved a row by 14 points either way, so it is part of what is deployed). The chosen
    checkpoint is written to ``<run>/selected/`` with the chosen setting in its config, so what deploys
    is what was chosen."""
    with Simulations() as simulations:  # every checkpoint scored in one simulation per observation mode
        return _select_checkpoint(Path(run), list(objects), trials, workers, progress, references, task_version,
                                  simulations)


def _select_checkpoint(run: Path, objects: list, trials: int, workers: int, progress: bool, references,
                       task_version: int | None, simulations: Simulations) -> dict:
    out = run / "selection"

    def score(policy, source: str, label: str, used, version: int) -> dict:
        return score_checkpoint(policy, source, label, objects, trials, out, used, workers, progress, simulations,
                                version)

    rows, sets, modes = [], [], []
    for ckpt in checkpoints(run):
        name = "last" if ckpt == run else ckpt.name
        policy = load_policy(str(ckpt))
        settings = [False, True] if getattr(policy, "temporal_ensemble", None) is not None else [None]
        version = task_version_for_policy(policy, task_version)  # by default the version it was trained on
        for ensembled in settings:
            if ensembled is not None:
                policy.temporal_ensemble = ensembled
            sets.append(reference_set_for_policy(policy, references))  # by default the set it was trained on
            modes.append(getattr(policy, "control_mode", None))
            label = name if ensembled is None else f"{name}_{'ensembled' if ensembled else 'not_ensembled'}"
            rows.append(dict(score(policy, str(ckpt), label, sets[-1], version), temporal_ensemble=ensembled))
    best = rows.index(best_row(rows))
    replay = None
    if modes[best] == RESIDUAL_CONTROL:
        replay = score(load_policy(REPLAY_POLICY), REPLAY_POLICY, REPLAY_POLICY, sets[best], rows[best]["task_version"])
    last = [r["checkpoint"] for r in rows if r["path"] == rows[-1]["path"]]  # the last checkpoint, each setting
    summary = dict(objects=objects, trials_per_object=trials,
                   seeds=[SELECTION_BLOCK * 1000, SELECTION_BLOCK * 1000 + trials - 1],
                   chosen=rows[best]["checkpoint"], temporal_ensemble=rows[best]["temporal_ensemble"],
                   last=rows[-1]["checkpoint"], last_settings=last, checkpoints=rows,
                   references=rows[best]["references"], reference_replay=replay,
                   rule="most successes on the selection seeds; ties go to the later checkpoint (and, at one "
                        "checkpoint, to ensembling on)")
    if rows[best]["temporal_ensemble"] is not None:
        summary["selected"] = str(write_selected(Path(rows[best]["path"]), run / "selected", summary))
    atomic_write_text(out / "selection.json", json.dumps(summary, indent=1))
    return summary


def write_selected(source: Path, dest: Path, summary: dict) -> Path:
    """The chosen checkpoint as deployed: its weights, and its config with the chosen ensembling setting and
    how it was chosen (the weights' sha256 is unchanged, so its runs name the same checkpoint)."""
    from unidex_bench.paths import atomic_write_bytes

    config = json.loads((source / "config.json").read_text())
    config["model"]["temporal_ensemble"] = bool(summary["temporal_ensemble"])
    config["selection"] = {k: summary[k] for k in ("chosen", "temporal_ensemble", "objects", "trials_per_object",
                                                    "seeds", "rule")}
    atomic_write_bytes(dest / "model.safetensors", (source / "model.safetensors").read_bytes())
    atomic_write_text(dest / "config.json", json.dumps(config, indent=1))  # last: a torn pair is refused
    return dest
