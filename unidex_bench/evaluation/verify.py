"""``unidex-bench verify``: re-run K randomly chosen trials of a published run from its artifact and say,
trial by trial, whether the outcomes match the run's records.

What a published run needs for this: its run file, records and records identity (what `publish` copies),
its trial-key secret (``<run>.trial_keys``, for stochastic policies; runs of protocol version <= 2 keyed
their policies by the trial seeds) and the policy behind it: a built-in policy, or a checkpoint found by
the sha256 the run recorded in the artifact store (the checkout, git history, or a float16 copy; a
missing artifact is an error that names its recipe where one is published). On the CPU model the run
file names and with the recorded weights, every chosen trial must repeat exactly (success, failure mode,
highest lift); on another model floating-point rounding may flip a marginal grasp, and a float16 copy
flips some trials (measured), so there the re-run is paired with the records on the same trials and may
flip no more of them than the measured rounding rate allows (one-sided binomial, p >= 0.05), and the
report says which comparison it made.
"""

from __future__ import annotations

import json
import random
import tempfile
from pathlib import Path

from unidex_bench.evaluation.protocol import (SEEDS_AS_KEYS, Trial, load_private_secret, private_seed_set_id,
                                              private_trials, with_secret)
from unidex_bench.evaluation.runner import evaluate, evaluate_in_workers
from unidex_bench.runs.identity import END_WHEN_DECIDED, IN_WORKERS
from unidex_bench.evaluation.stats import paired_exact_test, wilson_interval
from unidex_bench.paths import REPO_ROOT
from unidex_bench.runs.records import identity_path, load_records, read_trial_key_secret, trial_key_secret_path
from unidex_bench.utils.provenance import cpu_model

COMPARED = ("success_once", "failure", "max_lift_m")
VERIFY_ALPHA = 0.05
# How often a trial's outcome flips under rounding alone, measured: float16 weights flipped 52 of 1,000
# specialist trials (leaderboards/task_versions/specialists/float16), a batch of 2 against 1 flipped 3 of 30
# generalist trials (leaderboards/hardware_twin/HOW.md). A re-run that flips more than this rate allows
# is not the published run.
ROUNDING_FLIP_RATE = 0.10


class VerificationError(ValueError):
    """A published run cannot be re-run: something it needs is missing or differs."""


def _artifact(spec: str, sha256: str | None) -> tuple[str, bool, str]:
    """(the policy spec to load, whether it holds the very weights the run recorded, where they were found):
    a checkpoint is found by its recorded sha256 in the artifact store (the checkout, git history, or a
    float16 copy); a missing one is an error that names its recipe where one is published."""
    from unidex_bench.evaluation.policy import BUILTIN
    from unidex_bench.utils.artifact_store import locate, recipes

    if spec in BUILTIN or spec.startswith(("ws://", "wss://")) or (":" in spec and not Path(spec).exists()):
        return spec, True, "built-in or remote"  # the organizer points a remote spec at the same server
    found = locate(spec, sha256, REPO_ROOT, restore=True)
    if found is None:
        recipe = recipes().get(sha256) if sha256 else None
        hint = (f"; it is regenerable from {recipe['manifest']} (dataset {recipe['dataset']}, code "
                f"{str(recipe['code_commit'])[:10]})") if recipe else ""
        raise VerificationError(f"the run's policy artifact {spec} is not in this checkout, its git history or a "
                                f"float16 copy: it can be re-checked only once the artifact is restored{hint}")
    return str(found.folder), found.exact, found.how


def _trials(records: dict, chosen: list[str], result: dict, private_secret_file) -> list[Trial]:
    seed_set = result["config"].get("protocol", {}).get("seed_set", "public")
    if seed_set == "public":
        trials = [Trial(records[k]["object_id"], int(records[k]["eval_seed"]), int(records[k]["index"])) for k in chosen]
        for t, k in zip(trials, chosen):
            if records[k].get("seed") != t.seed:
                raise VerificationError(f"record {k} has seed {records[k].get('seed')}, its key says {t.seed}")
        return trials
    if private_secret_file is None:
        raise VerificationError(f"the run was scored on the private seed set {seed_set}: pass its secret "
                                "(--seed-set private:FILE), which only the organizer has")
    secret = load_private_secret(private_secret_file)
    if private_seed_set_id(secret) != seed_set:
        raise VerificationError(f"that secret names the set {private_seed_set_id(secret)}, the run's is {seed_set}")
    objects = sorted({records[k]["object_id"] for k in chosen})
    largest = max(int(records[k]["index"]) for k in chosen) + 1
    by_key = {t.key: t for t in private_trials(objects, secret, largest)}
    return [by_key[k] for k in chosen]


def verify_run(run_file: Path, trials: int = 10, seed: int = 0, workers: int = 2, private_secret_file=None,
               progress: bool = True) -> dict:
    """Re-run ``trials`` trials of the published run ``run_file`` (``<board>/runs/<run>.json``), chosen with
    ``random.Random(seed)``; returns the comparison (``ok``, ``mode``, one row per trial)."""
    from unidex_bench.evaluation.submission import prepare_policy

    run_file = Path(run_file)
    if not run_file.is_file():
        raise FileNotFoundError(f"no run file {run_file}: pass a published <board>/runs/<run>.json")
    result = json.loads(run_file.read_text())
    records_path = run_file.parent.parent / "records" / f"{result['run']}.jsonl"
    records = load_records(records_path)
    if not records:
        raise VerificationError(f"no records at {records_path}: a published run keeps them beside its run file")
    ident_file = identity_path(records_path)
    identity = json.loads(ident_file.read_text()) if ident_file.is_file() else {}
    meta = result["policy"]
    spec, exact_weights, found_at = _artifact(meta.get("spec", meta.get("name")), meta.get("checkpoint_sha256"))
    recipe = dict(spec=spec, temporal_ensemble=meta.get("temporal_ensemble"),
                  precision=meta.get("inference_precision", "fp32"), compile=bool(meta.get("compiled", False)))
    policy = prepare_policy(**recipe)
    recorded, found = meta.get("checkpoint_sha256"), getattr(policy, "checkpoint_sha256", None)
    if recorded and exact_weights and found != recorded:
        raise VerificationError(f"{spec}'s weights have sha256 {str(found)[:12]}..., the run recorded {recorded[:12]}...: "
                                "not the checkpoint that made these records")

    chosen = sorted(random.Random(seed).sample(sorted(records), min(trials, len(records))))
    todo = _trials(records, chosen, result, private_secret_file)
    version = result["config"].get("protocol", {}).get("version", 1)
    key_secret = read_trial_key_secret(records_path)
    if todo[0].secret:
        key_secret = None  # a private set's trials carry theirs
    elif key_secret is None:
        if version > 2:
            raise VerificationError(f"no trial-key secret {trial_key_secret_path(records_path)}: a protocol-{version} "
                                    "run publishes its keys' secret beside its records, or its stochastic policies "
                                    "cannot be re-run")
        todo = with_secret(todo, SEEDS_AS_KEYS)  # protocol <= 2 keyed its policies by the seeds
    config = result["config"]
    kwargs = dict(workers=workers, progress=progress, references=config.get("references", {}).get("id"),
                  stop_when_decided=config.get("episodes", identity.get("episodes")) == END_WHEN_DECIDED,
                  task_version=config.get("task", {}).get("version", 1), key_secret=key_secret)
    with tempfile.TemporaryDirectory(prefix="unidex_verify_") as tmp:
        fresh = Path(tmp) / "records.jsonl"
        if identity.get("execution") == IN_WORKERS:
            now = evaluate_in_workers(recipe, policy, todo, fresh, **kwargs)
        else:
            now = evaluate(policy, todo, fresh, **kwargs)

    same_cpu = cpu_model() == result.get("cpu")
    rows = []
    for k in chosen:
        was, new = records[k], now[k]
        diffs = [f for f in COMPARED if _value(was, f) != _value(new, f)]
        rows.append(dict(trial=k, published=_outcome(was), now=_outcome(new), match=not diffs, differs_in=diffs))
    successes = sum(bool(now[k]["success_once"]) for k in chosen)
    total = sum(bool(r["success_once"]) for r in records.values())
    low, high = wilson_interval(total, len(records))
    rate = successes / len(chosen)
    only_published = sum(bool(records[k]["success_once"]) and not now[k]["success_once"] for k in chosen)
    only_now = sum(bool(now[k]["success_once"]) and not records[k]["success_once"] for k in chosen)
    p_flips = flips_p(only_published + only_now, len(chosen))
    if same_cpu and exact_weights:
        ok, mode = all(r["match"] for r in rows), f"exact: the run's CPU model ({result.get('cpu')})"
    else:
        # The same trials, paired: a few marginal grasps may flip under rounding, more may not. (A K-trial
        # rate against the whole run's interval would fail by sampling noise alone, and a test of "no
        # shift" cannot fail at K = 10.)
        ok = p_flips >= VERIFY_ALPHA
        why = (f"the weights are a {found_at}, not the recorded ones" if not exact_weights else
               f"this CPU ({cpu_model()}) is not the run's ({result.get('cpu')})")
        mode = (f"flips: {why}, so the re-run is paired with the records on the same trials: "
                f"{only_published + only_now} of {len(chosen)} flip ({only_published} succeeded only as published, "
                f"{only_now} only now); that many flips or more at the measured rounding rate "
                f"({ROUNDING_FLIP_RATE:.0%} of trials) has p = {p_flips:.3f} (verified at p >= {VERIFY_ALPHA}); "
                f"exact McNemar p of the split = {paired_exact_test(only_published, only_now):.3f}")
    return dict(run=result["run"], ok=ok, mode=mode, artifact=found_at, trials=rows, rerun_rate=rate,
                published_rate=total / len(records), published_interval=[low, high], seed=seed)


def flips_p(flips: int, trials: int, rate: float = ROUNDING_FLIP_RATE) -> float:
    """P(at least ``flips`` of ``trials`` flip) if each flips at the measured rounding ``rate``: a re-run on
    other arithmetic is verified when this is at least VERIFY_ALPHA (one-sided binomial, scipy)."""
    from scipy.stats import binom

    return float(binom.sf(flips - 1, trials, rate)) if flips > 0 else 1.0


def _value(rec: dict, field: str):
    v = rec.get(field)
    return round(float(v), 9) if isinstance(v, float) else v


def _outcome(rec: dict) -> str:
    return "success" if rec["success_once"] else f"failed ({rec.get('failure')}, lift {rec.get('max_lift_m', 0):.3f} m)"


def format_report(report: dict) -> str:
    lines = [f"verify {report['run']}: {len(report['trials'])} trials re-run (chosen with seed {report['seed']}); "
             f"weights {report['artifact']}; comparison {report['mode']}"]
    for r in report["trials"]:
        mark = "match" if r["match"] else f"DIFFERS in {', '.join(r['differs_in'])}"
        lines.append(f"  {r['trial']:<36} published {r['published']:<34} now {r['now']:<34} {mark}")
    lines.append(f"re-run success {100 * report['rerun_rate']:.1f}%, published {100 * report['published_rate']:.1f}% "
                 f"[{100 * report['published_interval'][0]:.1f}, {100 * report['published_interval'][1]:.1f}]")
    lines.append("verified" if report["ok"] else "NOT VERIFIED")
    return "\n".join(lines)
