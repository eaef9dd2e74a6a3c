"""Evaluation on a Ray cluster (`unidex-bench evaluate --executor ray`; the optional extra `[ray]`).

The protocol's trials are cut into shards (one object, one evaluation seed, up to ``shard_size``
consecutive trials), each a Ray task of one CPU. A task prepares the policy from the same recipe as
the local evaluator's workers (``submission.prepare_policy``) and runs its trials one at a time at
batch 1 in a fresh seeded scene each, through the local evaluator's episode loop, so its records are
those of ``runner.evaluate_in_workers`` trial for trial. The head appends every finished shard to the
one records file, under the same keys and identity as a local run: a run started on a cluster can
resume locally or on another cluster, and the other way round.

Failures: a worker process that dies is retried by Ray (``max_retries``); a shard whose worker still
dies then runs each of its trials alone, so only a trial that kills its worker by itself is recorded
as failed, as in the local evaluator. A shard that raises (a policy that cannot be prepared on a node,
a missing checkpoint) records nothing: once the other shards have finished, the run stops with every
such shard and its error named, and a rerun resumes from the records.

Collection and specialist sweeps (``map_on_ray``) run one job per object, each resuming from what it
writes, so their outputs are a local run's too.
"""

from __future__ import annotations

import json
from pathlib import Path

from unidex_bench.evaluation.policy import Policy
from unidex_bench.evaluation.protocol import Trial
from unidex_bench.evaluation.runner import (TRIAL_TIMEOUT_S, EpisodeOutcome, _open_records, _record, _run_alone,
                                            hang_reason, prepare_worker, seconds_left)
from unidex_bench.tasks.grasp_lift import TASK_VERSION

_CACHE: dict = {}  # per Ray worker process: the policy and simulation of the last recipe it ran


class LocalCluster:
    """A Ray cluster of ``nodes`` nodes on this machine, each started by `ray start` (the head, then the
    others with ``--address``) with ``cpus_per_node`` CPUs, and this process connected to it as the
    driver: what the tests and `benchmarks/bench_ray.py` run on, and a way to try ``--executor ray``
    without a cluster. Ray (2.61 on) authenticates every cluster: one token is made for the nodes and
    this process. ``env``: extra environment of the nodes (their workers inherit it). Stop with ``stop()``
    (or use it as a context manager); stopping runs `ray stop`, which stops every Ray process here."""

    def __init__(self, nodes: int = 2, cpus_per_node: int = 1, env: dict | None = None,
                 object_store_bytes: int = 200_000_000):
        import os
        import secrets
        import socket
        import sys

        import ray

        self._ray_cli = str(Path(sys.executable).with_name("ray"))
        auth = dict(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_hex(16), RAY_USAGE_STATS_ENABLED="0")
        self._saved = {k: os.environ.get(k) for k in auth}
        os.environ.update(auth)
        self.env = dict(os.environ, **(env or {}))
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        self.address = f"127.0.0.1:{port}"
        common = [f"--num-cpus={cpus_per_node}", "--disable-usage-stats", f"--object-store-memory={object_store_bytes}"]
        try:
            self._ray("start", "--head", f"--port={port}", "--include-dashboard=false", *common)
            for _ in range(nodes - 1):
                self._ray("start", f"--address={self.address}", *common)
            ray.init(address=self.address, log_to_driver=False)
        except Exception:
            self.stop()
            raise

    def _ray(self, *args: str) -> None:
        import subprocess

        out = subprocess.run([self._ray_cli, *args], env=self.env, capture_output=True, text=True)
        if out.returncode:
            raise RuntimeError(f"`ray {' '.join(args)}` failed: {out.stderr.strip()[-800:]}")

    def stop(self) -> None:
        import os
        import subprocess

        import ray

        ray.shutdown()
        subprocess.run([self._ray_cli, "stop", "--force"], env=self.env, capture_output=True)
        for k, v in self._saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    def __enter__(self) -> "LocalCluster":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def connect(address: str | None = None):
    """The ``ray`` module, connected to the cluster at ``address`` (None: the one this process is already
    connected to, else a new local one; "auto": the cluster running on this machine)."""
    try:
        import ray
    except ImportError:
        raise ImportError("--executor ray needs Ray: pip install 'unidex-bench[ray]' (or ray==2.61.0)") from None
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    return ray


def absolute_spec(spec: str) -> str:
    """A policy spec with a checkpoint path made absolute: Ray workers do not share this process's
    working directory (every node must see the path, e.g. on a shared file system)."""
    return str(Path(spec).resolve()) if Path(spec).exists() else spec


def map_on_ray(fn, jobs: list[tuple], labels: list[str], address: str | None = None, cpus_per_job: float = 1,
               gpus_per_job: float = 0, max_retries: int = 3, progress: bool = True, desc: str = "jobs") -> list:
    """``[fn(*job) for job in jobs]`` with each job a Ray task of ``cpus_per_job`` CPUs (and ``gpus_per_job``
    GPUs): the per-object jobs of collection and of a specialist sweep, each resumable from what it
    writes. A worker that dies is
    retried ``max_retries`` times; a job that still fails, or raises, is named (with ``labels``) in
    ``ShardsFailed`` once the others have finished, so their results are kept and a rerun resumes."""
    from tqdm import tqdm

    ray = connect(address)
    task = ray.remote(num_cpus=cpus_per_job, num_gpus=gpus_per_job, max_retries=max_retries)(fn)
    pending = {task.remote(*job): i for i, job in enumerate(jobs)}
    results, errors = [None] * len(jobs), []
    with tqdm(total=len(jobs), desc=f"{desc} (ray)", disable=not progress) as bar:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ref)
            try:
                results[i] = ray.get(ref)
            except ray.exceptions.RayError as e:
                errors.append(f"{labels[i]}: {e}")
            bar.update(1)
    if errors:
        raise ShardsFailed(f"{len(errors)} of {len(jobs)} job(s) failed on the cluster (rerun to resume them; the "
                           "others finished): " + " | ".join(errors))
    return results


class ShardsFailed(RuntimeError):
    """Shards or jobs failed on the cluster; what they would have written is not, so a rerun retries them."""


def shards(trials: list[Trial], shard_size: int) -> list[list[Trial]]:
    """Consecutive trials of one object and evaluation seed, at most ``shard_size`` each, in protocol order."""
    out: list[list[Trial]] = []
    for t in trials:
        last = out[-1] if out else None
        if last and len(last) < shard_size and (last[0].object_id, last[0].eval_seed) == (t.object_id, t.eval_seed):
            last.append(t)
        else:
            out.append([t])
    return out


def run_shard(recipe: dict, obs_mode: str, control_mode: str, shard: list[Trial], references,
              stop_when_decided: bool, task_version: int = TASK_VERSION) -> list[dict]:
    """One shard in this (Ray worker) process: the records of its trials, in order."""
    key = json.dumps([recipe, obs_mode, control_mode, str(references), task_version], sort_keys=True, default=str)
    if _CACHE.get("key") != key:
        if "sim" in _CACHE:
            _CACHE["sim"].close()
        policy, sim = prepare_worker(recipe, obs_mode, control_mode, shard[0].object_id, references, task_version)
        _CACHE.update(key=key, policy=policy, sim=sim)
    return [_run_alone(_CACHE["sim"], _CACHE["policy"], t.object_id, t, 1, stop_when_decided) for t in shard]


def evaluate_on_ray(recipe: dict, policy: Policy, trials: list[Trial], records_path: Path, address: str | None = None,
                    shard_size: int = 10, max_retries: int = 3, progress: bool = True, identity: dict | None = None,
                    references=None, stop_when_decided: bool = True, task_version: int = TASK_VERSION,
                    key_secret: bytes | None = None, trial_timeout_s: float | None = TRIAL_TIMEOUT_S) -> dict[str, dict]:
    """``runner.evaluate_in_workers`` with Ray tasks as the workers: every trial not yet in ``records_path``
    runs on the cluster at ``address`` (None: the one this process is connected to, else a new local
    one; "auto": the cluster of this machine); returns all records by key.

    A shard still running ``trial_timeout_s`` after it was submitted (a policy that hangs) is cancelled,
    its worker killed, and its trials run alone under the same limit; a lone trial that exceeds it fails
    with the reason, as in ``evaluate_in_workers``. At most as many shards are in flight as the cluster
    has CPUs, so on a cluster of its own a shard starts when it is submitted (on a shared one, queueing
    counts against the limit, and so does a worker's start, its imports, policy and scene, on its first
    shard: seconds, which the 10-minute default leaves room for). A whole shard gets one trial's limit: a healthy policy slow enough to
    need more (10 trials past 10 minutes) has its shards split and run trial by trial, which costs time
    and changes no record."""
    import time

    from tqdm import tqdm

    records_path = Path(records_path)
    done, todo = _open_records(records_path, trials, identity, stop_when_decided, key_secret)
    if not todo:
        return done
    ray = connect(address)
    recipe = dict(recipe, spec=absolute_spec(recipe["spec"]))
    task = ray.remote(num_cpus=1, max_retries=max_retries)(run_shard)
    modes = (policy.obs_mode, policy.control_mode)
    in_flight = max(1, int(ray.cluster_resources().get("CPU", 1)))
    queue = shards(todo, shard_size)
    pending: dict = {}  # ref -> (shard, submitted at)

    def refill():
        while queue and len(pending) < in_flight:
            shard = queue.pop(0)
            pending[task.remote(recipe, *modes, shard, references, stop_when_decided, task_version)] = (shard, time.monotonic())

    def split_or_fail(shard: list[Trial], reason: str) -> None:
        if len(shard) > 1:  # run its trials next, one at a time, to find the one at fault
            queue[:0] = [[t] for t in shard]
        else:
            _record(shard, EpisodeOutcome(1).records([reason]), records_path, done)
            bar.update(1)

    errors: list[str] = []
    bar = tqdm(total=len(trials), initial=len(trials) - len(todo), desc=f"evaluate {policy.name} (ray)",
               disable=not progress)
    try:
        while queue or pending:
            refill()
            timeout = seconds_left([at for _, at in pending.values()], trial_timeout_s)
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=timeout)
            if not ready:  # the oldest shard ran out of time
                ref = min(pending, key=lambda r: pending[r][1])
                shard, _ = pending.pop(ref)
                ray.cancel(ref, force=True)
                split_or_fail(shard, hang_reason(trial_timeout_s))
                continue
            ref = ready[0]
            shard, _ = pending.pop(ref)
            try:
                recs = ray.get(ref)
            except ray.exceptions.WorkerCrashedError as e:
                split_or_fail(shard, f"worker process died running this trial alone ({type(e).__name__})")
                continue
            except ray.exceptions.RayError as e:
                errors.append(f"{shard[0].key}..{shard[-1].key} ({len(shard)} trials): {e}")
                continue
            _record(shard, recs, records_path, done)
            bar.update(len(shard))
    finally:
        bar.close()
    if errors:
        raise ShardsFailed(f"{len(errors)} shard(s) failed on the cluster and were not recorded (rerun to retry "
                           "them; finished trials are kept): " + " | ".join(errors))
    return done
