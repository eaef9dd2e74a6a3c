"""A run's identity: what its records depend on, built here for every kind of run.

Records are keyed by their identity (``records.check_identity`` refuses a resume under another one, naming
the differences) and an evaluation's default run name ends with its hash, so an identity must be built the
same way wherever a run is made: ``evaluation_identity`` for an evaluation in simulation (the evaluator,
checkpoint selection, the twin's consistency check, scripts and benchmarks) and
``hardware_session_identity`` for a session of the hardware protocol. An evaluation describes its
policy by ``policy_identity``; a hardware session each of its policies by its metadata, with their specs
among what the command knows of the rig (the keys sessions have always recorded, so they resume).
"""

from __future__ import annotations

from unidex_bench.evaluation.protocol import PROTOCOL_VERSION
from unidex_bench.references.pool import reference_set_info
from unidex_bench.tasks.grasp_lift import task_info
from unidex_bench.tasks.versions import TASK_VERSION

# the identity's ``episodes`` when trials end at their decision (``with_episode_end``)
END_WHEN_DECIDED = "end when decided"
# the identity's ``execution`` when the policy runs inside each simulation worker at batch 1
IN_WORKERS = "policy in each worker, batch 1"


def policy_identity(policy, spec: str) -> dict:
    """A policy as its runs record it: its metadata, where it came from (``spec``: a built-in name, a
    checkpoint path relative to the repository, an entry point or a server address) and, for a checkpoint,
    its weights' sha256."""
    return dict(policy.metadata(), spec=spec, checkpoint_sha256=getattr(policy, "checkpoint_sha256", None))


def evaluation_identity(policy, policy_spec: str, objects, references=None, task_version: int = TASK_VERSION, *,
                        gpu_simulation: bool = False, in_workers: bool = False, seed_set: str | None = None,
                        stop_when_decided: bool = False) -> dict:
    """What the records of an evaluation depend on: the policy (``policy_identity``), the protocol, the
    task (its version among them) and the reference set the trials draw from (``references``: a set name or
    folder; None: the default set). The options mark what else changes the records:
    ``gpu_simulation`` (GPU and CPU PhysX differ, so their records never pool; CPU identities name no
    backend and keep their hash), ``in_workers`` (the policy runs inside each worker at batch 1),
    ``seed_set`` (a private set's fingerprint: other trials, never pooled with the public ones) and
    ``stop_when_decided`` (``with_episode_end``)."""
    protocol = dict(version=PROTOCOL_VERSION) if seed_set is None else dict(version=PROTOCOL_VERSION, seed_set=seed_set)
    identity = dict(policy=policy_identity(policy, policy_spec), protocol=protocol,
                    task=task_info(policy.obs_mode, policy.control_mode, task_version),
                    references=reference_set_info(objects, references))
    if gpu_simulation:
        identity["sim_backend"] = "physx_cuda"
    if in_workers:
        identity["execution"] = IN_WORKERS
    return with_episode_end(identity, stop_when_decided)


def with_episode_end(identity: dict, stop_when_decided: bool) -> dict:
    """``identity`` naming how its trials end: ``episodes`` END_WHEN_DECIDED, or no key for full episodes
    (the identities, and run-name hashes, of the runs made before trials could end early)."""
    identity = {k: v for k, v in identity.items() if k != "episodes"}
    return dict(identity, episodes=END_WHEN_DECIDED) if stop_when_decided else identity


def hardware_session_identity(policies: dict, schedule, loop: dict, **rig) -> dict:
    """What a hardware session's records depend on: its policies by label (their metadata), the
    placement schedule (``Placement``s: key, seed, the order of the policies), the deployment loop's
    configuration (``LoopConfig.to_dict()``) and what the command knows of the rig (``rig``: its name, the
    policies' specs, the calibrations, the twin's sensors)."""
    return dict(protocol="hardware-table-1", policies={k: policies[k].metadata() for k in sorted(policies)},
                schedule=[dict(key=p.key, seed=p.seed, order=list(p.order)) for p in schedule], loop=loop, **rig)
