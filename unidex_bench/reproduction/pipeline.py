"""`unidex-bench reproduce`: Table 4.1 end to end, as an ordered list of resumable stages.

    references -> specialists (each chosen on training seeds) -> demonstrations -> baselines
    -> multi-task RL -> evaluation -> tables -> publish

A plain ordered list, not a DAG engine: each stage is a list of jobs (one per object, baseline or
policy), run by ``jobs.JobRunner`` with their manifests. A job's *inputs* (its configuration, the
reference set's hash, the code's outcome versions and the hashes of the upstream artifacts it reads) are
hashed into its key; it is skipped while the key is unchanged and its outputs exist. A job that stopped
part way resumes, because every command under it resumes (training from its checkpoint, collection from
its shards, evaluation trial by trial). This module is what Table 4.1 runs: its stages, their jobs and
what each job does; ``costs`` writes the plan and the costs (``--dry-run`` prints every job, its
configuration and its projected cost from ``scales.RATES`` without running anything).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

from unidex_bench.leaderboards.front_page import in_front, write_front_page
from unidex_bench.paths import REPO_ROOT, atomic_write_bytes, atomic_write_text, file_sha256
from unidex_bench.reproduction.costs import format_costs, format_plan, format_revision
from unidex_bench.reproduction.demonstrations import RebuildsCollections, collect_or_rebuild, recorded_collection
from unidex_bench.reproduction.jobs import Job, JobRunner, copy_path, manifests
from unidex_bench.reproduction.scales import RATES, ReproductionScale, baseline_label
from unidex_bench.reproduction.tables import publish, write_tables
from unidex_bench.utils.provenance import source_sha256

# The code that renders the tables and the published folder: part of those jobs' keys, so that a change
# to it makes them again (their inputs, the records, may be unchanged)
TABLES_CODE = ("unidex_bench.reproduction.tables", "unidex_bench.evaluation.results", "unidex_bench.evaluation.stats",
               "unidex_bench.evaluation.compare", "unidex_bench.specialists.curves")
PUBLISH_CODE = ("unidex_bench.reproduction.tables", "unidex_bench.reproduction.pipeline",
                "unidex_bench.leaderboards.front_page")
# The dataset's card and README: published with the tables (the dataset itself is regenerated, not archived)
DATASET_CARD_FILES = ("dataset/dataset_card.json", "dataset/README.md")
REGENERATED_CARDS = "dataset/regenerated"  # the cards of datasets regenerated with other trajectories
STAGES = ("references", "specialists", "demonstrations", "baselines", "multitask", "evaluation", "tables", "publish")


@dataclass
class Pipeline(RebuildsCollections, JobRunner):
    """The stages of one scale under ``out``. ``archive``: a folder (committed with the repository) where
    each finished job's portable files go, and from where a fresh machine restores them, so a run that
    spans machines loses only what is cheap to redo: the dataset, rebuilt from its collections' recorded
    kept seeds with the archived specialists (``demonstrations``), or collected again from them where no
    seeds were recorded."""

    scale: ReproductionScale
    out: Path
    archive: Path | None = None
    publish_to: Path = Path("leaderboards/reproduction")
    progress: bool = True
    log: Callable[[str], None] = print
    rates: dict = field(default_factory=lambda: dict(RATES))  # the projections' rates (``--rates``: measured elsewhere)
    rates_source: str = "the rates in `unidex_bench/reproduction/scales.py` (measured on 2 CPU cores)"

    stage_order = STAGES

    def stage_command(self, stage: str) -> str:
        return f"`unidex-bench reproduce --scale {self.scale.name} --stages {stage}`"

    def restore(self) -> int:
        """Copy archived jobs whose files are not here (a fresh machine, or a new ``out``), and the card of
        a dataset collected on another machine; returns how many jobs."""
        if not self.has_archive:
            return 0
        restored = self.restore_jobs()
        if not self._dataset_complete():  # the card of the dataset collected on another machine, for publishing
            for rel in DATASET_CARD_FILES:
                if self.archived_file(rel).is_file():
                    copy_path(self.archived_file(rel), self.out / rel)
        return restored

    # ---- the stages' jobs ----------------------------------------------------------------------------
    def jobs(self, stage: str) -> list[Job]:
        return getattr(self, f"_{stage}_jobs")()

    def _versions(self) -> dict:
        from unidex_bench.evaluation.protocol import PROTOCOL_VERSION
        from unidex_bench.tasks.grasp_lift import TASK_VERSION

        return dict(task=TASK_VERSION, protocol=PROTOCOL_VERSION)

    def _references(self) -> dict | None:
        return self._chosen("references", "set")

    def _references_jobs(self) -> list[Job]:
        s = self.scale
        objects = list(s.objects) + list(s.unseen_objects)
        return [Job("references", "set", dict(set=s.references, objects=objects, versions=self._versions()),
                    _reference_card, (s.references, objects, self.out / "references"), paths=("references",),
                    projected_s=30.0)]

    def _specialist_recipe(self, object_id: str) -> dict:
        from unidex_bench.specialists.config import SpecialistConfig

        refs = self._references()
        cfg = SpecialistConfig(object_ids=[object_id], references=refs["id"] if refs else self.scale.references,
                               **self.scale.specialist_config(object_id))
        return cfg.to_dict()

    def _specialists_jobs(self) -> list[Job]:
        s, refs, jobs = self.scale, self._references(), []
        for o in s.objects:
            recipe = self._specialist_recipe(o)
            frames = recipe["updates"] * recipe["num_envs"] * recipe["rollout_steps"]
            checkpoints = recipe["updates"] // recipe["snapshot_every"] + 1
            cost = frames / self.rates["ppo_transitions_per_s"] + checkpoints * s.selection_trials * 60 / self.rates["state_trials_per_min"]
            inputs = dict(recipe=recipe, references=refs and refs["sha256"], versions=self._versions(),
                          selection_trials=s.selection_trials, early_stop_rate=s.early_stop_rate)
            jobs.append(Job("specialists", o, inputs, _train_and_select_specialist,
                            (recipe, self.out, f"specialists/{o}", s.selection_trials, s.early_stop_rate, s.workers,
                             self.progress), paths=(f"specialists/{o}",), projected_s=cost,
                            waits_for=None if refs else "references"))
        return jobs

    def _chosen(self, stage: str, name: str) -> dict | None:
        """The outputs of a job that is done under its current inputs (a manifest left by other inputs is
        not: what it made is stale)."""
        m = self.finished(stage, name)
        if m is None:
            return None
        job = next(j for j in self.jobs(stage) if j.name == name)
        return m["outputs"] if self.is_done(job) else None

    def _candidates(self, rate: float | None) -> int:
        s = self.scale
        admitted = max((rate if rate is not None else (s.early_stop_rate or 0.9)) ** (1 + s.verification_rollouts),
                       1.0 / s.max_candidates_per_kept)
        return max(s.min_candidates, math.ceil(s.candidate_margin * s.demonstrations_per_object / admitted))

    def _demonstrations_jobs(self) -> list[Job]:
        s, refs, jobs = self.scale, self._references(), []
        for o in s.objects:
            chosen = self._chosen("specialists", o)
            rate = chosen["selection_rate"] if chosen else None
            candidates = self._candidates(rate)
            inputs = dict(policy_sha256=chosen and chosen["checkpoint_sha256"], per_object=s.demonstrations_per_object,
                          max_candidates=candidates, verification_rollouts=s.verification_rollouts, references=refs and refs["sha256"],
                          versions=self._versions())
            policy = chosen and str(self.out / chosen["checkpoint"])
            job = Job("demonstrations", o, inputs, _collect, paths=(f"dataset/{o}",),
                      projected_s=self._collection_s(rate, candidates), waits_for=None if chosen else "specialists")
            # a collection recorded under these inputs (here, or in the archive: another machine's) with its
            # kept seeds: a machine without the files rebuilds them from the seeds, about one rollout per
            # kept trajectory, instead of collecting and verifying every candidate again (a collection
            # keeps the count asked, an input here, so a recorded one is rebuilt whole)
            recorded, rebuildable = recorded_collection(self.current(job), s.demonstrations_per_object)
            if recorded is not None:
                job.projected_s = 60 * rebuildable / self.rates["rebuilt_per_min_per_process"]
            job.args = (o, policy, self.out / "dataset", s.demonstrations_per_object, candidates, refs and refs["id"],
                        s.verification_rollouts, self.progress, recorded)
            jobs.append(job)
        return jobs

    def _collection_s(self, rate: float | None, candidates: int) -> float:
        """One process's time for one object: a candidate runs until its first failed rollout (of 1 + the
        verification rollouts, n), and about p^n of candidates are kept; a rollout's cost is RATES' kept
        trajectory (6 rollouts) over 6."""
        s = self.scale
        p = rate if rate is not None else (s.early_stop_rate or 0.9)
        rollout_s = 60 / (self.rates["kept_per_min_at_full_success"] / 2) / 6
        n = 1 + s.verification_rollouts
        rollouts_per_candidate = sum(p ** i for i in range(n))
        needed = min(candidates, s.demonstrations_per_object / max(p ** n, 1e-9))
        return needed * rollouts_per_candidate * rollout_s

    def _dataset_key(self) -> str | None:
        """The dataset's identity: its collection jobs' keys (each names the specialist checkpoint it rolls
        out), known as soon as the specialists are, so that a dataset regenerated on another machine is
        the same dataset to the jobs downstream of it."""
        jobs = self._demonstrations_jobs()
        if any(j.waits_for for j in jobs):
            return None
        return hashlib.sha256("".join(j.key for j in jobs).encode()).hexdigest()[:16]

    def _dataset_complete(self) -> bool:
        """Every collection job finished under its current inputs: a baseline trains on the whole dataset."""
        return all(self.is_done(j) for j in self._demonstrations_jobs())

    def _baselines_jobs(self) -> list[Job]:
        from unidex_bench.baselines.common import BaselineConfig
        from unidex_bench.baselines.registry import ZOO
        from unidex_bench.paths import baseline_config_path

        s, data, jobs = self.scale, self._dataset_key(), []
        complete = data is not None and self._dataset_complete()
        for name in s.baselines:
            base = BaselineConfig.load(baseline_config_path(name, s.baseline_scale))
            family = ZOO[name][0]
            rate_key = "act_state" if name in ("act_state", "act_state_contact") else family
            cost = base.train.steps * base.train.batch_size / self.rates["train_samples_per_s"][rate_key]
            for i in range(s.baseline_seeds.get(name, 1)):
                # seed 0 is the configuration file as it is; seed i shifts its training seed by i
                cfg = base if i == 0 else replace(base, train=replace(base.train, seed=base.train.seed + i))
                label = baseline_label(name, i)
                jobs.append(Job("baselines", label, dict(config=cfg.to_dict(), dataset=data, versions=self._versions()),
                                _train_baseline, (cfg.to_dict(), self.out, f"baselines/{label}", self.progress),
                                paths=(f"baselines/{label}",), projected_s=cost,
                                waits_for=None if complete else "demonstrations"))
        return jobs

    def _multitask_recipe(self) -> tuple[dict, bool]:
        """Multi-task RL with the specialists' transitions together (as the paper does); before the
        specialists finish, the frames they are configured for."""
        from unidex_bench.specialists.config import SpecialistConfig

        s, refs = self.scale, self._references()
        frames, known = 0, True
        for o in s.objects:
            chosen = self._chosen("specialists", o)
            if chosen:
                frames += chosen["frames"]
            else:
                r = self._specialist_recipe(o)
                frames += r["updates"] * r["num_envs"] * r["rollout_steps"]
                known = False
        base = dict(s.multitask)
        per_update = base["num_envs"] * base["rollout_steps"]
        if "updates" not in base:
            base["updates"] = max(1, math.ceil(frames / per_update))
        cfg = SpecialistConfig(object_ids=list(s.objects), references=refs["id"] if refs else s.references, **base)
        return cfg.to_dict(), known

    def _multitask_jobs(self) -> list[Job]:
        s, refs = self.scale, self._references()
        recipe, known = self._multitask_recipe()
        frames = recipe["updates"] * recipe["num_envs"] * recipe["rollout_steps"]
        checkpoints = recipe["updates"] // recipe["snapshot_every"] + 1
        cost = frames / self.rates["ppo_transitions_per_s"] + checkpoints * s.multitask_selection_trials * len(s.objects) * 60 / self.rates["state_trials_per_min"]
        inputs = dict(recipe=recipe, references=refs and refs["sha256"], versions=self._versions(),
                      selection_trials=s.multitask_selection_trials)
        return [Job("multitask", "multitask_rl", inputs, _train_and_select_specialist,
                    (recipe, self.out, "multitask", s.multitask_selection_trials, None, s.workers, self.progress),
                    paths=("multitask",), projected_s=cost, waits_for=None if known and refs else "specialists")]

    def _evaluation_jobs(self) -> list[Job]:
        s, refs, jobs = self.scale, self._references(), []
        ev = self.out / "evaluation"

        def add(label, policy, sha, objects, trials, rate, waits, upstream=None):
            # the policy: its checkpoint's sha256, or the key of the job that trains it (a baseline, whose
            # checkpoint stays out of the archive), or its name (a built-in policy)
            inputs = dict(policy_sha256=sha, upstream=upstream, policy=None if sha or upstream else policy,
                          objects=list(objects), seeds=s.eval_seeds,
                          trials=trials, references=refs and refs["sha256"], versions=self._versions())
            jobs.append(Job("evaluation", label, inputs, _evaluate,
                            (policy, list(objects), s.eval_seeds, trials, s.workers, ev, label, refs and refs["id"],
                             s.eval_device, self.progress),
                            paths=(f"evaluation/records/{label}.jsonl", f"evaluation/records/{label}.identity.json",
                                   f"evaluation/runs/{label}.json"),
                            projected_s=len(objects) * s.eval_seeds * trials * 60 / rate, waits_for=waits))

        add("reference_replay", "reference_replay", None, s.objects, s.eval_trials, self.rates["state_trials_per_min"],
            None if refs else "references")
        for o in s.objects:
            chosen = self._chosen("specialists", o)
            add(f"specialist_{o}", chosen and str(self.out / chosen["checkpoint"]), chosen and chosen["checkpoint_sha256"],
                [o], s.eval_trials, self.rates["state_trials_per_min"], None if chosen else "specialists")
        from unidex_bench.baselines.registry import ZOO

        for job in self._baselines_jobs():
            name = job.inputs["config"]["name"]
            visual = ZOO[name][0] == "act" and name not in ("act_state", "act_state_contact")
            rate = self.rates["visuotactile_trials_per_min"] if visual else self.rates["state_trials_per_min"]
            for label, objects, trials in ((job.name, s.objects, s.eval_trials_generalist),
                                           (f"{job.name}_unseen", s.unseen_objects, s.eval_trials_unseen)):
                if objects and trials:
                    # keyed by the training job's key as soon as the dataset's identity is known (the job
                    # need not have run here: its evaluation may be restored from the archive)
                    add(label, str(self.out / "baselines" / job.name), None, objects, trials, rate,
                        None if self.is_done(job) else "baselines", upstream=job.key if job.inputs["dataset"] else None)
        m = self._chosen("multitask", "multitask_rl")
        add("multitask_rl", m and str(self.out / m["checkpoint"]), m and m["checkpoint_sha256"], s.objects,
            s.eval_trials_generalist, self.rates["state_trials_per_min"], None if m else "multitask")
        return jobs

    def _tables_jobs(self) -> list[Job]:
        evals = self._evaluation_jobs()
        done = [self.finished("evaluation", j.name) if self.is_done(j) else None for j in evals]
        keys = [d["key"] for d in done if d]
        # and what the records hold: records moved aside and made again under the same key write new tables
        records = {j.name: file_sha256(self.out / j.paths[0]) for j, d in zip(evals, done) if d}
        return [Job("tables", "table_4_1", dict(evaluations=keys, records=records, scale=self.scale.name,
                                                code=source_sha256(*TABLES_CODE)), write_tables,
                    (self.out, self.scale.to_dict()), paths=("tables",), projected_s=60.0,
                    waits_for=None if all(done) else "evaluation")]

    def _publish_jobs(self) -> list[Job]:
        tables = self._tables_jobs()[0]
        done = self.finished("tables", "table_4_1") if self.is_done(tables) else None
        dest = self.publish_to / self.scale.name
        # the manifests of jobs that ran on another machine and were not restored here (a trained baseline)
        archived = [str(p) for p in self.archived_only()] if done else []
        return [Job("publish", "leaderboard", dict(tables=done and done["key"], dest=str(dest),
                                                   code=source_sha256(*PUBLISH_CODE)), self._publish,
                    (dest, archived), paths=(), projected_s=30.0, waits_for=None if done else "tables")]

    def _publish(self, dest: Path, archived: list[str]) -> dict:
        """Publish into ``dest``; then the archive keeps no second copy of what ``dest`` holds byte for byte
        (a fresh machine restores those files from ``dest``), and the front page is rebuilt where ``dest`` is
        one of the repository's boards. The dataset card published is the archive's first one (the
        dataset the first rows trained on), with the cards of regenerated datasets beside it."""
        cards = {}  # read before publishing: the archive's copy may be the one published before, at dest
        if self.archive is not None:
            cards = {rel: self.archived_file(rel).read_bytes() for rel in DATASET_CARD_FILES if self.archived_file(rel).is_file()}
            regenerated = self.archived_file(REGENERATED_CARDS)
            cards.update({str(Path(REGENERATED_CARDS) / p.relative_to(regenerated)): p.read_bytes()
                          for p in (sorted(regenerated.rglob("*")) if regenerated.is_dir() else []) if p.is_file()})
        outputs = publish(self.out, dest, archived)
        for rel, data in cards.items():
            atomic_write_bytes(dest / rel, data)
        # (the dataset's card is archived outside any job's files)
        dropped = self.drop_published_copies(dest, also=(*DATASET_CARD_FILES, REGENERATED_CARDS))
        if dropped or (self.archive is not None and (self.archive / "manifests").is_dir()):
            outputs["archive_duplicates_dropped"] = dropped
        if in_front(dest):  # into the repository's leaderboards/: the index and the front page list the new rows
            write_front_page(REPO_ROOT)
        return outputs

    def _train_baseline_then_evaluate(self, job: Job, evaluate: bool) -> None:
        """Train a baseline, then (``evaluate``) run its evaluations at once: their records (archived) are
        what later stages read, so a run that changes machines loses at most the baseline in progress.
        Whatever its evaluations hold before it trains (restored while one of them was not done, or one
        stopped part way) was made by an earlier checkpoint of the same job and is moved aside first: a
        baseline's rows all score one checkpoint. A baseline trained here already (stopped during its
        evaluations) keeps them: they resume on its checkpoint."""
        trained = self.is_done(job)
        sha = trained and self.finished(job.stage, job.name)["outputs"]["checkpoint_sha256"]
        evaluations = self._evaluations_of(job)  # under the checkpoint trained so far, if any
        for ev in evaluations:
            if trained and _scored_checkpoint(self.out / ev.paths[1]) in (None, sha):
                continue  # nothing yet, or this checkpoint's records: they resume
            if self.manifest_path(ev).is_file() or any((self.out / rel).exists() for rel in ev.paths):
                self.move_aside(ev, ev.key, f"made by another checkpoint of {job.name}" if trained else
                                 f"made by an earlier checkpoint of {job.name}, which trains again")
                self.manifest_path(ev, started=True).unlink(missing_ok=True)  # its time is not the new one's
                if self.archive is not None:
                    self.manifest_path(ev, root=self.archive).unlink(missing_ok=True)
        if trained and evaluate and not all(self.is_done(ev) for ev in evaluations):
            self.log(f"[baselines] {job.name}: trained already; its evaluations run now")
        self.run_job(job)
        if evaluate:
            for ev in self._evaluations_of(job):  # rebuilt: the trained job's key is known now
                self.run_job(ev)

    def _evaluations_of(self, baseline: Job, evaluations: list[Job] | None = None) -> list[Job]:
        """A baselines job's evaluations (the seen objects and the unseen ones), from ``evaluations`` when
        the caller has built them already."""
        labels = (baseline.name, f"{baseline.name}_unseen")
        return [j for j in (self._evaluation_jobs() if evaluations is None else evaluations) if j.name in labels]

    def _baselines_to_train(self) -> list[Job]:
        """The baselines jobs still needed: those with an evaluation not done under its current inputs (a
        baseline's checkpoint stays out of the archive; its evaluations' records are what later stages read)."""
        evaluations = self._evaluation_jobs()
        todo = []
        for j in self._baselines_jobs():
            mine = self._evaluations_of(j, evaluations)
            if not mine or not all(self.is_done(e) for e in mine):  # none configured: train it anyway
                todo.append(j)
        return todo

    # ---- running and planning ------------------------------------------------------------------------
    def plan(self, stages=STAGES) -> list[Job]:
        return [j for stage in stages for j in self.jobs(stage)]

    def run(self, stages=STAGES, only=None) -> None:
        """``only``: job names (as the plan lists them). From the first stage holding one of them on, only
        those run; the stages before it run as usual, since their outputs are those jobs' inputs. A run
        with a time window picks what fits in it (say, the short baselines before a long one)."""
        from tqdm import tqdm

        unknown = [s for s in stages if s not in STAGES]
        if unknown:
            raise ValueError(f"unknown stages {unknown}; the stages, in order: {', '.join(STAGES)}")
        selected = [s for s in STAGES if s in stages]  # in the pipeline's order, whatever the caller's
        only = set(only or ())
        if only:
            planned = self.plan(selected)
            missing = sorted(only - {j.name for j in planned})
            if missing:
                raise ValueError(f"no job named {', '.join(missing)} in the stages run ({', '.join(selected)}); "
                                 "`--dry-run` lists every job by stage and name")
            first = min(STAGES.index(j.stage) for j in planned if j.name in only)
        self.out.mkdir(parents=True, exist_ok=True)
        restored = self.restore()
        if restored:
            self.log(f"restored {restored} finished jobs from {self.archive}")
        plan_md = self.out / "plan.md"
        self.restore_plan()
        if not plan_md.is_file():  # the budget, written down before the first job runs
            atomic_write_text(plan_md, format_plan(self, self.plan()))
        else:  # jobs the scale gained since: appended with their projections, the original budget kept as it was
            text = plan_md.read_text()
            added = [j for j in self.plan() if f"| {j.stage} | {j.name} |" not in text]
            if added:
                atomic_write_text(plan_md, text.rstrip("\n") + "\n\n" + format_revision(self, added))
        if self.archive is not None:
            self.archive_plan()
        for stage in selected:
            jobs = self.jobs(stage)  # after the stages before it ran: their outputs are its inputs
            todo = [j for j in jobs if not self.is_done(j)]
            self.log(f"[{stage}] {len(jobs) - len(todo)} of {len(jobs)} jobs done" + (", running the rest" if todo else ""))
            # (the baselines stage looks even when every baseline is trained: one stopped during its
            # evaluations is evaluated here)
            if stage in ("demonstrations", "baselines") and self.scale.baselines and (todo or stage == "baselines"):
                needed = {j.name for j in self._baselines_to_train()}
                if not needed:
                    # every baseline is evaluated already (say, restored on a fresh machine): neither the
                    # dataset nor their checkpoints are needed downstream
                    if todo:
                        self.log(f"[{stage}] not needed: every baseline's evaluations are done")
                    todo = []
                elif stage == "baselines":
                    # the others are evaluated and their checkpoints not needed; a trained one whose
                    # evaluations were stopped is evaluated here, while its checkpoint (not archived) is
                    # on this machine, not hours later in the evaluation stage
                    todo = [j for j in jobs if j.name in needed]
            if only and STAGES.index(stage) >= first:
                skipped = [j.name for j in todo if j.name not in only]
                todo = [j for j in todo if j.name in only]
                if skipped:
                    self.log(f"[{stage}] only {', '.join(j.name for j in todo) or 'nothing'} (as asked); "
                             f"not now: {', '.join(skipped)}")
            if stage == "demonstrations" and len(todo) > 1 and self.scale.workers > 1:
                self.run_parallel(todo, self.scale.workers)  # one object per process, as `collect --workers` does
            else:
                for job in tqdm(todo, desc=stage, disable=not self.progress or len(todo) < 2):
                    if stage == "baselines":
                        self._train_baseline_then_evaluate(job, evaluate="evaluation" in stages)
                    else:
                        self.run_job(job)
            if stage == "demonstrations" and todo:
                from unidex_bench.specialists.collect import write_card

                # the card of the dataset this one regenerates (collected on another machine, say)
                earlier = self.archived_file("dataset/dataset_card.json") if self.archive is not None else None
                previous = json.loads(earlier.read_text()) if earlier is not None and earlier.is_file() else None
                if previous is not None:  # compared: the objects collected again now, not those kept as they were
                    made = {j.name for j in todo}
                    previous = dict(previous, objects=[r for r in previous.get("objects", []) if r["object_id"] in made])
                card = write_card(self.out / "dataset", [self.finished("demonstrations", o)["outputs"]
                                                         for o in self.scale.objects], previous=previous)
                regenerated = json.loads(card.read_text()).get("regenerated") or {}
                if regenerated.get("different"):
                    self.log(f"[demonstrations] the trajectories of {', '.join(regenerated['different'])} differ from "
                             f"those of the dataset collected on {regenerated['previous_cpu'] or 'an unrecorded processor'} (this processor: "
                             f"{regenerated['cpu']}): baselines trained here train on other data than those "
                             "trained there; the dataset card says so")
                if self.archive is not None:  # the card is published; the dataset is regenerated, not archived
                    self.archive_dataset_card(previous is not None, regenerated)
            atomic_write_text(self.out / "costs.md", format_costs(self))

    def archive_dataset_card(self, has_first: bool, regenerated: dict) -> Path | None:
        """Archive the card of the dataset just written under ``out``. The archive keeps the first card,
        that of the dataset the rows trained first were trained on; a dataset regenerated with other
        trajectories (on another processor) has its card written beside it, in
        ``dataset/regenerated/<n>/``, never over it, and once per distinct content. Returns where the card
        went, None when the first one stands for it (``has_first`` and the same trajectories)."""
        if not has_first:
            for rel in DATASET_CARD_FILES:
                copy_path(self.out / rel, self.archive / "files" / rel)
            return self.archive / "files" / DATASET_CARD_FILES[0]
        if not regenerated.get("different"):
            return None
        content = lambda card: {r["object_id"]: r["content_sha256"] for r in json.loads(card.read_text())["objects"]}
        beside = self.archive / "files" / REGENERATED_CARDS
        kept = sorted(beside.glob("*/dataset_card.json")) if beside.is_dir() else []
        for card in kept:
            if content(card) == content(self.out / DATASET_CARD_FILES[0]):
                return card
        folder = beside / str(len(kept) + 1)
        for rel in DATASET_CARD_FILES:
            copy_path(self.out / rel, folder / Path(rel).name)
        return folder / "dataset_card.json"

    def finished_manifests(self) -> list[dict]:
        """Every finished job's manifest under ``out``, and the archive's for jobs not finished here (a fresh
        machine does not restore what it does not need: a trained baseline, the dataset), in stage order."""
        here = {(m["stage"], m["job"]): m for _, m in manifests(self.out, STAGES)}
        for m in self.archived_only().values():
            here[(m["stage"], m["job"])] = m
        order = {s: i for i, s in enumerate(STAGES)}
        return sorted(here.values(), key=lambda m: (order.get(m["stage"], len(STAGES)), m["job"]))

    def archived_only(self) -> dict[Path, dict]:
        """The archive's manifests (path: manifest) of jobs not finished under ``out`` whose keys are the
        current plan's (a job dropped from the scale, or made under other inputs, is not counted)."""
        if not self.has_archive:
            return {}
        keys = {(j.stage, j.name): j.key for j in self.plan(STAGES[:-1])}  # publish's own job asks for these
        local = {(m["stage"], m["job"]) for _, m in manifests(self.out, STAGES)}
        return {path: m for path, m in self.archived_manifests()
                if (m["stage"], m["job"]) not in local and keys.get((m["stage"], m["job"])) == m["key"]}


def _scored_checkpoint(identity: Path) -> str | None:
    """The checkpoint sha256 an evaluation's records were made with (its identity file), None if none."""
    if not identity.is_file():
        return None
    return (json.loads(identity.read_text()).get("policy") or {}).get("checkpoint_sha256")


# ---- what the jobs do (module level: the demonstrations run them in worker processes) ----------------
def _reference_card(name: str, objects: list, folder: Path) -> dict:
    """The set's files and card, as `unidex-bench references build` writes them, and its identity (id,
    seed, sha256 over every object's references), which every later job's inputs name."""
    from unidex_bench.references.pool import reference_set_info
    from unidex_bench.references.sets import SET_CARD, resolve_reference_set

    refs = resolve_reference_set(name)
    pools = {o: refs.pool(o, 0) for o in objects}
    for object_id, pool in pools.items():
        for i, ref in enumerate(pool):
            ref.save(folder / f"{object_id}_{i}")
    atomic_write_text(folder / SET_CARD, json.dumps(refs.card(pools, 0), indent=1, default=str))
    info = reference_set_info(objects, name)
    return dict(info, portable=[f"references/{SET_CARD}"])


def _updates_done(run: Path) -> int:
    from safetensors import safe_open

    path = run / "trainer_state.safetensors"
    if not path.is_file():
        return 0
    with safe_open(str(path), "pt") as f:
        return int(f.metadata()["update"])


def _train_and_select_specialist(recipe: dict, out: Path, rel: str, trials: int, early_stop_rate: float | None,
                                 workers: int, progress: bool) -> dict:
    """Train to each snapshot; with ``early_stop_rate``, score the snapshot on the selection trials (training
    seeds) and stop once it reaches the rate. Then choose among every checkpoint on the same trials
    (`select`, which reuses the records already made)."""
    from unidex_bench.evaluation.select import score_checkpoint, select_checkpoint
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.references.sets import reference_set_for_policy
    from unidex_bench.specialists.checkpoint import load_trainer_state
    from unidex_bench.specialists.config import SpecialistConfig
    from unidex_bench.specialists.ppo import train
    from unidex_bench.tasks.versions import task_version_for_policy

    cfg = SpecialistConfig.from_dict(recipe)
    run = Path(out) / rel
    marker = run / "early_stop.json"
    name = "multitask_rl" if cfg.multi_task else f"specialist_{cfg.object_ids[0]}"

    def check_early_stop(update: int) -> None:
        """Score the snapshot at ``update`` on the selection trials (resuming its records); mark the stop."""
        snap = run / "snapshots" / f"update_{update:04d}"
        if early_stop_rate is None or update >= cfg.updates or not snap.is_dir():
            return
        policy = load_policy(str(snap))
        row = score_checkpoint(policy, str(snap), snap.name, cfg.object_ids, trials, run / "selection",
                               reference_set_for_policy(policy), workers, progress,
                               task_version=task_version_for_policy(policy))  # as `select` scores it
        if row["rate"] >= early_stop_rate:
            atomic_write_text(marker, json.dumps(dict(update=update, rate=row["rate"], rule=f"a snapshot at "
                              f">= {early_stop_rate} on the selection trials stops training"), indent=1))

    update = _updates_done(run)
    if update and update % cfg.snapshot_every == 0 and not marker.is_file():
        check_early_stop(update)  # stopped between the snapshot and its score: score it before going on
    while update < cfg.updates and not marker.is_file():
        update = min(cfg.updates, (update // cfg.snapshot_every + 1) * cfg.snapshot_every)
        train(cfg, run, progress_bar=progress, name=name, until_update=update)
        check_early_stop(update)
    summary = select_checkpoint(run, cfg.object_ids, trials, workers, progress)
    rows = {r["checkpoint"]: r for r in summary["checkpoints"]}
    chosen, last = rows[summary["chosen"]], rows[summary["last"]]
    state = load_trainer_state(run)
    chosen_rel = str(Path(chosen["path"]).resolve().relative_to(Path(out).resolve()))
    replay = summary.get("reference_replay")
    return dict(checkpoint=chosen_rel, checkpoint_sha256=chosen["checkpoint_sha256"], chosen=summary["chosen"],
                selection_rate=chosen["rate"], last_rate=last["rate"], replay_rate=replay and replay["rate"],
                updates=state["update"], frames=state["frames"], train_wall_s=state["wall_s"],
                stopped_early=json.loads(marker.read_text()) if marker.is_file() else None,
                portable=[f"{chosen_rel}/config.json", f"{chosen_rel}/model.safetensors", f"{rel}/selection/selection.json",
                          f"{rel}/selection/records", f"{rel}/logs/scalars"])


def _collect(object_id: str, policy: str, dataset: Path, per_object: int, max_candidates: int, references,
             verification_rollouts: int, progress: bool, recorded: dict | None = None) -> dict:
    """The specialist's collection, or its rebuild from ``recorded`` (``demonstrations.collect_or_rebuild``),
    with the content sha256 of its trajectories, against which a rebuild on another machine is checked."""
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.specialists.collect import CollectConfig, VerificationConfig

    cfg = CollectConfig(per_object=per_object, max_candidates=max_candidates, references=references,
                        verification=VerificationConfig(rollouts=verification_rollouts))
    return collect_or_rebuild(object_id, policy, dataset, cfg, [per_object], progress, load_policy, recorded=recorded)


def _train_baseline(config: dict, out: Path, rel: str, progress: bool) -> dict:
    from unidex_bench.baselines.common import BaselineConfig
    from unidex_bench.baselines.train import train

    run = train(BaselineConfig.from_dict(config), Path(out) / "dataset", Path(out) / rel, progress=progress)
    step = json.loads((run / "config.json").read_text())["training"]["step"]
    return dict(checkpoint=rel, checkpoint_sha256=file_sha256(run / "model.safetensors"), step=step,
                record_files=[f"{rel}/logs", f"{rel}/loss_curve.png", f"{rel}/config.json"])


def _evaluate(policy: str, objects: list, seeds: int, trials: int, workers: int, out: Path, label: str, references,
              device: str, progress: bool) -> dict:
    from unidex_bench.evaluation.run import run_evaluation

    table = run_evaluation(policy, objects, seeds, trials, workers, out, run=label, quiet=not progress,
                           references=references, device=device)
    per = {r["object_id"]: [int(r["successes"]), int(r["trials"])] for _, r in table.iterrows()}
    return dict(per_object=per, records=f"evaluation/records/{label}.jsonl",
                portable=[f"evaluation/records/{label}.jsonl", f"evaluation/records/{label}.identity.json",
                          f"evaluation/runs/{label}.json"])
