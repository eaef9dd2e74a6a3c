"""Commands that score policies: the evaluation protocol, verifying a published run, serving a policy,
choosing a checkpoint on training seeds, and comparing two records trial by trial."""

from __future__ import annotations

import os
from pathlib import Path

from unidex_bench.cli.options import NON_NEGATIVE, POSITIVE, POSITIVE_FLOAT, UserError, executor_options, port, rebuild_board, references_option


def add_commands(sub) -> None:
    from unidex_bench.references.sets import DEFAULT_REFERENCE_SET
    from unidex_bench.tasks.versions import SUPPORTED_TASK_VERSIONS

    ev = sub.add_parser("evaluate", help="the seeded evaluation protocol (5 seeds x 100 trials per object)")
    ev.add_argument("--policy", default="reference_replay",
                    help="reference_replay, random, a checkpoint dir, module:factory or ws://host:port")
    ev.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    ev.add_argument("--seeds", type=POSITIVE, default=5, help="how many of the 5 published evaluation seeds")
    ev.add_argument("--trials", type=POSITIVE, default=100, help="trials per seed")
    ev.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2))
    ev.add_argument("--run", default=None, help="run name (default: the policy name, seeds x trials and the first "
                    "8 hex digits of the evaluation's identity hash)")
    ev.add_argument("--out", type=Path, default=Path("outputs/leaderboard"),
                    help="results folder (records/, runs/, pages); `unidex-bench publish` copies a run into leaderboards/")
    ev.add_argument("--timeout", type=POSITIVE_FLOAT, default=30.0, help="remote policy timeout (s)")
    te = ev.add_mutually_exclusive_group()
    te.add_argument("--temporal-ensemble", dest="temporal_ensemble", action="store_true", default=None,
                    help="ACT checkpoints: temporal ensembling on (the default of ACT checkpoints)")
    te.add_argument("--no-temporal-ensemble", dest="temporal_ensemble", action="store_false",
                    help="ACT checkpoints: execute each predicted chunk open loop instead")
    ev.add_argument("--precision", choices=["fp32", "bf16"], default="fp32",
                    help="ACT checkpoints: the weights' dtype at inference (bf16 uses the CPU's AMX/AVX512-BF16 units)")
    ev.add_argument("--compile", action="store_true", help="ACT checkpoints: torch.compile the dense blocks")
    ev.add_argument("--videos", type=NON_NEGATIVE, default=0, help="record the first K trials per object as MP4")
    executor_options(ev, "the trials: local worker processes, or Ray tasks on a cluster; the records are the same "
                      "trial for trial, so a run resumes under either")
    ev.add_argument("--full-episodes", action="store_true",
                    help="run every trial's 200 steps instead of ending it once its outcome is decided (the same "
                    "success; success_at_end and failure modes over the whole episode)")
    ev.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                    help="cpu: AsyncVectorEnv workers, a fresh scene per trial (the published protocol); cuda: "
                    "batched GPU simulation, recorded as another backend (GPU and CPU PhysX are not bit-equal)")
    references_option(ev, f"the set a specialist checkpoint was trained on, else {DEFAULT_REFERENCE_SET}")
    ev.add_argument("--task-version", type=int, choices=SUPPORTED_TASK_VERSIONS, default=None,
                    help="the task version to evaluate on (default: the one a checkpoint was trained on where its "
                    "training recorded it, else the current one; 4 shapes every joint target to "
                    "the robot's speed limits, 3 does not); recorded, and never pooled across")
    ev.add_argument("--seed-set", default="public", metavar="public|private:FILE",
                    help="public: the published evaluation seeds; private:FILE: --seeds x --trials trials per object "
                    "drawn from the organizer's secret in FILE (never published; the records keep keyed digests)")
    ev.set_defaults(command_handler=_evaluate)
    ve = sub.add_parser("verify", help="re-run K random trials of a published run from its artifact and compare them "
                        "with its records, trial by trial (non-zero exit on a mismatch)")
    ve.add_argument("run_file", type=Path, help="a published run file, <board>/runs/<run>.json")
    ve.add_argument("--trials", type=POSITIVE, default=10, help="how many of its trials to re-run")
    ve.add_argument("--seed", type=int, default=0, help="which trials: random.Random(seed) chooses them")
    ve.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2))
    ve.add_argument("--seed-set", default=None, metavar="private:FILE",
                    help="a run on a private seed set: its secret (only the organizer has it)")
    ve.set_defaults(command_handler=_verify)
    srv = sub.add_parser("serve", help="serve a local policy over a websocket (msgpack arrays)")
    srv.add_argument("--policy", default="reference_replay")
    srv.add_argument("--host", default="127.0.0.1")
    srv.add_argument("--port", type=port, default=8765)
    srv.set_defaults(command_handler=_serve)
    sel = sub.add_parser("select", help="choose a training run's checkpoint on training seeds (never evaluation "
                         "seeds): every snapshot and the last checkpoint, records kept in <run>/selection/")
    sel.add_argument("run", type=Path, help="a training run directory (with snapshots/)")
    sel.add_argument("--objects", nargs="+", required=True, help="object ids to select on")
    sel.add_argument("--trials", type=POSITIVE, default=50, help="selection trials per object (seeds 700000 + i)")
    sel.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2))
    references_option(sel, f"the set each checkpoint was trained on, else {DEFAULT_REFERENCE_SET}")
    sel.add_argument("--task-version", type=int, choices=SUPPORTED_TASK_VERSIONS, default=None,
                     help="the task version to select on (default: the one each checkpoint was trained on, where "
                          "its training recorded it, else the current one)")
    sel.set_defaults(command_handler=_select)
    fall = sub.add_parser("fall-check", help="after `select`: the best earlier snapshot and the last checkpoint "
                          "scored again on fresh training-seed trials (seeds 710000 + i), paired: did training fall "
                          "back by its end? Records kept in <run>/fall_check/")
    fall.add_argument("run", type=Path, help="a training run directory that `select` has scored")
    fall.add_argument("--trials", type=POSITIVE, default=200, help="fresh trials per selected object (default 200)")
    fall.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2))
    fall.add_argument("--tolerance", type=POSITIVE_FLOAT, default=0.05,
                      help="no fall where the last is at most this far below the best (default 0.05, 5 points)")
    references_option(fall, "the set each checkpoint was trained on (it must be the one selection ran on)")
    fall.set_defaults(command_handler=_fall_check)
    cmp_ = sub.add_parser("compare", help="two policies' records on the same trials, trial by trial: successes "
                          "with Wilson intervals, discordant pairs and the exact McNemar p, per object")
    cmp_.add_argument("records", nargs=2, type=Path, help="two records files (.jsonl, with .identity.json beside)")
    cmp_.add_argument("--labels", nargs=2, default=None, help="names for A and B (default: their policy names)")
    cmp_.add_argument("--allow-other-references", action="store_true",
                      help="compare records made on different reference sets (said in the output)")
    cmp_.add_argument("--allow-other-task-versions", action="store_true",
                      help="compare one policy's records under two task versions: the same trial seeds, so the pairs "
                      "measure what the version changed (said in the output)")
    cmp_.add_argument("--json", type=Path, default=None, help="also write the comparison as JSON here")
    cmp_.set_defaults(command_handler=_compare)


def _evaluate(args) -> int:
    from unidex_bench.evaluation.run import run_evaluation

    run_evaluation(args.policy, args.objects, args.seeds, args.trials, args.workers, args.out, args.run,
                   timeout=args.timeout, device=args.device, temporal_ensemble=args.temporal_ensemble,
                   videos=args.videos, references=args.references, precision=args.precision,
                   compile=args.compile, full_episodes=args.full_episodes, executor=args.executor,
                   address=args.address, task_version=args.task_version, seed_set=args.seed_set)
    rebuild_board(args.out)
    return 0


def _verify(args) -> int:
    from unidex_bench.evaluation.verify import VerificationError, format_report, verify_run

    secret = None
    if args.seed_set is not None:
        if not args.seed_set.startswith("private:"):
            raise UserError(f"--seed-set {args.seed_set!r}: verify takes private:FILE (public runs need none)")
        secret = args.seed_set[len("private:"):]
    try:
        report = verify_run(args.run_file, args.trials, args.seed, args.workers, secret)
    except VerificationError as e:
        raise UserError(str(e)) from None
    print(format_report(report))
    return 0 if report["ok"] else 1


def _serve(args) -> int:
    from unidex_bench.evaluation.remote import serve
    from unidex_bench.evaluation.submission import load_policy

    policy = load_policy(args.policy)
    print(f"serving {policy.name} on ws://{args.host}:{args.port}")
    serve(policy, args.host, args.port)
    return 0


def _select(args) -> int:
    from unidex_bench.evaluation.select import select_checkpoint
    from unidex_bench.objects.specs import get_spec

    for object_id in args.objects:
        get_spec(object_id)
    summary = select_checkpoint(args.run, args.objects, args.trials, args.workers, references=args.references,
                                task_version=args.task_version)

    def by_reference(row) -> str:  # "by reference 0: 12/12, 1: 10/10, ..." per object, where records say
        parts = [f"{o if len(args.objects) > 1 else ''} " + ", ".join(f"{i}: {k}/{n}" for i, (k, n) in refs.items())
                 for o, refs in row.get("per_reference", {}).items()]
        return f"   by reference{'; '.join(parts)}" if parts else ""

    for row in summary["checkpoints"]:
        mark = " <- chosen" if row["checkpoint"] == summary["chosen"] else ""
        print(f"{row['checkpoint']:<16} {row['successes']:>4}/{row['trials']:<4} {100 * row['rate']:5.1f}%  "
              f"[{100 * row['ci_low']:.1f}, {100 * row['ci_high']:.1f}]{mark}{by_reference(row)}")
    if summary["reference_replay"]:
        row = summary["reference_replay"]
        print(f"{'reference replay':<16} {row['successes']:>4}/{row['trials']:<4} {100 * row['rate']:5.1f}%  "
              f"[{100 * row['ci_low']:.1f}, {100 * row['ci_high']:.1f}] (the same trials, zero residual)"
              f"{by_reference(row)}")
    if summary.get("selected"):
        print(f"chosen temporal ensembling: {'on' if summary['temporal_ensemble'] else 'off'}; deploy {summary['selected']}")
    print(f"selection {args.run / 'selection' / 'selection.json'}")
    return 0


def _fall_check(args) -> int:
    from unidex_bench.evaluation.fall_check import fall_check

    result = fall_check(args.run, args.trials, args.workers, references=args.references, tolerance=args.tolerance)
    seeds = result["seeds"]
    print(f"fresh trials: seeds {seeds[0]}-{seeds[1]}; best earlier snapshot {result['best']['checkpoint']} "
          f"({result['best']['selection_successes']}/{result['best']['selection_trials']} in selection), last "
          f"{result['last']['checkpoint']} ({result['last']['selection_successes']}/{result['last']['selection_trials']})")
    for name, v in [*result["per_object"].items(), ("pooled", result["pooled"])]:
        print(f"{name:<22} last {v['last']:>4}/{v['trials']:<4} best {v['best']:>4}/{v['trials']:<4} "
              f"last - best {100 * v['difference']:+.1f} points [{100 * v['interval'][0]:+.1f}, {100 * v['interval'][1]:+.1f}] "
              f"p = {v['p_value']:.3g}  {'no fall' if v['within_tolerance'] else 'FELL'} "
              f"(tolerance {100 * result['tolerance']:g} points)")
    print(f"fall check {args.run / 'fall_check' / 'fall_check.json'}")
    return 0


def _compare(args) -> int:
    import json

    from unidex_bench.evaluation.compare import compare_records, format_comparison
    from unidex_bench.paths import atomic_write_text

    result = compare_records(*args.records, allow_other_references=args.allow_other_references,
                             allow_other_task_versions=args.allow_other_task_versions)
    print(format_comparison(result, tuple(args.labels or (result["policy_a"], result["policy_b"]))))
    if args.json:
        atomic_write_text(args.json, json.dumps(result, indent=1))
    return 0
