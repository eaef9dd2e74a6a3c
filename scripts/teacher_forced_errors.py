"""How far a generalist's deployed prediction lands from its demonstrations, step by step: the wrist
target of a fresh z = 0 chunk (ensembling off, the policy reset before each query), teacher-forced on the
stored observations of its validation demonstrations at a few steps of the episode, by the placement's
offset from the nominal place (the demonstration's seed draws it, as for a trial). Seconds to minutes: no
simulation, training data only (the checkpoint's own validation split and subset).

It separates what the model predicts on the demonstrations' states from what it does in closed loop: a
checkpoint whose teacher-forced errors match another's but whose closed-loop success does not fails on
the states its own actions reach, not on the demonstrations'.

It also measures where the prediction takes the object's place from (``scene_sensitivity``): each
validation trajectory's scene input (the cloud, or the object's pose for the state variants) is swapped
with another validation trajectory's of the same object at the same step, everything else kept, and the
change of the predicted wrist target (xy) is regressed on the object's displacement. A slope of 1 means
the scene alone places the wrist; a slope near 0 with small teacher-forced errors means the prediction
reads the placement from proprioception, from the wrist the demonstration has already moved, which a
closed loop has to earn from its own first steps (the copycat problem of behaviour cloning).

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
SCENE_KEYS = ("pcd", "object_pose")  # what the policy sees of the object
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
    keys = tuple(dict.fromkeys((*policy.layout, "object_pose")))  # the object's pose: the swap's displacement
    ds = DemonstrationDataset(data, "val", obs_keys=keys, val_fraction=train["val_fraction"],
                              per_object=train.get("per_object"), normalize=False)
    arrays = [ds._load(i, ("actions", *ds.obs_keys)) for i in range(len(ds.trajectories))]
    offsets = np.array([100 * math.hypot(*placement_from_seed(t.seed)[:2]) for t in ds.trajectories])
    errors, predicted = {}, {}
    for t in steps:
        predicted[t] = _wrist_targets(policy, _observations(policy, arrays, t), batch)
        demonstrated = np.stack([a["actions"][min(t, len(a["actions"]) - 1), WRIST_POS] for a in arrays])
        errors[t] = np.linalg.norm(predicted[t] - demonstrated, axis=1)
    sensitivity = scene_sensitivity(policy, ds, arrays, steps, batch, unswapped=predicted)
    rows = []
    for t in steps:
        row = dict(step=t, scene_slope=sensitivity[t], median_cm=round(100 * float(np.median(errors[t])), 2), by_offset={})
        for lo, hi in zip(OFFSET_BINS_CM[:-1], OFFSET_BINS_CM[1:]):
            mine = errors[t][(offsets >= lo) & (offsets < hi)]
            row["by_offset"][f"{lo:g}-{hi:g}"] = dict(n=int(len(mine)), median_cm=round(100 * float(np.median(mine)), 2)
                                                      if len(mine) else None)
        rows.append(row)
    return dict(policy=repository_relative(str(Path(policy_dir).resolve())), trajectories=len(arrays), rows=rows)


def _observations(policy, arrays, t: int) -> dict[str, np.ndarray]:
    """Every trajectory's stored observation at step ``t`` (its last step where it is shorter)."""
    return {k: np.stack([a[k][min(t, len(a["actions"]) - 1)] for a in arrays]) for k in policy.layout}


def _wrist_targets(policy, obs: dict[str, np.ndarray], batch: int) -> np.ndarray:
    """(N, 3) wrist targets of a fresh chunk per observation, the policy reset before each batch."""
    from unidex_bench.agents.action_layout import WRIST_POS

    out = []
    for start in range(0, len(obs["proprio"]), batch):
        part = {k: v[start:start + batch] for k, v in obs.items()}
        n = len(part["proprio"])
        policy.reset(n, keys=list(range(n)))
        out.append(policy.act(part)[:, WRIST_POS])
    return np.concatenate(out)


def scene_sensitivity(policy, ds, arrays, steps, batch: int = 64, seed: int = 0,
                      unswapped: dict[int, np.ndarray] | None = None) -> dict[int, float]:
    """Per step, the slope of the predicted wrist target's xy change on the object's xy displacement when
    only the scene input is swapped with another validation trajectory of the same object.
    ``unswapped``: the wrist targets already predicted on the trajectories' own observations, per step."""
    objects = np.array([t.object_id for t in ds.trajectories])
    rng = np.random.default_rng(seed)
    partner = np.array([rng.choice(np.flatnonzero((objects == o) & (np.arange(len(objects)) != i)))
                        for i, o in enumerate(objects)])
    scene = [k for k in policy.layout if k in SCENE_KEYS]
    slopes = {}
    for t in steps:
        obs = _observations(policy, arrays, t)
        place = np.stack([a["object_pose"][min(t, len(a["actions"]) - 1), :2] for a in arrays])
        swapped = {**obs, **{k: obs[k][partner] for k in scene}}
        own = unswapped[t] if unswapped is not None else _wrist_targets(policy, obs, batch)
        moved = (_wrist_targets(policy, swapped, batch) - own)[:, :2]
        shift = place[partner] - place
        slopes[t] = round(float((moved * shift).sum() / (shift * shift).sum()), 3)
    return slopes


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
             "in brackets by the placement's offset from the nominal place (cm). Scene slope: how far the predicted wrist "
             "target moves per unit of the object's displacement when only the scene input (cloud or object pose) is swapped "
             "with another validation trajectory's of the same object.", "",
             "| policy | trajectories | step | median | " + " | ".join(bins) + " | scene slope |",
             "|---|---|---|---|" + "---|" * len(bins) + "---|"]
    for r in results:
        for row in r["rows"]:
            cells = [f"{b['median_cm']} ({b['n']})" if b["median_cm"] is not None else "-" for b in row["by_offset"].values()]
            lines.append(f"| {Path(r['policy']).name} | {r['trajectories']} | {row['step']} | {row['median_cm']} | " + " | ".join(cells)
                         + f" | {row['scene_slope']} |")
    atomic_write_text(args.out / "teacher_forced_errors.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
