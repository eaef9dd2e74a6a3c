"""How far a generalist's deployed prediction lands from its demonstrations, step by step: the wrist
target of a fresh z = 0 chunk (ensembling off, the policy reset before each query), teacher-forced on the
stored observations of its validation demonstrations at a few steps of the episode, by the placement's
offset from the nominal place (the demonstration's seed draws it, as for a trial). Seconds to minutes: no
simulation, training data only (the checkpoint's own validation split and subset).

It separates what the model predicts on the demonstrations' states from what it does in closed loop: a
checkpoint whose teacher-forced errors match another's but whose closed-loop success does not fails on
the states its own actions reach, not on the demonstrations'.

    .venv/bin/python scripts/teacher_forced_errors.py --data outputs/scaling/cpu/dataset \\
        --policies outputs/scaling/cpu/runs/act_pcd_contact_200per_object outputs/scaling/cpu/runs/act_state_contact_200per_object \\
        --out outputs/teacher_forced_errors

Writes ``<out>/teacher_forced_errors.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

STEPS = (0, 10, 25, 50, 80, 120)
OFFSET_BINS_CM = (0.0, 5.0, 10.0, 15.0, 22.0)  # as the placement bins of the published records


def measure(policy_dir: Path, data: Path, steps=STEPS, batch: int = 64) -> dict:
    from unidex_bench.agents.action_layout import WRIST_POS
    from unidex_bench.baselines.dataset import DemonstrationDataset
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.paths import repository_relative
    from unidex_bench.tasks.grasp_lift import placement_from_seed

    policy = load_policy(str(policy_dir))
    policy.temporal_ensemble = False  # each query a fresh chunk: its first action is what is compared
    train = policy.provenance["training"]["config"]["train"]
    ds = DemonstrationDataset(data, "val", obs_keys=tuple(policy.layout), val_fraction=train["val_fraction"],
                              per_object=train.get("per_object"), normalize=False)
    arrays = [ds._load(i, ("actions", *ds.obs_keys)) for i in range(len(ds.trajectories))]
    offsets = np.array([100 * math.hypot(*placement_from_seed(t.seed)[:2]) for t in ds.trajectories])
    errors = {}
    for t in steps:
        err = []
        for start in range(0, len(arrays), batch):
            part = arrays[start:start + batch]
            policy.reset(len(part), keys=list(range(len(part))))
            obs = {k: np.stack([a[k][min(t, len(a["actions"]) - 1)] for a in part]) for k in policy.layout}
            action = policy.act(obs)
            err += [float(np.linalg.norm(action[j, WRIST_POS] - a["actions"][min(t, len(a["actions"]) - 1), WRIST_POS]))
                    for j, a in enumerate(part)]
        errors[t] = np.array(err)
    rows = []
    for t in steps:
        row = dict(step=t, median_cm=round(100 * float(np.median(errors[t])), 2), by_offset={})
        for lo, hi in zip(OFFSET_BINS_CM[:-1], OFFSET_BINS_CM[1:]):
            mine = errors[t][(offsets >= lo) & (offsets < hi)]
            row["by_offset"][f"{lo:g}-{hi:g}"] = dict(n=int(len(mine)), median_cm=round(100 * float(np.median(mine)), 2)
                                                      if len(mine) else None)
        rows.append(row)
    return dict(policy=repository_relative(str(Path(policy_dir).resolve())), trajectories=len(arrays), rows=rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="the demonstrations the checkpoints trained on")
    ap.add_argument("--policies", type=Path, nargs="+", required=True, help="checkpoint folders")
    ap.add_argument("--out", type=Path, default=Path("outputs/teacher_forced_errors"))
    args = ap.parse_args()
    from unidex_bench.paths import atomic_write_text, repository_relative

    results = [measure(p, args.data) for p in args.policies]
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "teacher_forced_errors.json", json.dumps(
        dict(data=repository_relative(str(args.data.resolve())), results=results), indent=1))
    bins = [f"{lo:g}-{hi:g}" for lo, hi in zip(OFFSET_BINS_CM[:-1], OFFSET_BINS_CM[1:])]
    lines = ["# Teacher-forced wrist error of the deployed prediction (validation demonstrations)", "",
             "Median distance, cm, between the wrist target of a fresh z = 0 chunk and the demonstration's at that step; "
             "in brackets by the placement's offset from the nominal place (cm).", "",
             "| policy | trajectories | step | median | " + " | ".join(bins) + " |", "|---|---|---|---|" + "---|" * len(bins)]
    for r in results:
        for row in r["rows"]:
            cells = [f"{b['median_cm']} ({b['n']})" if b["median_cm"] is not None else "-" for b in row["by_offset"].values()]
            lines.append(f"| {Path(r['policy']).name} | {r['trajectories']} | {row['step']} | {row['median_cm']} | " + " | ".join(cells) + " |")
    atomic_write_text(args.out / "teacher_forced_errors.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
