"""Multimodality, measured: which grasp family the demonstrations teach, and which one a generalist's
deployed prediction follows (``references.families``).

Most objects' references close from two sides, and an episode's reference is drawn from its seed and not
observed. ``demonstration_families`` counts the kept demonstrations per family; ``deployed_families``
runs a checkpoint's own deployment (its ``select_action``: ACT's z = 0 chunks with or without temporal
ensembling, DP's plans, BC-T's sampled mode) teacher-forced on validation demonstrations, all of an
object's at once as a batch of environments, from step 0 to the reference's closing step, and classifies
the wrist target it commands at that step beside the demonstration's own. A prediction that follows
neither of the object's families (``neither``: the side no reference of it closes from) or lands within
``LATERAL_M`` of the middle is what a model averaging two modes produces. Teacher-forced: the policy sees
the demonstration's observations, not the states its own actions would reach.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from unidex_bench.agents.action_layout import WRIST_POS
from unidex_bench.baselines.dataset import DemonstrationDataset
from unidex_bench.references.families import (LATERAL_M, close_step, grasp_family, offset_in_reference_frame,
                                              set_families)


def _references_of(ds: DemonstrationDataset, pools: dict) -> None:
    missing = sorted({t.object_id for t in ds.trajectories if t.reference_index is None})
    if missing:
        raise ValueError(f"{ds.root}: the demonstrations of {missing} do not record which reference they followed "
                         "(collections made before episodes recorded info['reference']); collect them again")
    absent = sorted({t.object_id for t in ds.trajectories} - set(pools))
    if absent:
        raise ValueError(f"no references given for {absent}: pass the pools of the set they were collected on")


def demonstration_families(ds: DemonstrationDataset, pools: dict) -> dict[str, dict[str, int]]:
    """object id -> family -> kept demonstrations following a reference of that family."""
    _references_of(ds, pools)
    fam = set_families(pools)
    out: dict[str, Counter] = {}
    for t in ds.trajectories:
        out.setdefault(t.object_id, Counter())[fam[t.object_id][t.reference_index]] += 1
    return {o: dict(sorted(c.items())) for o, c in sorted(out.items())}


def deployed_families(policy, ds: DemonstrationDataset, pools: dict) -> list[dict]:
    """Per object of ``ds`` (a split whose ``obs_keys`` hold the policy's keys and ``object_pose``): how
    many of its trajectories' deployed wrist targets at the closing step follow the demonstration's
    family, another of the object's families, or neither, and how far they land from the
    demonstration's target."""
    _references_of(ds, pools)
    if "object_pose" not in ds.obs_keys:
        raise ValueError("deployed_families needs the dataset's object_pose (the placement) among its obs_keys")
    fam = set_families(pools)
    by_object: dict[str, list[int]] = {}
    for i, t in enumerate(ds.trajectories):
        by_object.setdefault(t.object_id, []).append(i)
    rows = []
    for object_id, idx in sorted(by_object.items()):
        refs = [pools[object_id][ds.trajectories[i].reference_index] for i in idx]
        arrays = [ds._load(i, ("actions", *ds.obs_keys)) for i in idx]
        lengths = [len(a["actions"]) for a in arrays]
        closes = [min(close_step(r), n - 1) for r, n in zip(refs, lengths)]
        policy.reset(len(idx), keys=[ds.trajectories[i].seed for i in idx])
        commanded = np.zeros((len(idx), 3))
        for t in range(max(closes) + 1):
            obs = {k: np.stack([a[k][min(t, n)] for a, n in zip(arrays, lengths)]) for k in policy.layout}
            action = policy.act(obs)
            for j in np.flatnonzero(np.asarray(closes) == t):
                commanded[j] = action[j, WRIST_POS]
        counts, offsets, misses = Counter(), [], []
        for j, (a, ref, k) in enumerate(zip(arrays, refs, closes)):
            pose = a["object_pose"]
            taught = grasp_family(offset_in_reference_frame(ref, a["actions"][k, WRIST_POS], pose[k, :3], pose[0, 3:]))
            off = offset_in_reference_frame(ref, commanded[j], pose[k, :3], pose[0, 3:])
            got = grasp_family(off)
            counts["demonstration_follows_reference"] += taught == fam[object_id][ds.trajectories[idx[j]].reference_index]
            counts["same" if got == taught else "other" if got in fam[object_id] else "neither"] += 1
            counts["within_lateral_of_middle"] += bool(abs(off[1]) < LATERAL_M and taught in ("+y", "-y"))
            offsets.append(off.tolist())
            misses.append(float(np.linalg.norm(commanded[j] - a["actions"][k, WRIST_POS])))
        rows.append(dict(object_id=object_id, trajectories=len(idx), families=sorted(set(fam[object_id])),
                         **{k: int(counts[k]) for k in ("same", "other", "neither", "within_lateral_of_middle",
                                                         "demonstration_follows_reference")},
                         median_wrist_error_m=float(np.median(misses)), deployed_offsets_m=offsets))
    return rows


def measure_families(policy, data: Path, split: str = "val") -> dict:
    """``demonstration_families`` on a checkpoint's training split and ``deployed_families`` on ``split``
    (its split and subset, ``per_object``, as its training recorded them), on the references of the set
    its demonstrations were collected on."""
    from unidex_bench.references.sets import resolve_reference_set

    train_cfg = policy.provenance["training"]["config"]["train"]
    subset = dict(val_fraction=train_cfg["val_fraction"], per_object=train_cfg.get("per_object"), normalize=False)
    keys = tuple(dict.fromkeys((*policy.layout, "object_pose")))
    taught = DemonstrationDataset(data, "train", obs_keys=keys, **subset)
    held_out = DemonstrationDataset(data, split, obs_keys=keys, **subset)
    references = resolve_reference_set(policy.trained_reference_set)
    objects = sorted({t.object_id for t in taught.trajectories + held_out.trajectories})
    pools = {o: references.pool(o) for o in objects}
    return dict(split=split, reference_set=references.id, temporal_ensemble=policy.temporal_ensemble,
                per_object=train_cfg.get("per_object"), taught=demonstration_families(taught, pools),
                deployed=deployed_families(policy, held_out, pools))
