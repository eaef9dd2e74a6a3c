"""The generalists' data-scaling curve (`unidex-bench scaling-curve`): success against demonstrations per
object, each point trained for the same number of gradient steps, so that more data is the only change.

    demonstrations -> points: train -> select on training seeds -> evaluate -> grasp modes -> report

- **Demonstrations** are collected once, at the largest count, by the teachers of a published
  reproduction (its manifests name each specialist checkpoint's sha256; the artifact store finds the
  weights), on the task version and reference set those teachers learned. Collection keeps candidates in
  seed order, so a point with N per object trains on each object's first N (``per_object``): the points
  are nested, and growing the collection later changes no smaller point.
- **A point** is one baseline at one count. The largest count is trained also at ``longer`` times the
  steps, so that data and compute separate. Each point's checkpoint (and, for ACT, its temporal
  ensembling) is chosen on training seeds (``select``, seeds 700000 + i), never on evaluation seeds; the
  chosen one and the last checkpoint (with the setting chosen for it the same way) are both evaluated on
  the published seed, the seen objects and the unseen ones. Reference replay and the teachers run on the
  same trials, so every comparison is paired.
- **Grasp modes**: the chosen checkpoint's deployment, teacher-forced on its validation demonstrations,
  classified by grasp family (``baselines.grasp_modes``).
- **The report** (``scaling.md``, ``scaling.json``, ``scaling.png``): macro success with Wilson intervals per
  point, the paired test against replay, the ratio to the teachers' macro, success by placement offset,
  grasp modes, and each point's compute.

A point runs start to finish (train, select, evaluate, modes) before the next starts: a trained checkpoint
stays out of the archive, so a run that moves between machines loses the point in progress. The
demonstrations stay out of it too (gigabytes), but each object's archived manifest names its kept seeds
and its prefix hashes, from which a new machine rebuilds them (``demonstrations``, as ``reproduce`` does).
The records,
selections and mode counts it archives are what the report reads.
A point trained again on another machine is selected afresh, and its selection's key names the trained
weights, so new weights re-run its evaluations too. Publishing drops from the archive what the published
folder holds byte for byte, and a fresh machine restores those files from there. Jobs, keys, manifests
and the archive are ``jobs.JobRunner``'s, as for ``reproduce``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from unidex_bench.paths import REPO_ROOT, atomic_write_text, file_sha256, repository_relative
from unidex_bench.reproduction.costs import hours
from unidex_bench.reproduction.demonstrations import (RebuildsCollections, collect_or_rebuild, earlier_record,
                                                      recorded_collection)
from unidex_bench.reproduction.jobs import UNFINISHED_MANIFESTS, Job, JobRunner, copy_path, manifests
from unidex_bench.reproduction.scales import RATES
from unidex_bench.utils.provenance import source_sha256

POINT_STAGES = ("training", "selection", "evaluation", "modes")  # a point's jobs, in the order they run
ALL_STAGES = ("demonstrations", *POINT_STAGES, "report", "publish")
# The code that renders the report and the published folder: part of those jobs' keys (``source_sha256``)
REPORT_CODE = ("unidex_bench.reproduction.scaling_report", "unidex_bench.evaluation.placements",
               "unidex_bench.evaluation.results", "unidex_bench.evaluation.stats", "unidex_bench.evaluation.compare")
PUBLISH_CODE = ("unidex_bench.reproduction.scaling", "unidex_bench.leaderboards.front_page")
VISUAL = ("act_pcd_contact", "act_pcd_only", "act_onehot_only", "act_token_only")


@dataclass(frozen=True)
class ScalingScale:
    name: str
    baselines: tuple = ("act_pcd_contact", "act_pcd_only", "act_state_contact")
    per_object: tuple = (30, 100, 200)
    steps: int | None = 5000  # every point's gradient steps (None: each configuration's own)
    longer: int | None = 3  # the largest count also at this many times the steps (None: no such point)
    baseline_scale: str = "cpu"  # which configuration files (baselines/configs/<name>_<scale>.json)
    snapshot_every: int = 2500  # the selection's checkpoints (and the last)
    train_precision: str = "fp32"  # or "bf16" (CPU autocast; ``train.precision``): every point alike
    selection_trials: int = 10  # per seen object, training seeds (700000 + i)
    eval_seeds: int = 1  # published seeds
    eval_trials: int = 50  # per seen object and seed
    eval_trials_unseen: int = 20  # per unseen object and seed
    objects: tuple = ()  # the seen objects (empty: all ten)
    unseen_objects: tuple | None = None  # None: the five unseen
    # who teaches: a published reproduction's folder (its specialists) or {object id: policy spec}
    teachers: str | dict = "leaderboards/reproduction/cpu"
    task_version: int = 3
    references: str = "synthesized-v3"
    verification_rollouts: int = 5
    max_candidates_per_kept: int = 20
    workers: int = 2
    notes: tuple = ()

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def seen(self) -> list[str]:
        from unidex_bench.objects.specs import SEEN_OBJECTS

        return list(self.objects or SEEN_OBJECTS)

    @property
    def unseen(self) -> list[str]:
        from unidex_bench.objects.specs import UNSEEN_OBJECTS

        return list(UNSEEN_OBJECTS if self.unseen_objects is None else self.unseen_objects)


SCALES = {
    "cpu": ScalingScale("cpu", notes=(
        "Task version 3 and synthesized-v3, the teachers of the published cpu reproduction "
        "(leaderboards/reproduction/cpu, 78.5% macro on its published seed).",
        "PCD+Contact, PCD Only and State+Contact at 30, 100 and 200 verified demonstrations per object, "
        "5,000 steps each (the cpu configuration's schedule), and 200 per object also at 15,000 steps.",
        "Checkpoints every 2,500 steps, each scored with ensembling off and on on 10 training-seed trials "
        "per object; the chosen and the last checkpoint evaluated on the first published seed, 50 trials "
        "per seen object and 20 per unseen object (the last once when it is the chosen one).")),
    "paper": ScalingScale("paper", per_object=(100, 300, 1000), steps=None, longer=None, baseline_scale="paper",
                          snapshot_every=10_000, selection_trials=20, eval_seeds=5, eval_trials=100,
                          eval_trials_unseen=100, teachers="leaderboards/reproduction/paper", notes=(
        "The paper's configurations and schedules at 100, 300 and 1,000 demonstrations per object (the paper "
        "trains on 1,000), for a GPU machine; its teachers are a paper-scale reproduction's specialists.",)),
}


def get_scale(name: str) -> ScalingScale:
    if name not in SCALES:
        raise ValueError(f"unknown scaling scale {name!r}; choose one of {sorted(SCALES)}")
    return SCALES[name]


@dataclass(frozen=True)
class Point:
    baseline: str
    per_object: int
    steps: int

    def label(self, default_steps: int) -> str:
        tail = "" if self.steps == default_steps else f"_{self.steps}steps"
        return f"{self.baseline}_{self.per_object}per_object{tail}"


@dataclass
class ScalingCurve(RebuildsCollections, JobRunner):
    """The curve's jobs under ``out``; ``archive`` (committed with the repository) keeps each finished job's
    records, selections and mode counts, from where a fresh machine restores them."""

    scale: ScalingScale
    out: Path
    archive: Path | None = None
    publish_to: Path = Path("leaderboards/baselines/scaling")
    progress: bool = True
    log: Callable[[str], None] = print
    rates: dict = field(default_factory=lambda: dict(RATES))

    stage_order = ALL_STAGES

    def stage_command(self, stage: str) -> str:
        return f"`unidex-bench scaling-curve --scale {self.scale.name}`"

    # ---- what the curve is made of ------------------------------------------------------------------
    def config(self, point: Point) -> dict:
        from unidex_bench.baselines.common import BaselineConfig
        from unidex_bench.paths import baseline_config_path

        cfg = BaselineConfig.load(baseline_config_path(point.baseline, self.scale.baseline_scale))
        train = replace(cfg.train, steps=point.steps, per_object=point.per_object,
                        snapshot_every=self.scale.snapshot_every, precision=self.scale.train_precision)
        return replace(cfg, train=train).to_dict()

    def default_steps(self, baseline: str) -> int:
        from unidex_bench.baselines.common import BaselineConfig
        from unidex_bench.paths import baseline_config_path

        if self.scale.steps is not None:
            return self.scale.steps
        return BaselineConfig.load(baseline_config_path(baseline, self.scale.baseline_scale)).train.steps

    def points(self) -> list[Point]:
        s, out = self.scale, []
        for baseline in s.baselines:
            steps = self.default_steps(baseline)
            out += [Point(baseline, n, steps) for n in s.per_object]
            if s.longer:
                out.append(Point(baseline, max(s.per_object), steps * s.longer))
        return out

    def label(self, point: Point) -> str:
        return point.label(self.default_steps(point.baseline))

    def teachers(self) -> dict[str, dict]:
        """object id -> dict(spec, sha256): the policy that collects its demonstrations (read once: every
        job's inputs name them)."""
        if "_teachers" not in self.__dict__:
            self._teachers = self._find_teachers()
        return self._teachers

    def _find_teachers(self) -> dict[str, dict]:
        t = self.scale.teachers
        if isinstance(t, dict):
            missing = [o for o in self.scale.seen if o not in t]
            if missing:
                raise ValueError(f"the scale's teachers name no policy for {missing}: give one per seen object")
            return {o: dict(spec=t[o], sha256=None) for o in self.scale.seen}
        folder = Path(t) if Path(t).is_absolute() else REPO_ROOT / t
        found = {}
        for o in self.scale.seen:
            manifest = folder / "manifests" / "specialists" / f"{o}.json"
            if not manifest.is_file():
                raise FileNotFoundError(f"{manifest}: no published specialist of {o} to teach from; the teachers "
                                        f"are a reproduction's (`unidex-bench reproduce --scale {self.scale.name}` "
                                        "publishes them)")
            chosen = json.loads(manifest.read_text())["outputs"]
            found[o] = dict(spec=str(Path(t) / "archive" / "files" / chosen["checkpoint"]), sha256=chosen["checkpoint_sha256"])
        return found

    def _references_sha(self, objects) -> str:
        """The reference set's sha256 over ``objects`` only: a job's key names the references it uses, so
        that adding an object to the scale re-keys no job of the others."""
        from unidex_bench.references.pool import reference_set_info

        cache = self.__dict__.setdefault("_refs_sha", {})
        key = tuple(sorted(objects))
        if key not in cache:
            cache[key] = reference_set_info(list(key), self.scale.references)["sha256"]
        return cache[key]

    def _data_identity(self) -> dict:
        """What decides each object's first N demonstrations, whatever N: the teachers, the references,
        the task and the admission test (not the largest count, so that collecting more changes no point)."""
        return dict(teachers={o: t["sha256"] or t["spec"] for o, t in self.teachers().items()},
                    references=self._references_sha(self.scale.seen), task_version=self.scale.task_version,
                    verification_rollouts=self.scale.verification_rollouts)

    # ---- jobs ----------------------------------------------------------------------------------------
    def jobs(self, stage: str) -> list[Job]:
        if stage == "demonstrations":
            return self._demonstrations_jobs()
        if stage in POINT_STAGES:
            return [j for p in self.points() for j in self.point_jobs(p) if j.stage == stage]
        return [self._report_job()] if stage == "report" else [self._publish_job()] if stage == "publish" else []

    def plan(self) -> list[Job]:
        return [*self._demonstrations_jobs(), *self._reference_jobs(),
                *[j for p in self.points() for j in self.point_jobs(p)], self._report_job()]

    def _demonstrations_jobs(self, per_object: int | None = None) -> list[Job]:
        """Each object's collection, asked for ``per_object`` trajectories (default the largest count; the
        count is not an input, so asking more later resumes the same job)."""
        s, n = self.scale, per_object or max(self.scale.per_object)
        identity = self._data_identity()
        jobs = []
        for o, teacher in self.teachers().items():
            # not the count: a larger one resumes the collection (``is_done`` compares the count kept)
            inputs = dict(teacher=identity["teachers"][o], references=self._references_sha([o]),
                          task_version=s.task_version, verification_rollouts=s.verification_rollouts)
            kept_per_min = self.rates["kept_per_min_at_full_success"] / 2 * 0.6  # a teacher keeps ~60% of candidates
            job = Job("demonstrations", o, inputs, _collect, paths=(f"dataset/{o}",), projected_s=60 * n / kept_per_min)
            # a collection recorded under these inputs (here or in the archive) with its kept seeds: a machine
            # without its files rebuilds them from the seeds, about one rollout per kept trajectory, and
            # collects on from there where the record holds fewer than n
            manifest = self.current(job)
            recorded, rebuildable = recorded_collection(manifest, n)
            # a collection recorded before kept seeds were: what the new one is compared with, and keeps
            prior = manifest["outputs"] if manifest else {}
            earlier = prior.get("earlier_collection") or (
                earlier_record(manifest) if manifest and not prior.get("kept_seeds") else None)
            if recorded is not None:
                job.projected_s = 60 * rebuildable / self.rates["rebuilt_per_min_per_process"] + \
                    60 * (n - rebuildable) / kept_per_min
            # (args[4], the count asked, is what ``is_done`` compares with the count on this machine)
            job.args = (o, teacher["spec"], teacher["sha256"], self.out / "dataset", n, s.max_candidates_per_kept * n,
                        s.references, s.task_version, s.verification_rollouts, sorted(s.per_object), self.progress,
                        recorded, earlier)
            jobs.append(job)
        return jobs

    def is_done(self, job: Job) -> bool:
        if not super().is_done(job):
            return False
        if job.stage == "demonstrations":  # collected under these inputs, and as many here as asked
            return self.kept_here(job.name) >= job.args[4]
        return True

    def kept_here(self, object_id: str) -> int:
        """How many of an object's demonstrations this machine holds, by its manifest: the collection's
        count, or as many as a rebuild from the recorded kept seeds has made."""
        outputs = self.finished("demonstrations", object_id)["outputs"]
        return outputs["regenerated"]["kept"] if "regenerated" in outputs else outputs["kept"]

    def _dataset_ready(self, per_object: int | None = None) -> bool:
        return all(self.is_done(j) for j in self._demonstrations_jobs(per_object))

    def point_jobs(self, point: Point) -> list[Job]:
        s, label = self.scale, self.label(point)
        cfg = self.config(point)
        visual = point.baseline in VISUAL
        samples_per_s = self.rates["train_samples_per_s"]["act" if visual else "act_state"]
        trials_per_min = self.rates["visuotactile_trials_per_min" if visual else "state_trials_per_min"]
        rel = f"runs/{label}"
        train = Job("training", label, dict(config=cfg, data=self._data_identity()), _train,
                    (cfg, self.out, rel, self.progress), paths=(rel,),
                    projected_s=cfg["train"]["steps"] * cfg["train"]["batch_size"] / samples_per_s,
                    waits_for=None if self._dataset_ready(point.per_object) else "demonstrations")
        checkpoints = cfg["train"]["steps"] // s.snapshot_every if s.snapshot_every else 1
        settings = 2 if cfg["family"] == "act" else 1
        trained = self.current(train)  # the weights it selects among (a retrain with other bits re-keys it)
        select = Job("selection", label, dict(training=train.key, trials=s.selection_trials, objects=s.seen,
                                              checkpoint_sha256=trained and trained["outputs"]["checkpoint_sha256"]),
                     _select, (self.out, rel, s.seen, s.selection_trials, s.workers, self.progress),
                     # (selected/ holds weights, which stay out of the archive: a fresh machine that must
                     # evaluate again trains and selects again, the selection resuming its archived records)
                     paths=(f"{rel}/selection", f"{rel}/selected") if cfg["family"] == "act" else (f"{rel}/selection",),
                     projected_s=checkpoints * settings * len(s.seen) * s.selection_trials * 60 / trials_per_min)
        jobs = [train, select]
        chosen = self.current(select)  # what selection chose, here or restored from the archive
        # the last checkpoint is evaluated on its own unless selection chose it, with the same setting
        whiches = ("selected",) if chosen is not None and chosen["outputs"]["last_is_chosen"] else ("selected", "last")
        for which in whiches:
            for suffix, objects, trials in (("", s.seen, s.eval_trials), ("_unseen", s.unseen, s.eval_trials_unseen)):
                if not objects or not trials:
                    continue
                name = f"{label}_{which}{suffix}"
                policy, te = (None, None) if chosen is None else _deployed(self.out, chosen["outputs"], which)
                jobs.append(self._evaluation_job(name, dict(selection=select.key, which=which), policy, objects,
                                                 trials, te, trials_per_min, waits=None if chosen else "selection"))
        jobs.append(Job("modes", label, dict(selection=select.key), _modes,
                        (self.out, chosen and _deployed(self.out, chosen["outputs"], "selected")[0], label),
                        paths=(f"modes/{label}.json",), projected_s=60.0, waits_for=None if chosen else "selection"))
        return jobs

    def _evaluation_job(self, name: str, policy_inputs: dict, policy, objects, trials, temporal_ensemble,
                        trials_per_min: float, waits=None) -> Job:
        s = self.scale
        inputs = dict(policy_inputs, objects=list(objects), seeds=s.eval_seeds, trials=trials,
                      references=self._references_sha(objects), task_version=s.task_version)
        return Job("evaluation", name, inputs, _evaluate,
                   (policy, list(objects), s.eval_seeds, trials, s.workers, self.out / "evaluation", name, s.references,
                    s.task_version, temporal_ensemble, self.progress),
                   paths=(f"evaluation/records/{name}.jsonl", f"evaluation/records/{name}.identity.json",
                          f"evaluation/runs/{name}.json"),
                   projected_s=len(objects) * s.eval_seeds * trials * 60 / trials_per_min, waits_for=waits)

    def _reference_jobs(self) -> list[Job]:
        """Reference replay (seen and unseen) and each teacher on the points' trials: the paired baselines."""
        s, rate = self.scale, self.rates["state_trials_per_min"]
        jobs = [self._evaluation_job("reference_replay", dict(policy="reference_replay"), "reference_replay", s.seen,
                                     s.eval_trials, None, rate)]
        if s.unseen and s.eval_trials_unseen:
            jobs.append(self._evaluation_job("reference_replay_unseen", dict(policy="reference_replay"),
                                             "reference_replay", s.unseen, s.eval_trials_unseen, None, rate))
        for o, t in self.teachers().items():
            jobs.append(self._evaluation_job(f"teacher_{o}", dict(teacher=t["sha256"] or t["spec"]), t, [o],
                                             s.eval_trials, None, rate))
        return jobs

    def results_done(self, point: Point) -> bool:
        """Whether a point's evaluations and grasp modes are done (its checkpoint is then not needed)."""
        return all(self.is_done(j) for j in self.point_jobs(point) if j.stage in ("evaluation", "modes"))

    def points_to_run(self) -> list[str]:
        """The labels of the points whose results are not in yet, in the plan's order."""
        return [self.label(p) for p in self.points() if not self.results_done(p)]

    def _report_job(self) -> Job:
        done = [self.current(j) if self.is_done(j) else None for j in self._reference_jobs() + [
            j for p in self.points() for j in self.point_jobs(p) if j.stage in ("evaluation", "modes")]]
        # the references and at least one point: the curve so far (its inputs, the jobs done, change as
        # each later point lands, so the report is written again then)
        ready = all(self.is_done(j) for j in self._reference_jobs()) and any(self.results_done(p) for p in self.points())
        return Job("report", "scaling", dict(jobs=sorted(m["key"] for m in done if m), code=source_sha256(*REPORT_CODE)),
                   self.write_report, (),
                   paths=("report",), projected_s=60.0, waits_for=None if ready else "points")

    def _publish_job(self) -> Job:
        report = self.finished("report", "scaling")
        dest = Path(self.publish_to) / self.scale.name
        return Job("publish", "scaling", dict(report=report and report["key"], dest=str(dest),
                                              code=source_sha256(*PUBLISH_CODE)), self.publish, (dest,),
                   paths=(), projected_s=30.0, waits_for=None if report else "report")

    # ---- running -------------------------------------------------------------------------------------
    def run(self, only_points=None, publish: bool = False, demonstrations_only: bool = False) -> None:
        """Collect, then each point start to finish (``only_points``: these labels), then the report of the
        points done so far (written again as more land); ``publish`` copies it into ``publish_to``. ``demonstrations_only``: stop once
        the demonstrations those points train on are made (each object's job archived as it finishes)."""
        self.out.mkdir(parents=True, exist_ok=True)
        restored = self.restore_jobs()
        if restored:
            self.log(f"restored {restored} finished jobs from {self.archive}")
        self.restore_plan()  # a fresh machine: the budget written before the first job, kept as it was
        if not (self.out / "plan.md").is_file():  # the budget, written down before the first job runs
            atomic_write_text(self.out / "plan.md", self.format_plan())
        if self.archive is not None:
            self.archive_plan()
        labels = {self.label(p): p for p in self.points()}
        unknown = sorted(set(only_points or ()) - set(labels))
        if unknown:
            raise ValueError(f"no point named {', '.join(unknown)}; the points: {', '.join(labels)}")
        todo = [p for label, p in labels.items() if not only_points or label in only_points]
        if demonstrations_only:  # the points' data, whether or not their results are done
            wanted = max(p.per_object for p in todo)
            self._make_demonstrations(wanted)
            self.log(f"[demonstrations] {wanted} per object here")
            return
        needed = [p for p in todo if not self.results_done(p)]
        if needed or not all(self.is_done(j) for j in self._reference_jobs()):
            if needed:
                # as many per object as the points to run train on: a machine rebuilding from the recorded
                # kept seeds makes only those (a 30-per-object point needs 300 rollouts, not 2,000)
                self._make_demonstrations(max(p.per_object for p in needed))
            for job in self._reference_jobs():
                self.run_job(job)
        for point in needed:
            self.log(f"[points] {self.label(point)}")
            trained_before = self.is_done(next(j for j in self.point_jobs(point) if j.stage == "training"))
            for stage in POINT_STAGES:  # rebuilt per stage: each job's inputs name the one before it
                for job in (j for j in self.point_jobs(point) if j.stage == stage):
                    if stage == "selection" and not trained_before and not self.is_done(job) and \
                            (self.out / job.paths[0]).exists():
                        # records restored from another machine scored checkpoint files that were trained
                        # there: the checkpoints trained here are scored afresh
                        self.move_aside(job, job.key, "its checkpoints were trained again on this machine")
                        self.manifest_path(job, started=True).unlink(missing_ok=True)
                    self.run_job(job)
            atomic_write_text(self.out / "costs.md", self.format_costs())
        report = self._report_job()
        if report.waits_for:
            self.log("[report] waits for a point's results")
            return
        todo = self.points_to_run()
        if todo:
            self.log("[report] the curve so far; still to run: " + ", ".join(todo))
        self.run_job(report)
        atomic_write_text(self.out / "costs.md", self.format_costs())
        if publish:
            self.run_job(self._publish_job())

    def _make_demonstrations(self, per_object: int) -> None:
        demos = [j for j in self._demonstrations_jobs(per_object) if not self.is_done(j)]
        if demos:
            self.log(f"[demonstrations] {len(demos)} objects to collect")
            if len(demos) > 1 and self.scale.workers > 1:
                self.run_parallel(demos, self.scale.workers)
            else:
                for job in demos:
                    self.run_job(job)

    # ---- writing -------------------------------------------------------------------------------------
    def format_plan(self) -> str:
        s = self.scale
        lines = [f"# Data-scaling curve: scale {s.name}", "", *[f"- {n}" for n in s.notes], "",
                 "Projected from the rates in `unidex_bench/reproduction/scales.py` (2 CPU cores).", "",
                 "| stage | job | projected | status |", "|---|---|---|---|"]
        total = 0.0
        for j in self.plan():
            share = j.projected_s / (s.workers if j.stage == "demonstrations" else 1)
            total += share
            status = "done" if self.is_done(j) else (f"after {j.waits_for}" if j.waits_for else "to run")
            lines.append(f"| {j.stage} | {j.name} | {hours(j.projected_s)} | {status} |")
        return "\n".join(lines + ["", f"**Total: {hours(total)}** (collection runs {s.workers} objects at a time).", ""])

    def format_costs(self) -> str:
        lines = [f"# Data-scaling curve costs: scale {self.scale.name}", "",
                 "| stage | job | projected | measured |", "|---|---|---|---|"]
        total = 0.0
        for _, m in manifests(self.out, ALL_STAGES):
            lines.append(f"| {m['stage']} | {m['job']} | {hours(m['projected_s'])} | {hours(m['wall_s'])} |")
            total += m["wall_s"]
        return "\n".join(lines + ["", f"Measured so far: {hours(total)}.", ""])

    def write_report(self) -> dict:
        from unidex_bench.reproduction.scaling_report import write_report

        return write_report(self)

    def publish(self, dest: Path) -> dict:
        from unidex_bench.leaderboards.front_page import in_front, write_front_page

        dest = Path(dest)
        copied = []
        for rel in ("report", "evaluation/records", "evaluation/runs", "modes", "plan.md", "costs.md", "manifests"):
            if (self.out / rel).exists():
                copy_path(self.out / rel, dest / rel, ignore=(UNFINISHED_MANIFESTS,))
                copied.append(rel)
        for p in self.points():
            selection = self.out / "runs" / self.label(p) / "selection" / "selection.json"
            if selection.is_file():
                copy_path(selection, dest / "selections" / f"{self.label(p)}.json")
        # the folder's page (and its title on the front page): the report, and how it was made
        report = json.loads((self.out / "report" / "scaling.json").read_text())
        how = ["", "## How this was made", "",
               f"`{report['command']}` at commit {report.get('code_commit', '?')}"
               f"{' (with uncommitted changes)' if report.get('code_dirty') else ''}, on {report.get('cpu', '?')}. "
               "Per-trial records in `evaluation/records/`, run files in `evaluation/runs/`, each job's manifest "
               "(its inputs, commit and wall time) in `manifests/`, each point's checkpoint selection on training "
               "seeds in `selections/`, the budget written before the first job in `plan.md` and where it went in "
               "`costs.md`; the figure is `report/scaling.png`."]
        atomic_write_text(dest / "README.md", (self.out / "report" / "scaling.md").read_text() + "\n".join(how) + "\n")
        copied.append("README.md")
        # the archive keeps no second copy of what ``dest`` now holds byte for byte (records, run files,
        # manifests, the report, the plan): it names ``dest``, and a fresh machine restores those from there
        dropped = self.drop_published_copies(dest)
        if in_front(dest):
            write_front_page(REPO_ROOT)
        return dict(dest=str(dest), copied=copied, archive_duplicates_dropped=dropped)


def _teacher_dir(teacher: dict) -> str:
    """The teacher's checkpoint folder (restored from git history when only the history holds it)."""
    if teacher["sha256"] is None:
        return teacher["spec"]
    from unidex_bench.utils.artifact_store import locate

    found = locate(teacher["spec"], teacher["sha256"], restore=True)
    if found is not None and not found.exact:
        raise FileNotFoundError(f"only a float16 copy of the teacher {teacher['spec']} is here ({found.how}): its "
                                "demonstrations would not be the published teachers'; fetch the full git history")
    if found is None:
        raise FileNotFoundError(f"the teacher {teacher['spec']} (sha256 {teacher['sha256'][:12]}...) is in neither the "
                                "checkout, its git history nor a float16 copy: fetch the full history "
                                "(git fetch --unshallow) or train the reproduction's specialists")
    folder = Path(found.folder).resolve()  # named relative to the repository, as demonstrations record it
    return str(folder.relative_to(REPO_ROOT.resolve())) if folder.is_relative_to(REPO_ROOT.resolve()) else str(folder)


def _deployed(out: Path, selection: dict, which: str) -> tuple[str, bool | None]:
    """(checkpoint folder, temporal ensembling) of the chosen or the last checkpoint, as selection chose."""
    if which == "selected":
        return str(Path(out) / selection["deployable"]), None  # its config records the chosen setting
    return str(Path(out) / selection["last_path"]), selection["last_temporal_ensemble"]


# ---- what the jobs do (module level: collection runs them in worker processes) -------------------------
def _collect(object_id: str, spec: str, sha256: str | None, dataset: Path, per_object: int, max_candidates: int,
             references: str, task_version: int, rollouts: int, counts: list, progress: bool,
             recorded: dict | None = None, earlier: dict | None = None) -> dict:
    """The teacher's collection, or its rebuild from ``recorded`` (``demonstrations.collect_or_rebuild``),
    with the content sha256 of each point's first N (``counts``)."""
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.specialists.collect import CollectConfig, VerificationConfig

    cfg = CollectConfig(per_object=per_object, max_candidates=max_candidates, references=references,
                        task_version=task_version, verification=VerificationConfig(rollouts=rollouts))
    return collect_or_rebuild(object_id, _teacher_dir(dict(spec=spec, sha256=sha256)), dataset, cfg, counts, progress,
                              load_policy, recorded=recorded, earlier=earlier)


def _train(config: dict, out: Path, rel: str, progress: bool) -> dict:
    from unidex_bench.baselines.common import BaselineConfig
    from unidex_bench.baselines.train import train

    run = train(BaselineConfig.from_dict(config), Path(out) / "dataset", Path(out) / rel, progress=progress)
    training = json.loads((run / "config.json").read_text())["training"]
    dataset = dict(training["dataset"], root=repository_relative(str(Path(training["dataset"]["root"]).resolve())))
    return dict(checkpoint_sha256=file_sha256(run / "model.safetensors"), step=training["step"],
                samples=training["samples"], train_wall_s=training["wall_s"], dataset=dataset,
                record_files=[f"{rel}/logs", f"{rel}/loss_curve.png", f"{rel}/config.json"])


def _select(out: Path, rel: str, objects: list, trials: int, workers: int, progress: bool) -> dict:
    from unidex_bench.evaluation.select import best_row, select_checkpoint

    summary = select_checkpoint(Path(out) / rel, objects, trials, workers, progress)
    rows = {r["checkpoint"]: r for r in summary["checkpoints"]}
    chosen = rows[summary["chosen"]]
    # the last checkpoint's own setting, chosen by selection's rule among its rows
    last = best_row([rows[k] for k in summary["last_settings"]])["checkpoint"]
    deployable = summary.get("selected") or chosen["path"]
    relative = lambda p: str(Path(p).resolve().relative_to(Path(out).resolve()))
    return dict(chosen=summary["chosen"], temporal_ensemble=summary["temporal_ensemble"], deployable=relative(deployable),
                last_is_chosen=last == summary["chosen"],
                chosen_rate=chosen["rate"], last=last, last_path=relative(rows[last]["path"]),
                last_temporal_ensemble=rows[last]["temporal_ensemble"], last_rate=rows[last]["rate"],
                checkpoints=[dict(checkpoint=r["checkpoint"], successes=r["successes"], trials=r["trials"])
                             for r in summary["checkpoints"]],
                portable=[f"{rel}/selection/selection.json", f"{rel}/selection/records"])


def _evaluate(policy, objects: list, seeds: int, trials: int, workers: int, out: Path, label: str, references,
              task_version: int, temporal_ensemble, progress: bool) -> dict:
    """``policy``: a spec, or a teacher (dict(spec, sha256)), found when the job runs."""
    from unidex_bench.evaluation.run import run_evaluation

    if isinstance(policy, dict):
        policy = _teacher_dir(policy)
    table = run_evaluation(policy, objects, seeds, trials, workers, out, run=label, quiet=not progress,
                           references=references, task_version=task_version, temporal_ensemble=temporal_ensemble)
    per = {r["object_id"]: [int(r["successes"]), int(r["trials"])] for _, r in table.iterrows()}
    return dict(per_object=per, portable=[f"evaluation/records/{label}.jsonl", f"evaluation/records/{label}.identity.json",
                                          f"evaluation/runs/{label}.json"])


def _modes(out: Path, policy: str, label: str) -> dict:
    from unidex_bench.baselines.grasp_modes import measure_families
    from unidex_bench.evaluation.submission import load_policy

    result = measure_families(load_policy(policy), Path(out) / "dataset", split="val")
    result["policy"] = str(Path(policy).resolve().relative_to(Path(out).resolve()))
    atomic_write_text(Path(out) / "modes" / f"{label}.json", json.dumps(result, indent=1))
    totals = {k: sum(r[k] for r in result["deployed"]) for k in ("trajectories", "same", "other", "neither")}
    return dict(totals, portable=[f"modes/{label}.json"])


