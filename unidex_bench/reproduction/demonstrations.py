"""A collection job that a fresh machine rebuilds from its recorded kept seeds, for both runners
(``reproduce``'s demonstrations and the scaling curve's).

The demonstrations stay out of an archive (gigabytes), but a collection's manifest names its kept seeds,
in order, and the content hash of its first N (``prefix_sha256``). A machine without the files rolls each
kept seed out once (no rejected candidates, no verification rollouts: about one rollout per kept
trajectory instead of six or more per candidate) and takes the result for the recorded collection only
where every recorded hash comes out the same (the same processor model); otherwise the rebuilt folder
goes aside and the object is collected afresh, verification and all. A record of fewer than asked is
rebuilt and collected on from its counts.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

from unidex_bench.paths import atomic_write_text


def recorded_collection(manifest: dict | None, per_object: int) -> tuple[dict | None, int]:
    """From the manifest of a collection under the same inputs (here, in the archive or in its published
    folder): the outputs to rebuild from, or None (no kept seeds recorded, or no hash of exactly the
    first ones a rebuild makes, against which the whole rebuild is checked), and how many it rebuilds."""
    prior = manifest["outputs"] if manifest else {}
    rebuildable = min(per_object, len(prior.get("kept_seeds") or ()))
    if rebuildable and str(rebuildable) in prior.get("prefix_sha256", {}):
        return prior, rebuildable
    return None, 0


def earlier_record(manifest: dict) -> dict:
    """What a collection's manifest says of it, for the collection that replaces it to be compared with."""
    o = manifest["outputs"]
    return dict({k: o[k] for k in ("kept", "candidates", "wall_s", "prefix_sha256") if k in o},
                commit=manifest.get("code", {}).get("code_commit"), cpu=manifest.get("code", {}).get("cpu"),
                finished=manifest.get("finished"))


def collect_or_rebuild(object_id: str, policy: str, dataset: Path, cfg, counts: list, progress: bool,
                       load_policy: Callable, recorded: dict | None = None, earlier: dict | None = None) -> dict:
    """Collect ``cfg.per_object`` of ``object_id`` with ``policy`` into ``dataset``, and record the kept
    seeds and the content sha256 of the first N for each N of ``counts`` (so that a dataset of the same
    teachers, a smaller one say, can be compared with the prefix it should equal).

    ``recorded``: the outputs of a collection under the same inputs (another machine's,
    ``recorded_collection``): its kept seeds are rolled out again and, where every recorded prefix hash
    comes out the same, returned with ``regenerated`` added, or, where it kept fewer than asked, collected
    on from its counts; otherwise (another processor's bits) the rebuilt folder goes aside and the object
    is collected afresh. ``earlier``: a collection recorded without its kept seeds, which this one
    replaces: its prefix hashes are compared with this one's and it is kept in ``earlier_collection``."""
    from unidex_bench.specialists.collect import (
        CollectionState, RegenerationDiverged, collect_object, kept_seeds, regenerate_object, trajectories_sha256,
    )
    from unidex_bench.utils.provenance import cpu_model

    per_object = cfg.per_object
    folder = Path(dataset) / object_id
    rebuilt = None
    if recorded is not None:
        have = kept_seeds(folder) if folder.is_dir() else []
        seeds = recorded["kept_seeds"][:per_object]
        try:
            if have[:len(seeds)] != seeds[:len(have)]:  # left by a collection that kept other seeds
                raise RegenerationDiverged(f"{object_id}: {folder} holds other kept seeds than the recorded collection")
            if len(have) < len(seeds):
                rebuilt = regenerate_object(object_id, policy, dataset, seeds, cfg, progress=progress,
                                            load_policy=load_policy)
            # (else here already: collected on this machine, or rebuilt by a run that was interrupted)
            differ = [n for n, h in sorted(recorded["prefix_sha256"].items(), key=lambda kv: int(kv[0]))
                      if int(n) <= len(seeds) and trajectories_sha256(folder, int(n)) != h]
            why = f"its first {differ[0]} differ from the recorded hash" if differ else None
        except RegenerationDiverged as e:
            rebuilt, why = None, str(e)
        if why is None and len(seeds) >= per_object:
            return dict(recorded, regenerated=dict(kept=len(seeds), wall_s=round((rebuilt or {}).get("wall_s", 0.0), 1),
                                                   cpu=cpu_model(), same_as_recorded=True))
        if why is None:  # the recorded collection kept fewer: collect on from its counts
            state_path = folder / "collection_state.json"
            if not state_path.is_file():
                fields = CollectionState.__dataclass_fields__
                CollectionState(**{k: recorded[k] for k in fields if k in recorded}).save(state_path)
            if rebuilt is not None:
                rebuilt = dict(kept=len(seeds), wall_s=round(rebuilt["wall_s"], 1), cpu=cpu_model())
                print(f"{object_id}: the recorded {len(seeds)} rebuilt from their kept seeds; collecting on to {per_object}")
        else:
            aside = Path(dataset).parent / "stale" / "dataset" / f"{object_id}.regenerated-different"
            aside.parent.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(aside, ignore_errors=True)
            folder.rename(aside)
            rebuilt = None
            print(f"{object_id}: rebuilt from the recorded kept seeds, {why}; moved aside to {aside}, collecting afresh")
        earlier = earlier or recorded.get("earlier_collection")
    summary = collect_object(object_id, policy, dataset, cfg, progress=progress, load_policy=load_policy)
    if summary["kept"] < per_object:
        raise ValueError(f"{object_id}: {summary['kept']} of {per_object} kept within {cfg.max_candidates} candidates; "
                         "the teacher admits too few (raise the scale's max_candidates_per_kept)")
    # (only the counts collected: a collection asked for fewer than the largest count has no longer prefix)
    summary["prefix_sha256"] = {str(n): trajectories_sha256(folder, n) for n in counts if n <= summary["kept"]}
    if rebuilt is not None:
        summary["rebuilt_from_kept_seeds"] = rebuilt
    if earlier is not None:
        both = sorted(set(summary["prefix_sha256"]) & set(earlier.get("prefix_sha256", {})), key=int)
        same = [n for n in both if summary["prefix_sha256"][n] == earlier["prefix_sha256"][n]]
        summary["earlier_collection"] = dict(earlier, same_prefixes=same,
                                             different_prefixes=[n for n in both if n not in same])
        if len(same) < len(both):
            print(f"{object_id}: the first {[n for n in both if n not in same][0]} differ from the earlier "
                  f"collection's (commit {earlier.get('commit')}, cpu {earlier.get('cpu')})")
    return summary


class RebuildsCollections:
    """A ``JobRunner`` mix-in: a demonstrations job rebuilt from a recorded collection's kept seeds (the same
    bits) keeps that collection's manifest (its commit, counts and wall), with the rebuild noted in
    ``outputs["regenerated"]``; the archive keeps it as it was."""

    def finish_job(self, job, outputs: dict, wall_s: float) -> dict:
        if job.stage != "demonstrations" or not outputs.get("regenerated"):
            return super().finish_job(job, outputs, wall_s)
        recorded = self.current(job)
        manifest = dict(recorded, outputs=dict(recorded["outputs"], regenerated=outputs["regenerated"]))
        atomic_write_text(self.manifest_path(job), json.dumps(manifest, indent=1, default=str))
        self.manifest_path(job, started=True).unlink(missing_ok=True)
        self.log(f"[demonstrations] {job.name}: the first {outputs['regenerated']['kept']} rebuilt from the recorded kept "
                 f"seeds in {outputs['regenerated']['wall_s'] / 60:.1f} min, the same trajectories as collected")
        return manifest["outputs"]
