"""Resumable jobs with manifests: the engine under ``unidex-bench reproduce``.

A job's *inputs* are hashed into its key. A finished job writes ``manifests/<stage>/<job>.json`` with its
key, its outputs, its wall time and the code's provenance, and is skipped while the key is unchanged and
its outputs exist; a started one keeps ``<job>.started.json`` (its key and the time spent so far). A job
whose inputs changed moves its old outputs aside (``stale/<path>.stale-<key>``) and starts again. With an
archive (a folder committed with the repository), each finished job's portable files and manifest are
copied there, and a fresh machine restores them. A published copy of the results (the publish stage's)
is not kept twice: what it holds byte for byte goes from the archive, which then names the published
folder (``published.json``) and restores those files from it. Which stages exist and what their jobs do
is the caller's (``pipeline``: Table 4.1's).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from unidex_bench.paths import atomic_write_text
from unidex_bench.utils.artifact_store import copy_with_pruned, restorable
from unidex_bench.utils.processes import preloaded_context, take_environment


UNFINISHED_MANIFESTS = "*.started.json"  # a job in progress: never published as a finished job's record
PUBLISHED_POINTER = "published.json"  # in an archive: the published folder that holds what it does not keep twice


@dataclass
class Job:
    """One unit of a stage. ``inputs`` decide its key; ``fn(*args)`` does the work (resumable) and returns
    its outputs (JSON); ``paths`` are the files or folders it writes, moved aside when its inputs change."""

    stage: str
    name: str
    inputs: dict
    fn: Callable | None
    args: tuple = ()
    paths: tuple = ()
    projected_s: float = 0.0
    waits_for: str | None = None  # an upstream stage not finished yet: inputs not known, the job cannot run

    @property
    def key(self) -> str:
        return hashlib.sha256(json.dumps(self.inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


class JobRunner:
    """Runs jobs under ``self.out`` with their manifests (and ``self.archive``, where set), logging through
    ``self.log``. A subclass gives ``stage_order`` (the stages, in order) and ``stage_command(stage)`` (how
    a user runs one stage, named when a job waits for it)."""

    out: Path
    archive: Path | None
    log: Callable[[str], None]
    stage_order: tuple = ()

    def stage_command(self, stage: str) -> str:
        return f"the {stage} stage"

    def manifest_path(self, job: Job, started: bool = False, root: Path | None = None) -> Path:
        return Path(root or self.out) / "manifests" / job.stage / (f"{job.name}.started.json" if started else f"{job.name}.json")

    def finished(self, stage: str, name: str) -> dict | None:
        """The manifest of a finished job under ``out``, or None."""
        path = self.out / "manifests" / stage / f"{name}.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def current(self, job: Job) -> dict | None:
        """The manifest of ``job`` under its current inputs, here, in the archive or in its published folder
        (a fresh machine restores the archive's copy only where it has every portable file, so a job whose
        files stay out of the archive, a collection's or a trained checkpoint's, is found here)."""
        for root in (self.out, self.archive, self.published):  # the archive's own copy before the published one
            path = self.manifest_path(job, root=root) if root is not None else None
            if path is not None and path.is_file():
                m = json.loads(path.read_text())
                if m["key"] == job.key:
                    return m
        return None

    def is_done(self, job: Job) -> bool:
        m = self.finished(job.stage, job.name)
        return m is not None and m["key"] == job.key and all((self.out / p).exists() for p in job.paths)

    @property
    def published(self) -> Path | None:
        """The published folder that holds the files the archive does not keep twice (its ``published.json``,
        a path relative to the archive), or None."""
        pointer = self.archive / PUBLISHED_POINTER if self.archive is not None else None
        if pointer is None or not pointer.is_file():
            return None
        return self.archive / json.loads(pointer.read_text())["published"]

    @property
    def has_archive(self) -> bool:
        """Whether an archive is set and holds manifests (a new archive holds none yet)."""
        return self.archive is not None and any(
            root is not None and (root / "manifests").is_dir() for root in (self.archive, self.published))

    def archived_manifests(self) -> list[tuple[Path, dict]]:
        """(path, manifest) of every archived job, in stage order: the archive's own, and those of its
        published folder that it does not keep twice (the archive's copy, where both are, is the later)."""
        found = {}
        for root in (self.archive, self.published):
            if root is not None and (root / "manifests").is_dir():
                for path, m in manifests(root, self.stage_order):
                    found.setdefault((m["stage"], path.name), (path, m))
        order = {s: i for i, s in enumerate(self.stage_order)}
        return sorted(found.values(), key=lambda pm: (order.get(pm[1]["stage"], len(order)), pm[0].name))

    def archived_file(self, rel: str) -> Path:
        """The archive's copy of ``rel`` (a file or folder of a job's), or its published copy when the
        archive does not keep it twice."""
        kept, published = self.archive / "files" / rel, self.published
        if not restorable(kept) and published is not None and (published / rel).exists():
            return published / rel
        return kept

    def drop_archived_duplicates(self, published: Path, also: tuple = ()) -> int:
        """Remove from the archive each job's file or folder (and those of ``also``), and each manifest,
        that ``published`` holds byte for byte (at the same path under it), and name ``published`` in the
        archive, so that a fresh machine restores those from there; returns how many went. A folder goes
        only whole."""
        published, dropped = Path(published), 0
        archived = list(manifests(self.archive, self.stage_order))
        # the files of every job: those whose manifest went earlier (``published`` holds it) are archived too
        jobs = archived + (list(manifests(published, self.stage_order)) if (published / "manifests").is_dir() else [])
        files = list(dict.fromkeys(rel for _, m in jobs for rel in (m.get("portable") or []) + (m.get("record_files") or [])))
        for rel in [*files, *also]:
            kept = self.archive / "files" / rel
            if kept.exists() and same_contents(kept, published / rel):
                shutil.rmtree(kept) if kept.is_dir() else kept.unlink()
                dropped += 1
        for path, m in archived:
            if same_contents(path, published / "manifests" / m["stage"] / path.name):
                path.unlink()
                dropped += 1
        if dropped:
            relative = Path(os.path.relpath(published.resolve(), self.archive.resolve()))
            atomic_write_text(self.archive / PUBLISHED_POINTER, json.dumps(dict(published=str(relative)), indent=1) + "\n")
        return dropped

    def drop_published_copies(self, published: Path, also: tuple = ()) -> int:
        """After publishing into ``published``: the archive keeps no second copy of what it holds byte for
        byte, jobs' files and manifests (``drop_archived_duplicates``) and the plan; returns how many went."""
        if self.archive is None:
            return 0
        dropped = self.drop_archived_duplicates(published, also) if (self.archive / "manifests").is_dir() else 0
        if (self.archive / "plan.md").is_file() and not self.archive_plan():
            dropped += 1
        return dropped

    def restore_plan(self) -> None:
        """A fresh machine: the plan (``plan.md``, the budget written before the first job) from the archive,
        or from its published folder where the archive does not keep it twice."""
        plan = self.out / "plan.md"
        kept = [root / "plan.md" for root in (self.archive, self.published) if root is not None]
        kept = [p for p in kept if p.is_file()]
        if not plan.is_file() and kept:
            shutil.copy2(kept[0], plan)

    def archive_plan(self) -> bool:
        """Archive this run's plan, unless the archive's published folder holds it byte for byte (a fresh
        machine then reads it there): the archive keeps no second copy. Returns whether it is archived."""
        plan, archived = self.out / "plan.md", self.archive / "plan.md"
        if self.published is not None and same_contents(plan, self.published / "plan.md"):
            archived.unlink(missing_ok=True)
            return False
        copy_path(plan, archived)
        return True

    def restore_jobs(self) -> int:
        """Copy archived jobs whose files are not here (a fresh machine, or a new ``out``); returns how many."""
        if not self.has_archive:
            return 0
        restored = 0
        for path, m in self.archived_manifests():
            here = self.out / "manifests" / m["stage"] / path.name
            if here.is_file() and json.loads(here.read_text())["key"] == m["key"]:
                continue
            started = here.with_name(path.name[: -len(".json")] + ".started.json")
            if started.is_file() and json.loads(started.read_text())["key"] != m["key"]:
                continue  # a run under other inputs is in progress here: its files are not overwritten
            portable = m.get("portable") or []
            if not portable or not all(restorable(self.archived_file(rel)) for rel in portable):
                continue  # not restorable (e.g. a trained baseline, whose checkpoint stays out of git): redone
            for rel in portable:  # weights pruned to the artifact budget come back from git history
                copy_with_pruned(self.archived_file(rel), self.out / rel, copy_path)
            here.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(here, path.read_text())
            restored += 1
        return restored

    def begin_job(self, job: Job) -> float:
        """Checks, moves aside what changed inputs made, records the start; returns earlier wall seconds."""
        if job.waits_for:
            raise ValueError(f"{job.stage}/{job.name} needs the {job.waits_for} stage finished first; run "
                               f"{self.stage_command(job.waits_for)}")
        started = self.manifest_path(job, started=True)
        before = json.loads(started.read_text()) if started.is_file() else None
        done = self.finished(job.stage, job.name)
        stale = before["key"] if before and before["key"] != job.key else (
            done["key"] if done and done["key"] != job.key else None)
        if stale:  # the inputs changed: what the old inputs made is kept aside, not resumed into
            self.move_aside(job, stale, "inputs changed")
        resumed = before is not None and before["key"] == job.key
        atomic_write_text(started, json.dumps(dict(key=job.key, inputs=job.inputs, started=now()), indent=1, default=str))
        return float(before.get("wall_s", 0.0)) if resumed else 0.0

    def move_aside(self, job: Job, key: str, why: str) -> None:
        """What ``job`` made under ``key`` goes under stale/ (outside the folders later stages read, the
        dataset's say), and its manifest is removed, so it runs again."""
        for rel in job.paths:
            p = self.out / rel
            if p.exists():
                aside = self.out / "stale" / f"{rel}.stale-{key}"
                aside.parent.mkdir(parents=True, exist_ok=True)
                p.rename(aside)
                self.log(f"{job.stage}/{job.name}: {why}; moved {rel} aside to {aside.relative_to(self.out)}")
        self.manifest_path(job).unlink(missing_ok=True)
        archived = self.manifest_path(job, root=self.archive) if self.archive is not None else None
        if archived is not None and archived.is_file() and json.loads(archived.read_text())["key"] == key:
            archived.unlink()  # nor is it restored from the archive (on this machine or a fresh one)

    def finish_job(self, job: Job, outputs: dict, wall_s: float) -> dict:
        from unidex_bench.utils.provenance import provenance

        # portable: what restores the job on another machine; record_files: archived for the record, not
        # restored (a job's own outputs may use any other name, e.g. a collection's "kept" count)
        portable = [p for p in outputs.pop("portable", []) if (self.out / p).exists()]
        record_files = [p for p in outputs.pop("record_files", []) if (self.out / p).exists()]
        manifest = dict(stage=job.stage, job=job.name, key=job.key, inputs=job.inputs, outputs=outputs,
                        portable=portable, record_files=record_files, wall_s=round(wall_s, 1), projected_s=round(job.projected_s, 1),
                        finished=now(), code=provenance())
        text = json.dumps(manifest, indent=1, default=str)
        atomic_write_text(self.manifest_path(job), text)
        self.manifest_path(job, started=True).unlink(missing_ok=True)
        if self.archive is not None:
            for rel in portable + record_files:
                copy_path(self.out / rel, self.archive / "files" / rel)
            atomic_write_text(self.manifest_path(job, root=self.archive), text)
        return outputs

    def run_job(self, job: Job) -> dict:
        if self.is_done(job):
            return self.finished(job.stage, job.name)["outputs"]
        earlier = self.begin_job(job)
        t0 = time.monotonic()
        try:
            outputs = job.fn(*job.args)
        except BaseException:  # interrupted or failed: keep the time spent, for the cost report
            self.record_wall(job, earlier + time.monotonic() - t0)
            raise
        return self.finish_job(job, outputs, earlier + time.monotonic() - t0)

    def record_wall(self, job: Job, wall_s: float) -> None:
        started = self.manifest_path(job, started=True)
        if started.is_file():
            atomic_write_text(started, json.dumps(dict(json.loads(started.read_text()), wall_s=round(wall_s, 1)), indent=1))

    def run_parallel(self, jobs: list[Job], workers: int) -> None:
        """Run ``jobs`` side by side in ``workers`` processes, finishing them in order. The workers fork from
        a server that has imported the jobs' modules once, not each its own interpreter's."""
        from concurrent.futures import ProcessPoolExecutor

        earlier = {job.name: self.begin_job(job) for job in jobs}  # raises first for a job that waits
        t0 = time.monotonic()
        context = preloaded_context(sorted({job.fn.__module__ for job in jobs}))
        pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=context)
        try:
            futures = {job.name: pool.submit(timed, job.fn, *job.args, environ=dict(os.environ)) for job in jobs}
            for job in jobs:  # manifests in order; each job's wall is its own, in its worker
                try:
                    outputs, seconds = futures[job.name].result()
                except BaseException:  # the stage's time so far, split among the jobs it ran side by side
                    share = (time.monotonic() - t0) * min(workers, len(jobs)) / len(jobs)
                    for j in jobs:
                        if not self.is_done(j):
                            self.record_wall(j, earlier[j.name] + share)
                    # stopped or failed: the queued jobs are cancelled and the running ones stopped (each
                    # resumes from its shards), instead of running the whole queue out before exiting
                    processes = list((getattr(pool, "_processes", None) or {}).values())
                    pool.shutdown(wait=False, cancel_futures=True)
                    for proc in processes:
                        proc.terminate()
                    raise
                self.finish_job(job, outputs, earlier[job.name] + seconds)
        finally:
            pool.shutdown(wait=True)


def timed(fn: Callable, *args, environ: dict | None = None) -> tuple[dict, float]:
    """``fn(*args)`` and the seconds it took (in a worker process, so each job's cost is its own), under
    ``environ`` (the starting process's variables, which a forked worker does not inherit)."""
    if environ is not None:
        take_environment(environ)
    t0 = time.monotonic()
    return fn(*args), time.monotonic() - t0


def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def copy_path(src: Path, dst: Path, ignore: tuple[str, ...] = ()) -> None:
    """A file or a folder (merged into an existing one), a folder's files matching ``ignore`` (glob
    patterns) left out."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if src.is_dir():
        shutil.copytree(src, dst, dirs_exist_ok=True, ignore=shutil.ignore_patterns(*ignore) if ignore else None)
    else:
        shutil.copy2(src, dst)


def same_contents(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` are the same file byte for byte, or folders of the same files, each so."""
    if a.is_file() or b.is_file():
        return a.is_file() and b.is_file() and a.read_bytes() == b.read_bytes()
    if not (a.is_dir() and b.is_dir()):
        return False
    names = lambda root: sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    inside = names(a)
    return inside == names(b) and all((a / n).read_bytes() == (b / n).read_bytes() for n in inside)


def manifests(root: Path, stages: tuple):
    """(path, manifest) of every finished job under ``root``, in the order of ``stages``."""
    order = {s: i for i, s in enumerate(stages)}
    paths = [p for p in (root / "manifests").glob("*/*.json") if not p.name.endswith(".started.json")]
    for path in sorted(paths, key=lambda p: (order.get(p.parent.name, len(stages)), p.name)):
        yield path, json.loads(path.read_text())
