"""`unidex-bench evaluate`: run a policy on the protocol, print the per-object table and write the run
file (``<out>/runs/<run>.json``) beside its records; the command then rebuilds the board pages from the
run files (the leaderboards read runs; evaluation never writes a board)."""

from __future__ import annotations

import os
from pathlib import Path

from unidex_bench.evaluation.protocol import (PRIVATE, load_private_secret, private_seed_set_id, private_trials,
                                              protocol_info, with_secret)
from unidex_bench.evaluation.protocol import trials as protocol_trials
from unidex_bench.evaluation.results import failure_counts, groups, per_object, write_result
from unidex_bench.evaluation.runner import evaluate, evaluate_in_workers
from unidex_bench.evaluation.submission import prepare_policy
from unidex_bench.objects.specs import SEEN_OBJECTS, get_spec
from unidex_bench.paths import command_line, repository_relative
from unidex_bench.references.sets import reference_set_for_policy
from unidex_bench.runs.identity import END_WHEN_DECIDED, evaluation_identity
from unidex_bench.runs.records import identity_hash, trial_key_secret
from unidex_bench.tasks.versions import task_version_for_policy
from unidex_bench.utils.provenance import cpu_model

DEFAULT_OUT = Path("outputs/leaderboard")  # publishing into leaderboards/ is the explicit `publish` step


def format_table(table) -> str:
    lines = [f"{'object':<24} {'success':>9} {'rate %':>7}  Wilson 95% CI"]
    for _, r in table.iterrows():
        lines.append(f"{r['object_id']:<24} {r['successes']:>4}/{r['trials']:<4} {100 * r['rate']:>7.1f}  "
                     f"[{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]" + (f"  ({r['errors']} failed by error)" if r["errors"] else ""))
    g = groups(table)
    lines.append("macro-average " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in g.items()))
    fails = {k: v for k, v in failure_counts(table).items() if v}
    if fails:
        lines.append("failed trials by mode: " + ", ".join(f"{k} {v}" for k, v in fails.items()))
    return "\n".join(lines)


def run_evaluation(policy_spec: str, objects, seeds: int, trials: int, workers: int, out: Path = DEFAULT_OUT,
                   run: str | None = None,
                   timeout: float = 30.0, quiet: bool = False, device: str = "cpu",
                   temporal_ensemble: bool | None = None, videos: int = 0, references=None,
                   precision: str = "fp32", compile: bool = False, full_episodes: bool = False,
                   executor: str = "local", address: str | None = None, task_version: int | None = None,
                   seed_set: str = "public"):
    """``temporal_ensemble``: switch ACT's temporal ensembling on or off (None: the checkpoint's setting);
    the setting is part of the policy's metadata in the result, and "_no_te" ends the default run name
    when it is off. ``videos``: record the first K trials per object as MP4 under ``out/videos/<run>``.
    ``references``: the reference set (a name or folder); None: the set a specialist was trained on, else
    the default set. ``precision`` ("fp32" or "bf16") and ``compile``: an ACT checkpoint's inference
    path (``BaselinePolicy.configure_inference``); recorded in the policy's metadata, and "_bf16" /
    "_compiled" end the default run name. ``full_episodes``: run every trial's 200 steps instead of ending it
    once its outcome is decided (the same success_once; success_at_end and the failure modes over the
    whole episode, for analyses that need them); recorded in the identity, so the two never pool.
    ``executor``: "local" (``workers`` processes on this machine) or "ray" (the trials sharded as Ray tasks
    on the cluster at ``address``; the same records trial for trial, so a run resumes under either).
    ``task_version``: the task version to evaluate on (None: the one a checkpoint was trained on where its
    training recorded it, else the current one, ``TASK_VERSION``: ``task_version_for_policy``); recorded
    in the identity, so records of two versions never pool. ``seed_set``: "public" (the published
    evaluation seeds) or "private:<secret file>" (``seeds x trials`` trials per object drawn from the
    organizer's secret; the records hold keyed digests instead of seeds, and the identity and the run
    file name the set by a fingerprint of the secret)."""
    objects = list(objects or SEEN_OBJECTS)
    for object_id in objects:
        get_spec(object_id)  # an unknown id fails here, before any worker starts
    if seed_set == "public":
        private_secret = None
    elif seed_set.startswith(f"{PRIVATE}:") and len(seed_set) > len(PRIVATE) + 1:
        private_secret = load_private_secret(seed_set[len(PRIVATE) + 1:])
    else:
        raise ValueError(f"seed set {seed_set!r}: use 'public' or 'private:<secret file>'")
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r}: choose 'cpu' (a fresh CPU scene per trial) or 'cuda' (batched GPU "
                         "simulation); the two are not bit-equal, so the choice is explicit and recorded")
    if executor not in ("local", "ray"):
        raise ValueError(f"executor {executor!r}: choose 'local' (worker processes here) or 'ray' (a Ray cluster)")
    remote = policy_spec.startswith(("ws://", "wss://"))
    if executor == "ray" and (device != "cpu" or remote):
        raise ValueError("--executor ray runs a local policy (built-in, checkpoint or entry point) on the CPU "
                         "inside every Ray task; a remote policy or --device cuda runs with --executor local")
    recorded_spec = repository_relative(policy_spec)  # what the identity and run file name; loading uses the given one
    recipe = dict(spec=policy_spec, timeout=timeout, temporal_ensemble=temporal_ensemble, precision=precision,
                  compile=compile)
    policy = prepare_policy(**recipe)
    te_off = getattr(policy, "temporal_ensemble", None) is False
    references = reference_set_for_policy(policy, references)
    task_version = task_version_for_policy(policy, task_version)  # by default the version it was trained on
    # a local policy runs inside each simulation worker (no per-step round trip, batch 1 whatever the
    # worker count); a remote one stays behind one connection in this process
    in_workers = device == "cpu" and not remote
    identity = evaluation_identity(policy, recorded_spec, objects, references, task_version,
                                   gpu_simulation=device == "cuda", in_workers=in_workers,
                                   seed_set=None if private_secret is None else private_seed_set_id(private_secret),
                                   stop_when_decided=not full_episodes)
    # the identity's hash ends the default name: two checkpoints of one policy name get two runs
    tags = ("_no_te" if te_off else "") + ("" if precision == "fp32" else f"_{precision}") + ("_compiled" if compile else "")
    set_tag = "" if private_secret is None else f"_{PRIVATE}"
    run = run or f"{policy.name}_{seeds}x{trials}{set_tag}{tags}_{identity_hash(identity)[:8]}"
    records_path = Path(out) / "records" / f"{run}.jsonl"
    if private_secret is None:
        all_trials = protocol_trials(objects, seeds, trials)
    else:
        all_trials = private_trials(objects, private_secret, seeds * trials)
    if executor == "ray":
        from unidex_bench.evaluation.distributed import evaluate_on_ray

        records = evaluate_on_ray(recipe, policy, all_trials, records_path, address=address, identity=identity,
                                  references=references, stop_when_decided=not full_episodes, task_version=task_version)
    elif in_workers:
        records = evaluate_in_workers(recipe, policy, all_trials, records_path, workers=workers, identity=identity,
                                      references=references, stop_when_decided=not full_episodes,
                                      task_version=task_version)
    else:
        records = evaluate(policy, all_trials, records_path, workers=workers, device=device, identity=identity,
                           references=references, stop_when_decided=not full_episodes, task_version=task_version)
    wanted = {t.key for t in all_trials}
    records = {k: v for k, v in records.items() if k in wanted}
    table = per_object(records)
    seed_set_name = "public" if private_secret is None else identity["protocol"]["seed_set"]
    config = dict(objects=objects, seeds=seeds, trials_per_seed=trials,
                  protocol=protocol_info(objects, seeds, trials, seed_set_name),
                  task=identity["task"], references=identity["references"], device=_device_name(device),
                  sim_backend="physx_cuda" if device == "cuda" else "physx_cpu", workers=workers,
                  episodes="full" if full_episodes else END_WHEN_DECIDED, executor=_executor_info(executor, address),
                  identity_sha256=identity_hash(identity), command=command_line())
    result = write_result(records, out, run, identity["policy"], config)
    if videos:
        from unidex_bench.evaluation.videos import record_videos

        record_videos(policy, with_secret(all_trials, trial_key_secret(records_path)), Path(out) / "videos" / run,
                      per_object=videos, references=references)
    if not quiet:
        print(f"\n{policy.name} ({seeds} seed(s) x {trials} trials per object)")
        print(format_table(table))
        print(f"result {result}")
    return table


def _executor_info(executor: str, address: str | None) -> dict:
    if executor != "ray":
        return dict(name=executor)
    from unidex_bench.evaluation.distributed import connect

    ray = connect(address)  # connected already, unless every trial was done before this run
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return dict(name="ray", address=address, ray_version=ray.__version__, nodes=len(nodes),
                cpus=sum(n.get("Resources", {}).get("CPU", 0) for n in nodes))


def _device_name(device: str) -> str:
    if device == "cuda":
        import torch

        return f"cuda: {torch.cuda.get_device_name(0)}"
    model = cpu_model()
    return f"cpu: {model}, {os.cpu_count()} cores"
