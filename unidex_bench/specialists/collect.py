"""Demonstration collection from specialist rollouts (paper Sec. "Robot Demonstrations from Specialist
Rollouts"): roll out a candidate episode; admit it only when the specialist then succeeds in all of
5 verification rollouts of the same episode with varied initial perturbations of the object placement.

Each admitted trajectory stores per step the ``visuotactile`` observation (pcd 512x6, proprio 42,
contact 4), the state baselines' observation (object one-hot and pose), the action = the final corrected
21-D target (eq. action), the raw residual, and ManiSkill's env states. Actions replay open loop in the
control mode ``pd_wrist_fingertip_target``. Collection is balanced per object, resumable (the shards are
the record of what is kept, ``collection_state.json`` of what was tried), and writes a dataset card.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from unidex_bench.paths import atomic_write_text
from unidex_bench.references.pool import reference_set_info
from unidex_bench.references.sets import reference_set_for_policy, same_reference_set
from unidex_bench.specialists.trajectory_io import (
    Episode, Shard, collected_reference_set, collected_task_version, shards, stack_steps,
)
from unidex_bench.tasks.grasp_lift import EPISODE_STEPS, can_still_succeed
from unidex_bench.tasks.versions import TASK_VERSION

COLLECT_SEED_BASE = 500_000  # candidate k of an object uses seed 500_000 + k: a training seed (< 10^6)
TARGET_CONTROL_MODE = "pd_wrist_fingertip_target"


@dataclass
class VerificationConfig:
    rollouts: int = 5
    max_shift: float = 0.01  # m, uniform +- in x and y
    max_yaw_deg: float = 5.0  # uniform +-

    def perturbation(self, seed: int, j: int) -> tuple[float, float, float]:
        rng = np.random.default_rng([seed, j])
        dx, dy = rng.uniform(-self.max_shift, self.max_shift, size=2)
        return float(dx), float(dy), float(math.radians(rng.uniform(-self.max_yaw_deg, self.max_yaw_deg)))


@dataclass
class VerificationResult:
    admitted: bool
    candidate_success: bool
    rollouts_run: int = 0
    rollouts_succeeded: int = 0


def verify(candidate_success: bool, rollout: Callable[[int], bool], rollouts: int = 5) -> VerificationResult:
    """The admission filter: a successful candidate, then ``rollouts`` verification successes in a row
    (``rollout(j)`` runs the j-th; it stops at the first failure, which already decides)."""
    if not candidate_success:
        return VerificationResult(False, False)
    for j in range(rollouts):
        if not rollout(j):
            return VerificationResult(False, True, j + 1, j)
    return VerificationResult(True, True, rollouts, rollouts)


@dataclass
class CollectionState:
    """What was tried for one object (what was kept is in the shards)."""

    next_candidate: int = 0
    candidates: int = 0
    candidate_failures: int = 0
    verification_rejections: int = 0
    verification_rollouts: int = 0
    verification_successes: int = 0
    wall_s: float = 0.0

    @classmethod
    def load(cls, path: Path) -> "CollectionState":
        if not path.is_file():
            return cls()
        try:
            return cls(**json.loads(path.read_text()))
        except (json.JSONDecodeError, TypeError) as e:
            raise ValueError(f"{path}: unreadable collection state ({e}); delete it to recount (the kept "
                             "trajectories in the shards are not affected)") from None

    def save(self, path: Path) -> None:
        atomic_write_text(path, json.dumps(asdict(self), indent=1))


@dataclass
class CollectConfig:
    per_object: int = 1000  # the paper's balanced dataset: 1,000 per object
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    shard_size: int = 50  # episodes per .h5 shard
    max_candidates: int | None = None  # per object; default 20 x per_object
    references: str | None = None  # a reference set name or folder; None: the one the specialist was trained on
    # End a rollout once its outcome is decided: a verification rollout at its first success, any rollout
    # once success is out of reach. The kept set is the same either way (``False``: every rollout runs
    # its 200 steps, the reference path of ``benchmarks/bench_pipeline.py``).
    stop_when_decided: bool = True
    task_version: int = TASK_VERSION  # the task version rolled out on (recorded in every trajectory's env_kwargs)


class RolloutEnv:
    """One CPU env in the specialist's observation and control mode, rolling out whole episodes."""

    def __init__(self, object_id: str, references: str, task_version: int = TASK_VERSION):
        import gymnasium as gym

        import unidex_bench  # noqa: F401

        self.object_id = object_id
        self.env_kwargs = dict(object_ids=[object_id], obs_mode="state", control_mode="pd_wrist_fingertip_residual",
                               reconfiguration_freq=1, sim_backend="physx_cpu", reward_mode="none", reference=references,
                               render_backend="none",  # state observations: no renderer (the scene builds faster)
                               task_version=int(task_version))
        self.env = gym.make("UniDexGraspLift-v1", **self.env_kwargs)
        self.task = self.env.unwrapped

    def run(self, policy, seed: int, perturbation=None, record: bool = False, stop_when_decided: bool = False):
        """One episode; returns (success_once, Episode or None).

        ``stop_when_decided``: stop once success_once is decided (a success, or success out of reach),
        except that a recorded episode that succeeds runs its full length (it may be kept). An episode
        stopped short of success returns no Episode: it is never kept."""
        import torch

        options = {} if perturbation is None else {"placement_perturbation": perturbation}
        obs, _ = self.env.reset(seed=seed, options=options)
        policy.reset(1, [seed])  # training seeds are no secret: the key is the seed (evaluations hide theirs)
        steps_obs, states, actions, residuals, success, fail = [], [], [], [], [], []
        if record:
            steps_obs.append(_numpy(self.task.demonstration_obs()))
            states.append(_numpy(self.task.get_state_dict()))
        success_once = False
        for t in range(1, EPISODE_STEPS + 1):
            u = np.asarray(policy.act(obs.cpu().numpy() if torch.is_tensor(obs) else obs), dtype=np.float32)
            obs, _, _, _, info = self.env.step(torch.as_tensor(u))
            ok = bool(info["success"][0])
            success_once |= ok
            if stop_when_decided:
                if success_once and not record:
                    return True, None
                if not success_once and not can_still_succeed(int(info["hold_steps"][0]), t):
                    return False, None
            if record:
                actions.append(self.task.agent.controller.last_target[0].cpu().numpy())
                residuals.append(u[0])
                success.append(ok)
                fail.append(bool(info["fail"][0]))
                steps_obs.append(_numpy(self.task.demonstration_obs()))
                states.append(_numpy(self.task.get_state_dict()))
        if not record:
            return success_once, None
        ep = Episode(seed=seed, actions=np.stack(actions), obs=stack_steps(steps_obs), env_states=stack_steps(states),
                     success=np.array(success), fail=np.array(fail), extras=dict(residuals=np.stack(residuals)),
                     reset_kwargs=dict(seed=seed, options={}),
                     info=dict(success=bool(success[-1]), success_once=success_once, reference=int(self.task.ref_index[0])))
        return success_once, ep

    def close(self):
        self.env.close()


def _numpy(tree):
    if isinstance(tree, dict):
        return {k: _numpy(v) for k, v in tree.items()}
    import torch

    return tree[0].cpu().numpy() if torch.is_tensor(tree) else np.asarray(tree)[0]


def env_info(env_kwargs: dict) -> dict:
    return dict(env_id="UniDexGraspLift-v1", max_episode_steps=EPISODE_STEPS,
                env_kwargs=dict(env_kwargs, control_mode=TARGET_CONTROL_MODE))


def kept_seeds(folder: Path) -> list[int]:
    return [e["episode_seed"] for s in shards(folder) for e in s.episodes()]


def trajectories_sha256(folder: Path, limit: int | None = None) -> str:
    """sha256 of what an object's kept trajectories hold: each episode's arrays (by name, dtype and shape)
    in the shards' order, not the files' bytes (the same arrays may sit in another HDF5 layout). PhysX on
    the CPU may compute other bits on another processor model, so a dataset regenerated on another machine
    is compared with the one it replaces through this hash. ``limit``: over the first N kept only (a
    larger collection's prefix against a smaller one's whole)."""
    import hashlib
    import itertools

    import h5py

    digest = hashlib.sha256()
    episodes = ((shard, e) for shard in shards(folder) for e in shard.read_json()["episodes"])
    for shard, episode in itertools.islice(episodes, limit):
        path, group = shard.episode_location(episode)
        digest.update(f"{episode['episode_seed']}|".encode())
        with h5py.File(path, "r") as f:
            names = []
            f[group].visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
            for name in sorted(names):
                array = np.ascontiguousarray(f[group][name][()])
                digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
                digest.update(array.tobytes())
    return digest.hexdigest()


def _open_collection(object_id: str, policy_spec: str, out: Path, cfg: CollectConfig, load_policy: Callable | None):
    """What collecting and regenerating both start with: the object's folder (its shards validated), the
    specialist, and the reference set, checked against what the folder already holds."""
    from unidex_bench.evaluation.policy import BUILTIN

    if load_policy is None:
        def load_policy(spec):
            if spec not in BUILTIN:
                raise ValueError(f"{spec!r}: pass load_policy= (unidex_bench.evaluation.submission.load_policy) "
                                 f"to collect from checkpoints; built-in policies are {sorted(BUILTIN)}")
            return BUILTIN[spec]()

    import torch

    # One process rolls out one object: torch's intra-op threads would only spin against the simulation
    # (measured: 6.6 s per episode with the default 2 threads in each of 2 processes on 2 cores).
    torch.set_num_threads(1)
    folder = Path(out) / object_id
    folder.mkdir(parents=True, exist_ok=True)
    metas = [s.validate() for s in shards(folder)]  # a corrupt shard is named before any work is done
    policy = load_policy(policy_spec)
    if policy.control_mode != "pd_wrist_fingertip_residual" or policy.obs_mode != "state":
        raise ValueError(f"{policy_spec!r} is a {policy.obs_mode}/{policy.control_mode} policy; collection rolls out "
                         "residual specialists (obs_mode 'state', control_mode 'pd_wrist_fingertip_residual')")
    references = str(reference_set_for_policy(policy, cfg.references))
    for meta in metas:  # an object's trajectories all come from one reference set
        made_with = collected_reference_set(meta)
        if not same_reference_set(made_with, references):
            raise ValueError(f"{folder} holds trajectories collected on the reference set {made_with!r}, not "
                             f"{references!r}; collect into another --out, or pass --references {made_with}")
        if collected_task_version(meta) != cfg.task_version:
            raise ValueError(f"{folder} holds trajectories collected on task version {collected_task_version(meta)}, "
                             f"not {cfg.task_version}; collect into another --out, or pass --task-version "
                             f"{collected_task_version(meta)}")
    source = dict(policy=policy_spec, policy_name=policy.name, checkpoint_sha256=getattr(policy, "checkpoint_sha256", None))
    return folder, policy, references, source


def _keep(folder: Path, ep: Episode, env: RolloutEnv, cfg: CollectConfig, description: str, kept: list[int]) -> None:
    """Append a kept episode to the object's last open shard, or a new one (sealing a full one), and its
    seed to ``kept``. A sealed shard that is not full (a finished collection of fewer, resumed to more)
    is left as it is: the episodes' order, not their files, is the dataset (``trajectories_sha256``)."""
    existing = shards(folder)
    last = existing[-1] if existing else None
    if last is not None and not last.read_json().get("sealed") and len(last.episodes()) >= cfg.shard_size:
        last.seal()  # full, but a kill came before its sealing
    if last is None or last.read_json().get("sealed"):
        last = Shard(folder / f"shard_{len(existing):03d}.h5")
    last.append(ep, env_info(env.env_kwargs), "rl", description, TARGET_CONTROL_MODE)
    kept.append(ep.seed)
    if len(last.episodes()) >= cfg.shard_size:
        last.seal()  # full: its parts become the one ManiSkill .h5


def collect_object(object_id: str, policy_spec: str, out: Path, cfg: CollectConfig = CollectConfig(),
                   progress: bool = True, on_kept: Callable[[int], None] | None = None,
                   load_policy: Callable | None = None) -> dict:
    """Collect until ``cfg.per_object`` trajectories of ``object_id`` are kept; resumes from ``out``.

    ``load_policy(spec)`` turns the spec into a policy (the command line passes the evaluator's loader,
    which knows checkpoints, entry points and servers); without it only built-in names are known. The
    summary names the kept seeds in order (``kept_seeds``), from which ``regenerate_object`` rebuilds
    the same trajectories without the rejected candidates and the verification rollouts."""
    from tqdm import tqdm

    folder, policy, references, source = _open_collection(object_id, policy_spec, out, cfg, load_policy)
    state_path = folder / "collection_state.json"
    state = CollectionState.load(state_path)
    kept = kept_seeds(folder)
    if kept:  # a kill after a shard write and before the state write: the shards win
        state.next_candidate = max(state.next_candidate, max(kept) - COLLECT_SEED_BASE + 1)
    references_info = reference_set_info([object_id], references)
    max_candidates = cfg.max_candidates or 20 * cfg.per_object
    env = RolloutEnv(object_id, references, cfg.task_version)
    bar = tqdm(total=cfg.per_object, initial=min(len(kept), cfg.per_object), desc=f"collect {object_id}",
               disable=not progress)
    t0, wall0 = time.monotonic(), state.wall_s
    try:
        while len(kept) < cfg.per_object and state.next_candidate < max_candidates:
            seed = COLLECT_SEED_BASE + state.next_candidate
            ok, ep = env.run(policy, seed, record=True, stop_when_decided=cfg.stop_when_decided)
            result = verify(ok, lambda j: env.run(policy, seed, cfg.verification.perturbation(seed, j),
                                                  stop_when_decided=cfg.stop_when_decided)[0],
                            cfg.verification.rollouts)
            if result.admitted:
                ep.info.update(verification=asdict(result), source=source)
                _keep(folder, ep, env, cfg, f"verified rollouts of {policy.name} ({cfg.verification.rollouts} "
                      "verification rollouts)", kept)
                bar.update(1)
            state.next_candidate += 1
            state.candidates += 1
            state.candidate_failures += int(not result.candidate_success)
            state.verification_rejections += int(result.candidate_success and not result.admitted)
            state.verification_rollouts += result.rollouts_run
            state.verification_successes += result.rollouts_succeeded
            state.wall_s = wall0 + time.monotonic() - t0
            state.save(state_path)
            if result.admitted and on_kept is not None:
                on_kept(len(kept))
    finally:
        bar.close()
        env.close()
    for s in shards(folder):  # a finished (or resumed and finished) collection leaves only sealed shards
        s.seal()
    if len(kept) < cfg.per_object:
        print(f"{object_id}: only {len(kept)} of {cfg.per_object} kept after {state.candidates} candidates "
              f"(max_candidates {max_candidates})")
    return dict(object_id=object_id, kept=len(kept), **asdict(state), source=source, references=references_info,
                task_version=cfg.task_version, kept_seeds=kept)


class RegenerationDiverged(RuntimeError):
    """A recorded kept seed did not succeed when rolled out again: this processor computes other bits
    than the one that collected it, and the seed list no longer names verified trajectories."""


def regenerate_object(object_id: str, policy_spec: str, out: Path, seeds: list[int], cfg: CollectConfig = CollectConfig(),
                      progress: bool = True, load_policy: Callable | None = None) -> dict:
    """Rebuild an object's kept trajectories from the seeds a collection kept (its summary's
    ``kept_seeds``, in order): each seed rolled out once, recorded, without the rejected candidates and
    the verification rollouts, which decided only which seeds to keep (a rollout is a function of its
    seed, so the same processor model gives the same bits). Resumes from ``out``. Whether the result is
    the recorded collection is for the caller to check with ``trajectories_sha256`` against its hashes:
    PhysX on another processor model may compute other bits, and a seed that then fails raises
    ``RegenerationDiverged`` (collect instead). Returns dict(object_id, kept, kept_seeds, wall_s)."""
    from tqdm import tqdm

    folder, policy, references, source = _open_collection(object_id, policy_spec, out, cfg, load_policy)
    seeds = [int(s) for s in seeds]
    kept = kept_seeds(folder)
    if kept != seeds[:len(kept)]:
        raise ValueError(f"{folder} holds seeds {kept[:5]}... that are not a prefix of the seeds to regenerate "
                         f"{seeds[:5]}...; regenerate into an empty folder")
    env = RolloutEnv(object_id, references, cfg.task_version)
    bar = tqdm(total=len(seeds), initial=len(kept), desc=f"regenerate {object_id}", disable=not progress)
    t0 = time.monotonic()
    try:
        for seed in seeds[len(kept):]:
            ok, ep = env.run(policy, seed, record=True, stop_when_decided=cfg.stop_when_decided)
            if not ok:
                raise RegenerationDiverged(
                    f"{object_id}: kept seed {seed} fails when rolled out again on this processor; its "
                    "trajectories differ from the recorded collection's: collect them instead")
            # not verified again here: the recorded collection admitted this seed
            ep.info.update(verification=dict(admitted=True, regenerated_from_kept_seeds=True), source=source)
            _keep(folder, ep, env, cfg, f"regenerated verified rollouts of {policy.name} (the kept seeds of a "
                  f"collection with {cfg.verification.rollouts} verification rollouts)", kept)
            bar.update(1)
    finally:
        bar.close()
        env.close()
    for s in shards(folder):
        s.seal()
    return dict(object_id=object_id, kept=len(kept), kept_seeds=kept, wall_s=time.monotonic() - t0)


def _compare_with(previous: dict, rows: list[dict], cpu: str) -> dict:
    """Which objects' trajectories equal, bit for bit, those of ``previous`` (an earlier card of the
    dataset this one regenerates), among those collected from the same specialist on the same references."""
    before = {r["object_id"]: r for r in previous.get("objects", [])}
    same, different, not_comparable = [], [], []
    for r in rows:
        b = before.get(r["object_id"])
        if b is None:  # not in the earlier dataset (or not collected again): nothing to compare
            continue
        comparable = (b.get("content_sha256") and b["source"].get("checkpoint_sha256")
                      == r["source"].get("checkpoint_sha256") and b["references"].get("sha256") == r["references"].get("sha256"))
        if not comparable:
            not_comparable.append(r["object_id"])
        else:
            (same if b["content_sha256"] == r["content_sha256"] else different).append(r["object_id"])
    # the earlier card's hashes kept here: the archive's card is replaced by this one
    return dict(previous_cpu=previous.get("cpu"), cpu=cpu, same=same, different=different, not_comparable=not_comparable,
                previous_content_sha256={o: before[o].get("content_sha256") for o in same + different + not_comparable})


def write_card(out: Path, summaries: list[dict], previous: dict | None = None) -> Path:
    """dataset_card.json and README.md: counts, verification statistics, source, reference set, size, time
    per kept trajectory, each object's trajectories' content hash and the processor that collected them.
    ``previous``: the card of the dataset this one regenerates (another machine's, say); the card then
    says which objects came out the same bit for bit. A dataset holds one reference set: objects
    collected on different ones are refused."""
    from unidex_bench.utils.provenance import cpu_model

    out = Path(out)
    set_ids = {s["object_id"]: s["references"]["id"] for s in summaries}
    if len(set(set_ids.values())) > 1:
        raise ValueError(f"{out}: the objects were collected on different reference sets ({set_ids}); a dataset "
                         "holds one set: collect each set into its own --out, or pass one --references")
    versions = {s["object_id"]: s.get("task_version", 3) for s in summaries}
    if len(set(versions.values())) > 1:
        raise ValueError(f"{out}: the objects were collected on different task versions ({versions}); a dataset "
                         "holds one: collect each version into its own --out")
    rows = []
    for s in summaries:
        folder = out / s["object_id"]
        size = sum(p.stat().st_size for p in folder.glob("shard_*"))
        rows.append(dict(s, bytes=size, content_sha256=trajectories_sha256(folder), seconds_per_kept=round(s["wall_s"] / s["kept"], 2) if s["kept"] else None,
                         candidate_success_rate=round(1 - s["candidate_failures"] / max(1, s["candidates"]), 3),
                         admission_rate=round(s["kept"] / max(1, s["candidates"]), 3)))
    card = dict(format="ManiSkill trajectory (.h5 + .json per shard); actions: 21-D final corrected targets "
                "(control mode pd_wrist_fingertip_target); obs: pcd (512, 6), proprio (42), contact (4), "
                "object_id (15), object_pose (7)", seed_base=COLLECT_SEED_BASE, objects=rows,
                reference_set=next(iter(set_ids.values()), None), task_version=next(iter(versions.values()), None),
                total_kept=sum(r["kept"] for r in rows), total_bytes=sum(r["bytes"] for r in rows), cpu=cpu_model())
    compared = _compare_with(previous, rows, card["cpu"]) if previous is not None else {}
    if compared.get("previous_content_sha256"):  # some object of the earlier dataset was collected again
        card["regenerated"] = compared
    atomic_write_text(out / "dataset_card.json", json.dumps(card, indent=1))
    lines = ["# UniDex demonstration dataset", "", "Verified specialist rollouts (paper Sec. \"Robot Demonstrations "
             "from Specialist Rollouts\"): a candidate is kept only after all verification rollouts succeed.", "",
             "| object | kept | candidates | candidate success | admitted | verification rollouts (ok/run) | "
             "MB | s per kept | source |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['object_id']} | {r['kept']} | {r['candidates']} | {100 * r['candidate_success_rate']:.1f}% | "
                     f"{100 * r['admission_rate']:.1f}% | {r['verification_successes']}/{r['verification_rollouts']} | "
                     f"{r['bytes'] / 1e6:.1f} | {r['seconds_per_kept']} | {r['source']['policy_name']} "
                     f"({(r['source']['checkpoint_sha256'] or '-')[:12]}) |")
    lines += ["", f"Total: {card['total_kept']} trajectories, {card['total_bytes'] / 1e6:.1f} MB. Reference set: "
              f"{card['reference_set']} (its sha256 per object in dataset_card.json). Collected on: {card['cpu']}.", ""]
    if "regenerated" in card:
        r = card["regenerated"]
        lines += [f"Regenerated from the same specialists and references as a dataset collected on "
                  f"{r['previous_cpu'] or 'an unrecorded processor'}: the same bit for bit for "
                  f"{len(r['same'])} objects" + (f"; different for {', '.join(r['different'])}" if r["different"] else "")
                  + (f"; not comparable for {', '.join(r['not_comparable'])} (another specialist or reference "
                     "set, or no content hash in the earlier card)" if r["not_comparable"] else "") + ".", ""]
    atomic_write_text(out / "README.md", "\n".join(lines))
    return out / "dataset_card.json"
