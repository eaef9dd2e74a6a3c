"""The seeded evaluator: runs a policy over the protocol's trials in parallel CPU worker processes
(gymnasium AsyncVectorEnv, as ManiSkill recommends for its CPU backend), one fresh seeded scene per
trial, terminations ignored. A trial ends once its outcome is decided (its first success, or the step
from which a 3 s hold is out of reach; ManiSkill's evaluations likewise end episodes at success), which
leaves success_once as the full EPISODE_STEPS would (reference replay runs 161 steps per trial);
``stop_when_decided`` False runs every trial to the end instead. Each finished trial is appended to
``records.jsonl`` (flushed and fsynced), so an interrupted run resumes where it stopped and loses
nothing. A policy that raises, returns a wrongly shaped action or NaN/inf fails that trial with the
reason recorded; the other trials go on. A simulation that fails (a worker that raises or dies) is
restarted and the batch's trials are rerun one at a time, so an error fails only its own trial and a
trial's scene, seed and policy state never depend on the trials batched with it. The numbers can: a
neural policy's forward pass over a batch of 2 rounds differently from one over a batch of 1, and
rounding-size differences flip marginal grasps (3 of 30 trials of the shipped generalist between 1 and
2 workers, `leaderboards/hardware_twin/HOW.md`). Run files record the worker count. ``evaluate_in_workers``
(what ``unidex-bench evaluate`` runs for a local policy) avoids both: each worker holds its own copy of
the policy and runs whole trials at batch 1, so records do not depend on the worker count.

A records file is keyed by an identity (the policy and its checkpoint hash or server metadata, the
protocol, task and reference-set versions): ``<run>.identity.json`` beside it. Resuming under another
identity is refused with the differences named, so two policies never share one set of records.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np

from unidex_bench.evaluation.policy import Policy
from unidex_bench.evaluation.protocol import Trial, with_secret
from unidex_bench.runs.identity import with_episode_end
from unidex_bench.runs.records import append_records, check_identity, load_records, trial_key_secret
from unidex_bench.tasks.grasp_lift import EPISODE_STEPS, LIFT_SUCCESS, TASK_VERSION, can_still_succeed
from unidex_bench.utils.processes import preloaded_context, take_environment

LIFT_DETECT = 0.03  # m: above this the object counts as lifted off the table


def failure_mode(success: bool, error: str | None, touched: bool, max_lift: float) -> str | None:
    """How a trial failed (None when it succeeded): an error, never touched (no fingertip contact bit in
    the episode), touched but never lifted above LIFT_DETECT, lifted but never to LIFT_SUCCESS, or lifted
    to LIFT_SUCCESS and not held for the 3 s."""
    if error is not None:
        return "error"
    if success:
        return None
    if max_lift >= LIFT_SUCCESS:
        return "dropped_before_3s"
    if max_lift >= LIFT_DETECT:
        return "lifted_below_0.20m"
    return "touched_not_lifted" if touched else "never_touched"


class EpisodeOutcome:
    """What one batch of ``n`` episodes did, step by step from the task's info: success now and once,
    any fingertip contact, the highest lift; ``records`` turns it into per-trial records.

    ``stop_when_decided``: each trial's record stops at the step its outcome is decided (its first
    success, or the step from which the hold can no longer reach 3 s; ``decided`` says which trials are
    there), so a record never depends on the steps its batch ran after it. success_once is the same as
    over the full episode; success_at_end is then None (the end was not run) and the highest lift and
    contact are those up to the decision. Otherwise every trial runs its EPISODE_STEPS."""

    def __init__(self, n: int, stop_when_decided: bool = False):
        self.n, self.stop_when_decided = n, stop_when_decided
        self.success_once = np.zeros(n, bool)
        self.success = np.zeros(n, bool)
        self.touched = np.zeros(n, bool)
        self.max_lift = np.full(n, -np.inf)
        self.out_of_range = np.zeros(n, int)
        self.decided = np.zeros(n, bool)
        self.steps = np.zeros(n, int)
        self.reference_index = None  # which reference of the set each episode followed, where the task says

    def count_out_of_range(self, action: np.ndarray, low: np.ndarray, high: np.ndarray) -> None:
        """Count steps whose action leaves the action space (a residual controller clips them to it)."""
        if action.shape[-1] == low.shape[-1]:
            self.out_of_range += ((action < low - 1e-6) | (action > high + 1e-6)).any(-1) & ~self.decided

    def update(self, info: dict) -> None:
        live = ~self.decided
        if self.reference_index is None and "reference_index" in info:
            self.reference_index = np.asarray(info["reference_index"], dtype=int).reshape(self.n)
        self.steps += live
        self.success = np.where(live, np.asarray(info["success"], bool).reshape(self.n), self.success)
        self.success_once |= self.success
        self.touched |= live & (np.asarray(info["num_contacts"]).reshape(self.n) > 0)
        lift = np.asarray(info["lift_height"], dtype=float).reshape(self.n)
        self.max_lift = np.where(live, np.maximum(self.max_lift, lift), self.max_lift)
        if self.stop_when_decided:
            hold = np.asarray(info["hold_steps"]).reshape(self.n)
            self.decided |= self.success_once | ~can_still_succeed(hold, self.steps)

    def records(self, errors: list[str | None]) -> list[dict]:
        out = []
        for i in range(self.n):
            ok = bool(self.success_once[i]) and errors[i] is None
            lift = float(self.max_lift[i])
            ran_to_end = not self.stop_when_decided or self.steps[i] >= EPISODE_STEPS
            at_end = bool(self.success[i]) and errors[i] is None if ran_to_end else None
            out.append(dict(success_once=ok, success_at_end=at_end,
                            error=errors[i], failure=failure_mode(ok, errors[i], bool(self.touched[i]), lift),
                            max_lift_m=round(lift, 4) if np.isfinite(lift) else None, touched=bool(self.touched[i]),
                            out_of_range_actions=int(self.out_of_range[i]), steps=int(self.steps[i])))
            if self.reference_index is not None:
                out[-1]["reference_index"] = int(self.reference_index[i])
        return out


def _make_env(obs_mode: str, control_mode: str, first_object: str, references=None, task_version: int = TASK_VERSION):
    environ = dict(os.environ)  # a worker forked from the fork server takes this process's (see worker_context)

    def thunk():
        take_environment(environ)
        import gymnasium as gym

        from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

        import unidex_bench  # noqa: F401

        # no reward: the evaluator reads success only (saves ~10% of a step); no renderer: the state and
        # the ray-cast visuo-tactile observations need none, and without one each scene builds faster
        env = gym.make("UniDexGraspLift-v1", object_ids=[first_object], obs_mode=obs_mode, control_mode=control_mode,
                       reconfiguration_freq=1, reward_mode="none", reference=references, render_backend="none",
                       task_version=task_version)
        return CPUGymWrapper(env, ignore_terminations=True)

    return thunk


def check_action(action, num_envs: int, action_dim: int) -> tuple[np.ndarray, list[str | None]]:
    """(a usable action, per-env error or None). Bad rows are replaced by zeros and reported."""
    try:
        arr = np.asarray(action, dtype=np.float32)
    except (TypeError, ValueError) as e:
        return np.zeros((num_envs, action_dim), np.float32), [f"action is not numeric: {e}"] * num_envs
    if arr.shape != (num_envs, action_dim):
        msg = f"action has shape {arr.shape}; expected ({num_envs}, {action_dim})"
        return np.zeros((num_envs, action_dim), np.float32), [msg] * num_envs
    errors = [None if np.isfinite(row).all() else "action contains NaN or inf" for row in arr]
    arr = np.where(np.isfinite(arr).all(-1, keepdims=True), arr, 0.0).astype(np.float32)
    return arr, errors


def _open_records(records_path: Path, trials: list[Trial], identity: dict | None,
                  stop_when_decided: bool, key_secret: bytes | None = None) -> tuple[dict, list[Trial]]:
    """(the finished records by key, the trials still to run, each with its trial-key secret); checks or
    writes the identity first. Trials of a private set bring their own secret."""
    records_path.parent.mkdir(parents=True, exist_ok=True)
    if identity is not None:
        check_identity(records_path, with_episode_end(identity, stop_when_decided))
    done = load_records(records_path)
    todo = [t for t in trials if t.key not in done]
    if any(not t.secret for t in todo):
        todo = with_secret(todo, trial_key_secret(records_path, key_secret))
    return done, todo


def evaluate(policy: Policy, trials: list[Trial], records_path: Path, workers: int = 2, progress: bool = True,
             device: str = "cpu", gpu_envs: int = 256, identity: dict | None = None,
             references=None, stop_when_decided: bool = True, task_version: int = TASK_VERSION,
             key_secret: bytes | None = None, simulations: "Simulations | None" = None) -> dict[str, dict]:
    """Run every trial not yet in ``records_path``; returns all records by key.

    device "cpu": ``workers`` AsyncVectorEnv processes. device "cuda": ``gpu_envs`` sub-scenes batched in
    ManiSkill's GPU simulation (physx_cuda), one scene per object, reset with the trials' seeds.
    ``identity``: what made these records (see ``check_identity``); resuming under another is refused.
    ``references``: the reference set the trials draw from (a set name or folder; None: the default set),
    the one ``identity`` records; ``task_version`` the task's version, too. ``stop_when_decided``: end each trial once its outcome is decided
    (``EpisodeOutcome``); False: run all EPISODE_STEPS. ``identity`` is checked as ``with_episode_end`` marks it.
    ``key_secret``: the trial-key secret of new records (None: a random one; see ``trial_key_secret``).
    ``simulations``: keep the CPU simulation open in it for the next call with the same modes (see
    ``Simulations``); None: it is built for this call and closed at its end.
    """
    import gymnasium as gym
    from tqdm import tqdm

    records_path = Path(records_path)
    done, todo = _open_records(records_path, trials, identity, stop_when_decided, key_secret)
    if not todo:
        return done
    if device == "cuda":
        return _evaluate_gpu(policy, todo, records_path, done, gpu_envs, progress, references, stop_when_decided,
                             task_version)
    workers = max(1, min(workers, len(todo)))
    import torch

    # The policy runs here, beside `workers` simulation processes: one torch thread, or its intra-op
    # threads spin against the simulation (measured 5x slower for specialists during collection).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)

    def make_venv():
        return gym.vector.AsyncVectorEnv(
            [_make_env(policy.obs_mode, policy.control_mode, todo[0].object_id, references, task_version)
             for _ in range(workers)],
            context=worker_context().get_start_method())

    if simulations is None:
        sim = _Simulation(make_venv)
    else:
        sim = simulations.get((policy.obs_mode, policy.control_mode, str(references), task_version, workers), make_venv)
    bar = tqdm(total=len(trials), initial=len(trials) - len(todo), desc=f"evaluate {policy.name}", disable=not progress)
    try:
        for object_id, group in _by_object(todo).items():
            _run_group(sim, policy, object_id, group, workers, records_path, done, bar, stop_when_decided)
    finally:
        bar.close()
        if simulations is None:
            sim.close()
        torch.set_num_threads(threads)
    return done


class Simulations:
    """CPU simulations kept open across ``evaluate`` calls in this process, one per (observation mode,
    control mode, reference set, task version, worker count): what scores several checkpoints in a row
    (``select.select_checkpoint``) builds its worker processes and scenes once instead of once per
    checkpoint (seconds each, more than a checkpoint's few selection trials take). Records do not depend
    on it: every trial resets a fresh scene from its seed, as the trials of one call do. Use as a context
    manager; leaving it closes every simulation."""

    def __init__(self):
        self._open: dict[tuple, _Simulation] = {}

    def get(self, key: tuple, make) -> "_Simulation":
        if key not in self._open:
            self._open[key] = _Simulation(make)
        return self._open[key]

    def close(self) -> None:
        for sim in self._open.values():
            sim.close()
        self._open.clear()

    def __enter__(self) -> "Simulations":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# A trial's wall-clock limit in the workers: a 200-step trial of the slowest zoo policy takes well under a
# minute on 2 cores, so a trial still running after 10 minutes has a policy that hangs.
TRIAL_TIMEOUT_S = 600.0


def seconds_left(started: list[float], limit_s: float | None) -> float | None:
    """How long to wait before the oldest of the trials (or shards) started at ``started`` (monotonic
    clock) runs out of ``limit_s``; None: no limit."""
    return None if limit_s is None else max(0.0, min(started) + limit_s - time.monotonic())


def hang_reason(limit_s: float) -> str:
    """The failure recorded for a trial still running after ``limit_s``."""
    return f"the trial did not finish within {limit_s:g} s (the policy hangs?); its worker was stopped"



def evaluate_in_workers(recipe: dict, policy: Policy, trials: list[Trial], records_path: Path, workers: int = 2,
                        progress: bool = True, identity: dict | None = None, references=None,
                        stop_when_decided: bool = True, task_version: int = TASK_VERSION,
                        key_secret: bytes | None = None,
                        trial_timeout_s: float | None = TRIAL_TIMEOUT_S) -> dict[str, dict]:
    """``evaluate`` on the CPU with the policy inside each of ``workers`` processes: every worker prepares
    its own copy from ``recipe`` (``submission.prepare_policy``'s arguments) and rolls out whole trials,
    one env each, so no control step waits on a round trip to this process, and a neural policy runs at
    batch 1 whatever the worker count (its outcomes do not depend on it). ``policy`` (prepared here)
    names the run and its modes. Each finished trial is appended at once, as in ``evaluate``. When a
    worker process dies, the trials in flight then run again one at a time, each in a fresh worker, so
    only a trial that kills its worker by itself is recorded as failed (with the reason). A trial still
    running after ``trial_timeout_s`` (a policy that hangs) fails with the reason; the workers are stopped
    and the trials that ran beside it run again in fresh ones."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    from tqdm import tqdm

    records_path = Path(records_path)
    done, todo = _open_records(records_path, trials, identity, stop_when_decided, key_secret)
    if not todo:
        return done
    workers = max(1, min(workers, len(todo)))
    start = (recipe, policy.obs_mode, policy.control_mode, todo[0].object_id, references, stop_when_decided, task_version)
    suspects: list[Trial] = []  # in flight when a worker died: each runs alone next, to find the one that kills
    bar = tqdm(total=len(trials), initial=len(trials) - len(todo), desc=f"evaluate {policy.name}", disable=not progress)
    try:
        while todo:
            alone = suspects[:1]
            batch = alone or [t for t in todo if t not in suspects]
            size = 1 if alone else workers
            context = worker_context()
            with ProcessPoolExecutor(size, mp_context=context, initializer=_worker_start,
                                     initargs=(*start, context.Barrier(size), dict(os.environ))) as pool:
                _wait_until_started(pool, size)
                # at most one trial per worker in flight, so a death leaves only those trials in doubt
                queue, pending, lost, broken, started, timed_out = list(batch), {}, [], False, {}, None
                while (queue or pending) and not lost:
                    while queue and len(pending) < size and not broken:
                        try:
                            future = pool.submit(_worker_trial, queue[0])
                        except BrokenProcessPool:  # a worker died since the last wait: its future names the trial
                            broken = True
                            break
                        pending[future], started[future] = queue.pop(0), time.monotonic()
                    if not pending:  # broken with nothing in flight: a fresh pool takes the rest
                        break
                    finished, _ = wait(pending, timeout=seconds_left([started[f] for f in pending], trial_timeout_s),
                                       return_when=FIRST_COMPLETED)
                    if not finished:  # the oldest trial is out of time: its policy hangs
                        timed_out = pending.pop(min(pending, key=started.get))
                        _stop_workers(pool)
                        break
                    for fut in finished:
                        trial = pending.pop(fut)
                        try:
                            rec = fut.result()
                        except BrokenProcessPool:
                            lost.append(trial)
                            continue
                        _record([trial], [rec], records_path, done)
                        bar.update(1)
            if timed_out is not None:  # it fails; the trials beside it were cut short with their workers and run again
                rec = EpisodeOutcome(1).records([hang_reason(trial_timeout_s)])[0]
                _record([timed_out], [rec], records_path, done)
                bar.update(1)
                if alone:
                    suspects.pop(0)
                todo = [t for t in todo if t.key not in done]
                continue
            if alone and lost:  # it killed its worker by itself: that trial fails, with the reason
                rec = EpisodeOutcome(1).records(["worker process died running this trial alone"])[0]
                _record(alone, [rec], records_path, done)
                bar.update(1)
            elif lost:
                suspects = [*lost, *pending.values()]  # the trials in flight at the death
            if alone:
                suspects.pop(0)
            todo = [t for t in todo if t.key not in done]
    finally:
        bar.close()
    return done


_WORKER: dict = {}


def _stop_workers(pool) -> None:
    """Terminate a process pool's workers (one runs a policy that hangs). concurrent.futures has no public
    call for it; its pool then reports itself broken and shuts down."""
    for process in list(getattr(pool, "_processes", {}).values()):
        process.terminate()


def prepare_worker(recipe: dict, obs_mode: str, control_mode: str, first_object: str,
                   references, task_version: int = TASK_VERSION) -> tuple[Policy, "_Simulation"]:
    """A rollout worker's policy (from ``recipe``, ``submission.prepare_policy``'s arguments) and its one
    simulated env: what each local worker process and each Ray task runs its trials with, at batch 1."""
    import gymnasium as gym
    import torch

    from unidex_bench.evaluation.submission import prepare_policy

    torch.set_num_threads(1)  # one core per worker: intra-op threads would spin against the other workers
    sim = _Simulation(lambda: gym.vector.SyncVectorEnv([_make_env(obs_mode, control_mode, first_object, references,
                                                                  task_version)]))
    return prepare_policy(**recipe), sim


def worker_context():
    """The start method of the evaluator's worker processes: forked from a server that has imported this
    module's stack once, so that every later pool starts in milliseconds (the pipeline's and a
    selection's many evaluations, the fresh pools that replace a dead or hung worker); each worker takes
    this process's environment variables (``take_environment``)."""
    return preloaded_context(["unidex_bench.evaluation.runner"])


def _worker_start(recipe: dict, obs_mode: str, control_mode: str, first_object: str, references,
                  stop_when_decided: bool, task_version: int, started, environ: dict) -> None:
    take_environment(environ)
    _WORKER["policy"], _WORKER["sim"] = prepare_worker(recipe, obs_mode, control_mode, first_object, references,
                                                       task_version)
    _WORKER["stop_when_decided"], _WORKER["started"] = stop_when_decided, started


# How long a pool's workers may take to import, load the policy and build their env before the trial
# clocks start anyway (a policy whose constructor hangs then fails its trials by the trial limit).
WORKER_START_TIMEOUT_S = 600.0


def _worker_ready() -> None:
    """Return once every worker of the pool has started: each blocks on the pool's barrier, so each of the
    pool's ``size`` ready calls runs in a different worker."""
    _WORKER["started"].wait(WORKER_START_TIMEOUT_S)


def _wait_until_started(pool, size: int) -> None:
    """Start all of ``pool``'s workers before any trial is submitted, so that a trial's time limit counts
    the trial alone: a pool starts its workers on demand, and a worker's start (imports, the policy, the
    env: tens of seconds on a slow machine) would otherwise count against the first trial it runs. A
    worker that fails to start breaks the pool, which the trial loop handles as a death."""
    from concurrent.futures import wait

    wait([pool.submit(_worker_ready) for _ in range(size)], timeout=WORKER_START_TIMEOUT_S)


def _worker_trial(trial: Trial) -> dict:
    """One trial in this worker: ``evaluate``'s episode loop and simulation-failure handling, at batch 1."""
    return _run_alone(_WORKER["sim"], _WORKER["policy"], trial.object_id, trial, 1, _WORKER["stop_when_decided"])


class _Simulation:
    """The vector env the trials run in; ``restart()`` replaces it after the simulation failed."""

    def __init__(self, make):
        self._make = make
        self.venv = make()

    def restart(self) -> None:
        try:
            self.venv.close(terminate=True)
        except Exception:  # a broken pool may not close cleanly; it is replaced either way
            pass
        self.venv = self._make()

    def close(self) -> None:
        self.venv.close()


def _by_object(todo: list[Trial]) -> dict[str, list[Trial]]:
    out: dict[str, list[Trial]] = {}
    for t in todo:
        out.setdefault(t.object_id, []).append(t)
    return out


def _run_group(sim: _Simulation, policy: Policy, object_id: str, group: list[Trial], n: int, records_path: Path,
               done: dict, bar, stop_when_decided: bool = False):
    """An object's trials, ``n`` at a time (one per env), each batch recorded as soon as it ends. When the
    simulation fails, it is restarted and each trial of the batch runs alone (the other envs repeat its
    seed), so only a trial that fails by itself is recorded as failed, with the error."""
    for start in range(0, len(group), n):
        batch = group[start : start + n]
        padded = batch + [batch[-1]] * (n - len(batch))  # pad the last batch
        try:
            recs = _run_batch(sim.venv, policy, object_id, [t.seed for t in padded], [t.policy_key for t in padded], n,
                              stop_when_decided)
        except Exception:
            sim.restart()
            recs = [_run_alone(sim, policy, object_id, t, n, stop_when_decided) for t in batch]
        _record(batch, recs, records_path, done)
        bar.update(len(batch))


def _run_alone(sim: _Simulation, policy: Policy, object_id: str, trial: Trial, n: int,
               stop_when_decided: bool = False) -> dict:
    try:
        return _run_batch(sim.venv, policy, object_id, [trial.seed] * n, [trial.policy_key] * n, n, stop_when_decided)[0]
    except Exception as e:
        sim.restart()
        return EpisodeOutcome(1).records([f"simulation failed: {type(e).__name__}: {e}"])[0]


def _record(batch: list[Trial], recs: list[dict], records_path: Path, done: dict) -> None:
    recs = recs[: len(batch)]
    for t, rec in zip(batch, recs):
        rec.update(key=t.key, object_id=t.object_id, eval_seed=t.eval_seed, index=t.index, **t.seed_record())
    append_records(records_path, recs)
    for rec in recs:
        done[rec["key"]] = rec


class _NumpyVectorEnv:
    """ManiSkill's GPU vector env seen with numpy observations and infos, like AsyncVectorEnv."""

    def __init__(self, env):
        self.env = env

    def reset(self, seed, options):
        from mani_skill.utils import common

        options = {k: v for k, v in options.items() if k != "object_id"}  # one scene per object here
        obs, info = self.env.reset(seed=seed, options=options)
        return common.to_numpy(obs), common.to_numpy(info)

    def step(self, action):
        from mani_skill.utils import common

        out = self.env.step(common.to_tensor(action, device=self.env.device))
        return tuple(common.to_numpy(x) for x in out)

    @property
    def single_action_space(self):
        return self.env.single_action_space

    def close(self, **kwargs):
        self.env.close()


def _evaluate_gpu(policy: Policy, todo: list[Trial], records_path: Path, done: dict, num_envs: int, progress: bool,
                  references=None, stop_when_decided: bool = True, task_version: int = TASK_VERSION):
    import gymnasium as gym
    from tqdm import tqdm

    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    import unidex_bench  # noqa: F401

    bar = tqdm(total=len(todo), desc=f"evaluate {policy.name} (GPU)", disable=not progress)
    for object_id, group in _by_object(todo).items():
        n = min(num_envs, len(group))

        def make_venv(object_id=object_id, n=n):
            env = gym.make("UniDexGraspLift-v1", object_ids=[object_id], num_envs=n, obs_mode=policy.obs_mode,
                           control_mode=policy.control_mode, sim_backend="physx_cuda", reward_mode="none",
                           reference=references, task_version=task_version)
            return _NumpyVectorEnv(ManiSkillVectorEnv(env, ignore_terminations=True, auto_reset=False))

        sim = _Simulation(make_venv)
        try:
            _run_group(sim, policy, object_id, group, n, records_path, done, bar, stop_when_decided)
        finally:
            sim.close()
    bar.close()
    return done


POLICY_CALL_TIMEOUT_S = TRIAL_TIMEOUT_S


class PolicyTimeout(BaseException):
    """A policy's reset or act did not return within POLICY_CALL_TIMEOUT_S. A BaseException, as
    KeyboardInterrupt is, so that a policy's own ``except Exception`` does not swallow it."""


@contextlib.contextmanager
def policy_call_limit(what: str):
    """Raise PolicyTimeout in this (main) thread if the block runs past POLICY_CALL_TIMEOUT_S: the batched
    CPU and GPU paths run the policy in the evaluator's own process, where no worker can be killed instead.
    A real-time timer's signal interrupts Python code and sleeps; a call blocked inside C code that never
    returns to the interpreter is not interrupted (the worker paths' limits kill their process instead)."""
    limit = POLICY_CALL_TIMEOUT_S
    if limit is None or threading.current_thread() is not threading.main_thread():
        yield
        return

    def expired(signum, frame):
        raise PolicyTimeout(f"the policy's {what} did not return within {limit:g} s (the policy hangs?)")

    previous = signal.signal(signal.SIGALRM, expired)
    # re-armed every second after it first fires, in case the policy swallows one; the timer it replaces
    # (if any) is put back after
    outer = signal.setitimer(signal.ITIMER_REAL, limit, 1.0)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        if outer[0] > 0:
            signal.setitimer(signal.ITIMER_REAL, *outer)


def _run_batch(venv, policy: Policy, object_id: str, seeds: list[int], keys: list[int], n: int,
               stop_when_decided: bool = False) -> list[dict]:
    """One batch of trials: the scenes reset with the trials' ``seeds``, the policy with their ``keys``
    (never the seeds: a policy must not be able to tell which trial it is in). A policy call running
    past POLICY_CALL_TIMEOUT_S fails the batch's undecided trials with the reason."""
    obs, _ = venv.reset(seed=seeds, options={"object_id": object_id})
    space = venv.single_action_space
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    outcome = EpisodeOutcome(n, stop_when_decided)
    errors: list[str | None] = [None] * n
    try:
        with policy_call_limit("reset"):
            policy.reset(n, keys)
    except (Exception, PolicyTimeout) as e:  # a failing policy fails its trials, not the run
        return outcome.records([f"policy reset failed: {type(e).__name__}: {e}"] * n)
    for _ in range(EPISODE_STEPS):
        try:
            with policy_call_limit("act"):
                raw = policy.act(obs)
        except (Exception, PolicyTimeout) as e:
            errors = [errors[i] or f"policy act failed: {type(e).__name__}: {e}" for i in range(n)]
            break
        action, bad = check_action(raw, n, policy.action_dim)
        errors = [errors[i] or bad[i] for i in range(n)]
        outcome.count_out_of_range(action, low, high)
        obs, _, _, _, info = venv.step(action)
        outcome.update(info)
        if outcome.decided.all():
            break
    return outcome.records(errors)
