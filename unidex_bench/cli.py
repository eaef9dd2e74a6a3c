"""``unidex-bench`` command line.

User mistakes (an unknown object, a missing file, an unreachable server) end in one
``unidex-bench: error: ...`` line and exit status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path


def _number(kind, low, what: str):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if value < low or (kind is float and value != value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return value

    return parse


POSITIVE = _number(int, 1, "a positive integer")
NON_NEGATIVE = _number(int, 0, "an integer >= 0")
POSITIVE_FLOAT = _number(float, 1e-12, "a positive number")


def _float_list(text: str, what: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, comma-separated, got {text!r}") from None
    if any(not v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"must be {what}, none negative, got {text!r}")
    return values


def _weights(text: str) -> list[float]:
    values = _float_list(text, "weights")
    if not sum(values) > 0:
        raise argparse.ArgumentTypeError(f"needs at least one positive weight, got {text!r}")
    return values


def _three_floats(text: str) -> list[float]:
    values = _float_list(text, "three numbers (wrist position m, wrist rotation deg, fingertips m)")
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"takes three numbers (wrist position m, wrist rotation deg, fingertips m), "
                                         f"got {text!r}")
    return values


def _port(text: str) -> int:
    port = POSITIVE(text)
    if port > 65535:
        raise argparse.ArgumentTypeError(f"must be a port number (1-65535), got {port}")
    return port


class UserError(Exception):
    """A mistake in what the user asked for; the command line prints it as one line."""


# Errors that mean "the input was wrong", not "the program is broken": printed as one line, exit 2.
USER_ERRORS = (UserError, ValueError, FileNotFoundError, NotADirectoryError, PermissionError, ConnectionError,
               TimeoutError)


def replay_trajectory(tool_args: list[str]) -> int:
    """ManiSkill's trajectory replay tool (``mani_skill.trajectory.replay_trajectory``, same arguments) with
    the tasks registered first, e.g. to convert recorded episodes to another observation mode:
    ``unidex-bench replay-trajectory --traj-path shard_000.h5 --use-env-states -o visuotactile --save-traj``."""
    import tyro

    from mani_skill.trajectory import replay_trajectory as tool

    from unidex_bench.registration import load

    load()
    tool.main(tyro.cli(tool.Args, args=tool_args, prog="unidex-bench replay-trajectory"))
    return 0


def _executor_options(parser, what: str) -> None:
    parser.add_argument("--executor", choices=["local", "ray"], default="local",
                        help=f"who runs {what} (ray: pip install 'unidex-bench[ray]')")
    parser.add_argument("--address", default=None, help="--executor ray: the cluster's address ('auto': the one "
                        "running on this machine; default: a new local cluster)")


def _references_option(parser, default_help: str) -> None:
    from unidex_bench.references.sets import describe_reference_sets

    parser.add_argument("--references", default=None, metavar="NAME|FOLDER",
                        help=f"the reference set: {describe_reference_sets()}, or a folder of references "
                        f"(.npz + .json, e.g. from `references dexycb`); default: {default_help}")


def main(argv=None) -> int:
    from unidex_bench.references.sets import DEFAULT_REFERENCE_SET
    from unidex_bench.tasks.versions import SUPPORTED_TASK_VERSIONS

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["replay-trajectory"]:  # its arguments are ManiSkill's tool's own
        return replay_trajectory(argv[1:])
    parser = argparse.ArgumentParser(prog="unidex-bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help="show Python tracebacks for errors")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="the main job on the embedded defaults: robot script, references, "
                          "reference replay and random on the seeded protocol, leaderboard page")
    demo.add_argument("--out", type=Path, default=Path("outputs/demo"), help="where the picture goes")
    demo.add_argument("--seed", type=NON_NEGATIVE, default=None,
                      help="the grasp episode's seed (default: one the reference fails and the specialist lifts)")
    demo.add_argument("--no-render", action="store_true", help="skip the picture (no Vulkan device needed)")
    demo.add_argument("--seeds", type=POSITIVE, default=1, help="evaluation seeds (the full protocol: 5)")
    demo.add_argument("--trials", type=POSITIVE, default=10, help="trials per seed (the full protocol: 100)")
    demo.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    demo.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2))
    assets = sub.add_parser("assets", help="object assets (procedural YCB proxies)")
    assets.add_argument("action", choices=["build"], help="build every object's proxy and CoACD hulls")
    assets.add_argument("--into", type=Path, default=None,
                        help="folder to write (default: the repository's assets/objects, which is shipped)")
    refs = sub.add_parser("references", help="HOI references")
    refs_sub = refs.add_subparsers(dest="action", required=True)
    build = refs_sub.add_parser("build", help="write a generated reference set's references (npz + json)")
    build.add_argument("--set", dest="reference_set", default=DEFAULT_REFERENCE_SET,
                       help=f"which generated set (default {DEFAULT_REFERENCE_SET})")
    build.add_argument("--out", type=Path, default=None, help="folder (default: the cache's references/<set>)")
    build.add_argument("--objects", nargs="*", default=None, help="object ids (default: all)")
    build.add_argument("--seed", type=NON_NEGATIVE, default=0)
    build.add_argument("--regenerate", action="store_true",
                       help="run the generator even where the set's seed-0 references ship in assets/references "
                       "(which is how the shipped copy is rewritten); otherwise the shipped files are copied")
    dex = refs_sub.add_parser("dexycb", help="read a DexYCB root into references (npz + json)")
    dex.add_argument("root", type=Path)
    dex.add_argument("--out", type=Path, required=True)
    dex.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    grid = refs_sub.add_parser("grid", help="a picture grid of a reference set: every reference at its grasp")
    grid.add_argument("--out", type=Path, required=True, help="the PNG to write")
    grid.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    grid.add_argument("--seed", type=NON_NEGATIVE, default=0)
    _references_option(grid, DEFAULT_REFERENCE_SET)
    rep = refs_sub.add_parser("replay", help="evaluate reference replay (zero residual)")
    rep.add_argument("--trials", type=POSITIVE, default=100, help="seeded trials per object")
    rep.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    rep.add_argument("--workers", type=POSITIVE, default=max(1, (os.cpu_count() or 2)))
    rep.add_argument("--out", type=Path, default=Path("outputs/leaderboard"))
    _references_option(rep, DEFAULT_REFERENCE_SET)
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
    _executor_options(ev, "the trials: local worker processes, or Ray tasks on a cluster; the records are the same "
                      "trial for trial, so a run resumes under either")
    ev.add_argument("--full-episodes", action="store_true",
                    help="run every trial's 200 steps instead of ending it once its outcome is decided (the same "
                    "success; success_at_end and failure modes over the whole episode)")
    ev.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                    help="cpu: AsyncVectorEnv workers, a fresh scene per trial (the published protocol); cuda: "
                    "batched GPU simulation, recorded as another backend (GPU and CPU PhysX are not bit-equal)")
    _references_option(ev, f"the set a specialist checkpoint was trained on, else {DEFAULT_REFERENCE_SET}")
    ev.add_argument("--task-version", type=int, choices=SUPPORTED_TASK_VERSIONS, default=None,
                    help="the task version to evaluate on (default: the current one; 4 shapes every joint target to "
                    "the robot's speed limits, 3 does not); recorded, and never pooled across")
    ev.add_argument("--seed-set", default="public", metavar="public|private:FILE",
                    help="public: the published evaluation seeds; private:FILE: --seeds x --trials trials per object "
                    "drawn from the organizer's secret in FILE (never published; the records keep keyed digests)")
    ar = sub.add_parser("artifacts", help="which published rows can be re-run from the repository: "
                        "leaderboards/ARTIFACTS.md")
    ar.add_argument("--out", type=Path, default=None, help="where to write it (default: leaderboards/ARTIFACTS.md)")
    ar.add_argument("--check", action="store_true", help="exit 1 if the checkout holds more checkpoints than the size budget")
    ar.add_argument("--restore", nargs="+", metavar="SHA256|all", default=None,
                    help="restore weights pruned from the checkout (by sha256 or its first 12 digits, or all) from git "
                    "history into outputs/artifacts/<sha256[:16]>/")
    ve = sub.add_parser("verify", help="re-run K random trials of a published run from its artifact and compare them "
                        "with its records, trial by trial (non-zero exit on a mismatch)")
    ve.add_argument("run_file", type=Path, help="a published run file, <board>/runs/<run>.json")
    ve.add_argument("--trials", type=POSITIVE, default=10, help="how many of its trials to re-run")
    ve.add_argument("--seed", type=int, default=0, help="which trials: random.Random(seed) chooses them")
    ve.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2))
    ve.add_argument("--seed-set", default=None, metavar="private:FILE",
                    help="a run on a private seed set: its secret (only the organizer has it)")
    srv = sub.add_parser("serve", help="serve a local policy over a websocket (msgpack arrays)")
    srv.add_argument("--policy", default="reference_replay")
    srv.add_argument("--host", default="127.0.0.1")
    srv.add_argument("--port", type=_port, default=8765)
    for name, help_ in (("train-specialist", "PPO residual specialist for one object (TorchRL)"),
                        ("train-multitask", "the multi-task RL baseline: one PPO policy over several objects")):
        tr = sub.add_parser(name, help=help_)
        if name == "train-specialist":
            tr.add_argument("--object", nargs="+", required=True, help="object id, e.g. 005_tomato_soup_can; several "
                            "make a sweep, one specialist each (specialist_<object> under --out)")
            _executor_options(tr, "a sweep's specialists: one after another here, or one Ray job each (of --num-envs "
                              "CPUs) on a cluster; each run resumes under either")
        else:
            tr.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
        tr.add_argument("--out", type=Path, default=None, help="run directory (default outputs/specialists/<name>); "
                        "an existing one is resumed")
        tr.add_argument("--gpu", action="store_true", help="ManiSkill physx_cuda with --num-envs sub-scenes "
                        "(the paper's scale: 8192)")
        tr.add_argument("--num-envs", type=POSITIVE, default=None, help="CPU workers or GPU sub-scenes")
        tr.add_argument("--updates", type=POSITIVE, default=None, help="policy updates (paper: 1000; multi-task 10000)")
        tr.add_argument("--time-budget-min", type=POSITIVE_FLOAT, default=None, help="stop and save after this many minutes of this run (the same command resumes)")
        tr.add_argument("--rollout-steps", type=POSITIVE, default=None, help="control steps per env per update")
        tr.add_argument("--lr", type=POSITIVE_FLOAT, default=None, help="the actor's learning rate")
        tr.add_argument("--critic-lr", type=POSITIVE_FLOAT, default=None, help="the critic's learning rate")
        tr.add_argument("--anneal-lr", action="store_true",
                        help="the actor's learning rate falls linearly to 0 at --updates")
        tr.add_argument("--snapshot-every", type=POSITIVE, default=None,
                        help="updates between kept copies of the actor, for model selection (default 50)")
        tr.add_argument("--seed", type=NON_NEGATIVE, default=0)
        tr.add_argument("--no-domain-randomization", action="store_true", help="nominal mass, friction and scale")
        tr.add_argument("--no-reference-augmentation", action="store_true",
                        help="references exactly at the placement (no random shift and yaw)")
        tr.add_argument("--reference-weights", type=_weights, default=None, metavar="W0,W1,...",
                        help="one object's references drawn in proportion to these weights in training (one per "
                        "reference of the set; default uniform, as evaluations draw). Set them on training seeds only")
        tr.add_argument("--exploration-std-no-contact", type=POSITIVE_FLOAT, default=None, metavar="STD",
                        help="the exploration std where no fingertip touches (default: the one std everywhere, 0.05)")
        tr.add_argument("--residual-start-sd", type=_three_floats, default=None, metavar="POS_M,ROT_DEG,TIP_M",
                        help="half the training episodes start from a random accumulated residual of these standard "
                        "deviations, e.g. 0.02,5,0.005 (exploration of offsets; default: all start at zero)")
        tr.add_argument("--critic-warmup-updates", type=NON_NEGATIVE, default=None, metavar="N",
                        help="updates that fit only the critic before the actor moves (default 10)")
        tr.add_argument("--init-actor-from", type=Path, default=None, metavar="CHECKPOINT",
                        help="fine-tune: start the actor from this specialist checkpoint folder (its mean network "
                        "and normalizer; this run's exploration stds and a fresh critic)")
        _references_option(tr, DEFAULT_REFERENCE_SET)
        tr.add_argument("--task-version", type=int, choices=SUPPORTED_TASK_VERSIONS, default=None,
                        help="the task version to train on (default: the current one); recorded in the checkpoint")
    cur = sub.add_parser("curves", help="Fig. 7-style learning curves of several training runs in one plot")
    cur.add_argument("runs", nargs="+", type=Path, help="run directories (each with progress.csv)")
    cur.add_argument("--out", type=Path, default=Path("outputs/specialists/learning_curves.png"))
    cur.add_argument("--line", type=float, default=None, help="a dashed reference line, in % (paper: 68.3)")
    col = sub.add_parser("collect", help="verified demonstrations from specialist rollouts (ManiSkill .h5 + .json)")
    col.add_argument("--policy", nargs="+", required=True, metavar="OBJECT=POLICY",
                     help="per object its specialist: 021_bleach_cleanser=outputs/specialists/specialist_021_bleach_cleanser "
                     "(a checkpoint dir, module:factory, ws://..., or reference_replay)")
    col.add_argument("--per-object", type=POSITIVE, default=1000, help="kept trajectories per object (paper: 1000)")
    col.add_argument("--verification-rollouts", type=POSITIVE, default=5)
    col.add_argument("--out", type=Path, default=Path("outputs/dataset"), help="dataset folder (resumed if present)")
    col.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2), help="objects collected in parallel")
    _executor_options(col, "the objects: --workers local processes, or one Ray job each on a cluster; each object's "
                      "collection resumes under either")
    _references_option(col, f"the set each specialist was trained on, else {DEFAULT_REFERENCE_SET}")
    col.add_argument("--task-version", type=int, choices=SUPPORTED_TASK_VERSIONS, default=None,
                     help="the task version to roll out on (default: the current one); a dataset holds one")
    tb = sub.add_parser("train-baseline", help="train a generalist of the baseline zoo on collected demonstrations")
    which = tb.add_mutually_exclusive_group(required=True)
    which.add_argument("--baseline", help="a zoo name: act_pcd_contact, act_pcd_only, act_onehot_only, act_token_only, "
                       "act_state, act_state_contact, diffusion_policy, bc_transformer")
    which.add_argument("--config", type=Path, help="a configuration file (see baselines/configs/)")
    tb.add_argument("--scale", choices=["cpu", "paper"], default="cpu", help="with --baseline: which configuration")
    tb.add_argument("--data", type=Path, required=True, help="a dataset folder written by `unidex-bench collect`")
    tb.add_argument("--out", type=Path, default=None, help="run directory (default outputs/baselines/<name>_<scale>); "
                    "an existing one is resumed")
    tb.add_argument("--steps", type=POSITIVE, default=None, help="override the configuration's gradient steps")
    tb.add_argument("--time-budget-min", type=POSITIVE_FLOAT, default=None, help="stop and save after this many minutes "
                    "of this run (the same command resumes)")
    tb.add_argument("--stop-at", type=POSITIVE, default=None, help="stop and save at this step without changing the "
                    "schedule (the run stays resumable to the configured steps)")
    tb.add_argument("--workers", type=NON_NEGATIVE, default=None, help="DataLoader worker processes")
    tb.add_argument("--seed", type=NON_NEGATIVE, default=None, help="training seed (initialization, batch order, "
                    "noise; the validation split is fixed by the trajectories); a seed other than the "
                    "configuration's trains into <name>_<scale>_seed<N> by default")
    tb.add_argument("--logger", default="csv", choices=["csv", "tensorboard", "wandb"], help="TorchRL logger")
    lb = sub.add_parser("leaderboard", help="rebuild leaderboards/README.md and index.html")
    lb.add_argument("--out", type=Path, default=Path("leaderboards"))
    sel = sub.add_parser("select", help="choose a training run's checkpoint on training seeds (never evaluation "
                         "seeds): every snapshot and the last checkpoint, records kept in <run>/selection/")
    sel.add_argument("run", type=Path, help="a training run directory (with snapshots/)")
    sel.add_argument("--objects", nargs="+", required=True, help="object ids to select on")
    sel.add_argument("--trials", type=POSITIVE, default=50, help="selection trials per object (seeds 700000 + i)")
    sel.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2))
    _references_option(sel, f"the set each checkpoint was trained on, else {DEFAULT_REFERENCE_SET}")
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
    sub.add_parser("replay-trajectory", help="ManiSkill's replay_trajectory tool with the tasks registered (convert "
                   "recorded episodes to other observation modes); its own arguments, see `replay-trajectory --help`")
    pub = sub.add_parser("publish", help="copy an evaluated run (records, identity, run file) into a published "
                         "leaderboard and rebuild its pages; only runs made from a clean commit")
    pub.add_argument("run", help="the run name (a file runs/<run>.json under --from)")
    pub.add_argument("--from", dest="source", type=Path, default=Path("outputs/leaderboard"))
    pub.add_argument("--to", type=Path, default=Path("leaderboards"))
    rep = sub.add_parser("reproduce", help="Table 4.1 end to end: references, specialists, demonstrations, the zoo, "
                         "multi-task RL, evaluation, tables, publish; resumable stages (--dry-run: the plan and its cost)")
    rep.add_argument("--scale", choices=["cpu", "paper"], default="cpu",
                     help="cpu: sized for about 20 h on 2 cores; paper: the paper's sizes (a GPU machine)")
    rep.add_argument("--stages", nargs="+", default=None, metavar="STAGE",
                     help="run only these (in pipeline order): references specialists demonstrations baselines "
                     "multitask evaluation tables publish (default: all)")
    rep.add_argument("--jobs", nargs="+", default=None, metavar="NAME",
                     help="run only these jobs (names as --dry-run lists them, e.g. act_state) from the first stage "
                     "holding one of them on; the stages before it run as usual (default: every job)")
    rep.add_argument("--out", type=Path, default=None, help="working folder (default outputs/reproduction/<scale>)")
    rep.add_argument("--archive", type=Path, default=None,
                     help="where finished jobs' portable files go and are restored from on another machine (commit it)")
    rep.add_argument("--publish-to", type=Path, default=Path("leaderboards/reproduction"),
                     help="the publish stage copies the results into <this>/<scale>")
    rep.add_argument("--dry-run", action="store_true", help="print every stage, its configuration and projected cost")
    rep.add_argument("--rates", type=Path, default=None,
                     help="project costs from rates measured on this machine (JSON from benchmarks/measure_rates.py) "
                     "instead of the shipped 2-core CPU rates")
    _hardware_parser(sub)
    args = parser.parse_args(argv)
    try:
        return _dispatch(args)
    except USER_ERRORS as e:
        if args.debug:
            raise
        print(f"unidex-bench: error: {e}", file=sys.stderr)
        return 2


def _dispatch(args) -> int:
    if args.command == "demo":
        from unidex_bench.demo import run_main_job

        run_main_job(args.out, seeds=args.seeds, trials=args.trials, objects=args.objects, workers=args.workers,
                     render=not args.no_render, grasp_seed=args.seed)
    elif args.command == "assets":
        from tqdm import tqdm

        from unidex_bench.objects.library import SHIPPED_DIR, object_asset
        from unidex_bench.objects.specs import OBJECTS

        into = args.into or SHIPPED_DIR
        for object_id in tqdm(list(OBJECTS), desc="object assets"):
            object_asset(object_id, build_into=into)
        print(f"assets in {into}")
    elif args.command == "references":
        _references(args)
    elif args.command == "evaluate":
        from unidex_bench.evaluation.run import run_evaluation

        run_evaluation(args.policy, args.objects, args.seeds, args.trials, args.workers, args.out, args.run,
                       timeout=args.timeout, device=args.device, temporal_ensemble=args.temporal_ensemble,
                       videos=args.videos, references=args.references, precision=args.precision,
                       compile=args.compile, full_episodes=args.full_episodes, executor=args.executor,
                       address=args.address, task_version=args.task_version, seed_set=args.seed_set)
        _rebuild_board(args.out)
    elif args.command == "artifacts":
        from unidex_bench.leaderboards.artifacts import budget_report, write_inventory
        from unidex_bench.paths import REPO_ROOT
        from unidex_bench.utils.artifact_store import RESTORED, history_entries, restore_from_history

        if args.restore:
            entries = history_entries()
            wanted = list(entries) if args.restore == ["all"] else []
            for prefix in ([] if args.restore == ["all"] else args.restore):
                matches = [s for s in entries if s.startswith(prefix)]
                if len(matches) > 1:
                    raise SystemExit(f"{prefix} names {len(matches)} pruned weights ({', '.join(s[:12] for s in matches)}): "
                                     "give more digits")
                wanted.append(matches[0] if matches else prefix)
            for sha in wanted:
                if sha not in entries:
                    raise SystemExit(f"no pruned weights with sha256 {sha} in the history file; known: "
                                     + ", ".join(s[:12] for s in entries))
                print(f"{entries[sha]['path']} -> {restore_from_history(entries[sha], REPO_ROOT / RESTORED / sha[:16])}")
            return 0
        if args.check:
            report = budget_report()
            print(f"checkpoints in the checkout: {report['mb']:.1f} MB of a {report['budget_mb']:.0f} MB budget")
            if not report["ok"]:
                for path, mb in sorted(report["files"].items(), key=lambda kv: -kv[1]):
                    print(f"  {mb:8.2f} MB  {path}")
                print("over the budget: prune weights to git history (unidex_bench.utils.artifact_store.prune) or "
                      "keep a float16 copy where it is measured to hold the row's interval")
                return 1
            return 0
        print(f"wrote {write_inventory(args.out) if args.out else write_inventory()}")
    elif args.command == "verify":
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
    elif args.command == "serve":
        from unidex_bench.evaluation.remote import serve
        from unidex_bench.evaluation.submission import load_policy

        policy = load_policy(args.policy)
        print(f"serving {policy.name} on ws://{args.host}:{args.port}")
        serve(policy, args.host, args.port)
    elif args.command in ("train-specialist", "train-multitask"):
        _train(args)
    elif args.command == "curves":
        from unidex_bench.specialists.curves import plot_learning_curve

        missing = [str(r) for r in args.runs if not (r / "progress.csv").is_file()]
        if missing:
            raise UserError(f"no progress.csv in {', '.join(missing)}: pass training run directories")
        args.out.parent.mkdir(parents=True, exist_ok=True)
        png = plot_learning_curve({r.name: r / "progress.csv" for r in args.runs}, args.out, reference_line=args.line)
        print(f"wrote {png}")
    elif args.command == "collect":
        _collect(args)
    elif args.command == "train-baseline":
        _train_baseline(args)
    elif args.command == "leaderboard":
        from unidex_bench.leaderboards.board import rebuild

        readme, page = rebuild(args.out)
        print(f"wrote {readme} and {page}")
    elif args.command == "select":
        from unidex_bench.evaluation.select import select_checkpoint
        from unidex_bench.objects.specs import get_spec

        for object_id in args.objects:
            get_spec(object_id)
        summary = select_checkpoint(args.run, args.objects, args.trials, args.workers, references=args.references)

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
    elif args.command == "compare":
        import json

        from unidex_bench.evaluation.compare import compare_records, format_comparison
        from unidex_bench.paths import atomic_write_text

        result = compare_records(*args.records, allow_other_references=args.allow_other_references,
                                 allow_other_task_versions=args.allow_other_task_versions)
        print(format_comparison(result, tuple(args.labels or (result["policy_a"], result["policy_b"]))))
        if args.json:
            atomic_write_text(args.json, json.dumps(result, indent=1))
    elif args.command == "publish":
        from unidex_bench.leaderboards.board import publish

        readme, _ = publish(args.source, args.run, args.to)
        print(f"published {args.run} into {args.to} ({readme})")
    elif args.command == "hardware":
        return _hardware(args)
    elif args.command == "reproduce":
        from unidex_bench.reproduction.pipeline import STAGES, Pipeline, format_plan
        from unidex_bench.reproduction.scales import get_scale, load_rates

        stages = args.stages or list(STAGES)
        unknown = [s for s in stages if s not in STAGES]
        if unknown:
            raise UserError(f"--stages {' '.join(unknown)}: unknown; the stages, in order: {' '.join(STAGES)}")
        rates = {}
        if args.rates:
            try:
                rates = dict(rates=load_rates(args.rates), rates_source=f"the rates measured in `{args.rates}`")
            except ValueError as e:
                raise UserError(str(e)) from None
        pipe = Pipeline(get_scale(args.scale), args.out or Path("outputs/reproduction") / args.scale,
                        archive=args.archive, publish_to=args.publish_to, **rates)
        if args.dry_run:  # writes nothing (jobs an --archive would restore show as to run)
            print(format_plan(pipe, pipe.plan(stages)))
        else:
            import signal

            def stop(*_):  # `kill` stops it as Ctrl-C does: the job in progress records the time it spent
                signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second `kill` ends it at once
                raise KeyboardInterrupt("SIGTERM")

            signal.signal(signal.SIGTERM, stop)
            pipe.run(stages, only=args.jobs)
            print(f"reproduction {args.scale}: {pipe.out} (plan.md, costs.md, tables/)")
    return 0


def _hardware_parser(sub) -> None:
    from unidex_bench.real.table1 import TABLE1_SEEN, TABLE1_UNSEEN, TRIALS_PER_OBJECT

    hw = sub.add_parser("hardware", help="the real robot: tactile calibration, device check, the Table 1 trial "
                        "protocol and its table, on a rig file or on the digital twin (--twin)")
    hws = hw.add_subparsers(dest="hardware_command", required=True)

    def robot(p):
        g = p.add_mutually_exclusive_group(required=True)
        g.add_argument("--rig", type=Path, help="the rig file (JSON: drivers and calibration files)")
        g.add_argument("--twin", action="store_true", help="the digital twin (a simulated rig)")

    cal = hws.add_parser("calibrate", help="per-sensor tactile thresholds: 1.0 N for 10 s, mean raw output")
    robot(cal)
    cal.add_argument("--out", type=Path, default=Path("outputs/hardware/tactile_calibration.json"))
    cal.add_argument("--seconds", type=POSITIVE_FLOAT, default=10.0, help="loaded seconds per sensor (paper: 10)")
    chk = hws.add_parser("check", help="connect every device, read them at 20 Hz and report rates, ages, bits")
    robot(chk)
    chk.add_argument("--tactile-calibration", type=Path, default=None)
    chk.add_argument("--seconds", type=POSITIVE_FLOAT, default=2.0)
    tri = hws.add_parser("trial", help="the hardware trial protocol: shared seeded placements, blind randomized "
                         "policy order, operator judgement, resumable records")
    robot(tri)
    tri.add_argument("--policy", action="append", required=True, metavar="LABEL=SPEC",
                     help="a policy to compare (twice for Table 1), e.g. pcd_contact=assets/checkpoints/act_pcd_contact_cpu")
    tri.add_argument("--objects", nargs="+", default=TABLE1_SEEN + TABLE1_UNSEEN,
                     help="default: Table 1's six seen and five unseen objects")
    tri.add_argument("--trials", type=POSITIVE, default=TRIALS_PER_OBJECT, help="placements per object (paper: 10)")
    tri.add_argument("--schedule-seed", type=NON_NEGATIVE, default=0)
    tri.add_argument("--out", type=Path, default=Path("outputs/hardware/session"))
    tri.add_argument("--tactile-calibration", type=Path, default=None,
                     help="from `hardware calibrate` (the twin calibrates itself when omitted)")
    tri.add_argument("--max-steps", type=POSITIVE, default=200, help="ticks per run at 20 Hz (200: 10 s)")
    tri.add_argument("--twin-realistic-sensors", action="store_true",
                     help="twin only: L515-like depth noise and latency, noisy tactile counts")
    tri.add_argument("--twin-simulation-bounds", action="store_true",
                     help="twin only: safety checks that do not bind (no limit margins, step or velocity caps), so "
                          "the twin moves as the simulator does; never for a robot")
    tab = hws.add_parser("table", help="Table 1 from a session's records: k/n per object, seen/unseen/overall, "
                         "Wilson intervals, paired test")
    tab.add_argument("session", type=Path)
    tab.add_argument("--out", type=Path, default=None, help="file stem (default SESSION/table_1)")
    con = hws.add_parser("consistency", help="one policy through the twin's hardware path and through the "
                         "simulation evaluator on the same placements, compared placement by placement")
    con.add_argument("--policy", required=True)
    con.add_argument("--objects", nargs="+", default=["005_tomato_soup_can", "004_sugar_box", "025_mug"])
    con.add_argument("--per-object", type=POSITIVE, default=10)
    con.add_argument("--settings", nargs="+", default=["ideal", "sensors", "hardware_safety", "batch1", "jitter"],
                     choices=["ideal", "sensors", "hardware_safety", "batch1", "jitter"],
                     help="twin settings (ideal, sensors, hardware_safety) and the simulator's own controls "
                          "(batch1: one worker; jitter: camera points moved by 0.1 um)")
    con.add_argument("--out", type=Path, default=Path("outputs/hardware/consistency"))
    con.add_argument("--workers", type=POSITIVE, default=2)


def _hardware(args) -> int:
    from unidex_bench.real import commands

    c = args.hardware_command
    if c == "calibrate":
        commands.cmd_calibrate(args.rig, args.twin, args.out, args.seconds)
    elif c == "check":
        return commands.cmd_check(args.rig, args.twin, args.tactile_calibration, args.seconds)
    elif c == "trial":
        commands.cmd_trial(args.rig, args.twin, args.policy, args.objects, args.trials, args.schedule_seed, args.out,
                           args.tactile_calibration, args.max_steps, args.twin_realistic_sensors,
                           args.twin_simulation_bounds)
        commands.cmd_table(args.out, None)
    elif c == "table":
        commands.cmd_table(args.session, args.out)
    elif c == "consistency":
        commands.cmd_consistency(args.policy, args.objects, args.per_object, args.out, args.settings, args.workers)
    return 0


def _train(args) -> None:
    from unidex_bench.objects.specs import SEEN_OBJECTS

    if args.command == "train-specialist" and len(args.object) > 1:
        return _sweep(args)
    objects = args.object if args.command == "train-specialist" else (args.objects or SEEN_OBJECTS)
    cfg = _specialist_config(args, objects)
    name = f"specialist_{objects[0]}" if args.command == "train-specialist" else "multitask_rl"
    out = args.out or Path("outputs/specialists") / name
    _run_training([(cfg, out, name)], args)
    print(f"checkpoint {out} (evaluate with: unidex-bench evaluate --policy {out} --objects {' '.join(objects)})")


def _sweep(args) -> None:
    """One specialist per object of ``--object``, each in specialist_<object> under --out (default
    outputs/specialists), each resumable: here one after another, or as one Ray job each."""
    from unidex_bench.objects.specs import get_spec

    for object_id in args.object:
        get_spec(object_id)  # an unknown id fails before any job starts
    root = args.out or Path("outputs/specialists")
    jobs = [(_specialist_config(args, [o]), root / f"specialist_{o}", f"specialist_{o}") for o in args.object]
    _run_training(jobs, args)
    for _, out, _ in jobs:
        print(f"checkpoint {out}")


def _run_training(jobs: list[tuple], args) -> None:
    """Train each (config, run directory, name) here one after another, or with ``--executor ray`` as one
    Ray job each, asking for a GPU at the physx_cuda scale, else for the run's CPU workers."""
    from unidex_bench.specialists.ppo import train

    if getattr(args, "executor", "local") != "ray":  # train-multitask has no --executor
        for cfg, out, name in jobs:
            train(cfg, out, name=name)
        return
    from unidex_bench.evaluation.distributed import map_on_ray

    gpu = jobs[0][0].sim_backend == "physx_cuda"
    map_on_ray(train, [(cfg, Path(out).resolve(), False, name) for cfg, out, name in jobs], [j[2] for j in jobs],
               args.address, cpus_per_job=1 if gpu else jobs[0][0].num_envs, gpus_per_job=1 if gpu else 0,
               desc="train")


def _specialist_config(args, objects):
    from unidex_bench.specialists.config import SpecialistConfig

    cfg = SpecialistConfig(object_ids=objects, updates=10000 if len(objects) > 1 else 1000)
    if args.gpu:
        cfg = cfg.for_gpu(args.num_envs or 8192)
    overrides = dict(num_envs=args.num_envs, updates=args.updates, time_budget_min=args.time_budget_min,
                     rollout_steps=args.rollout_steps, lr=args.lr, critic_lr=args.critic_lr, seed=args.seed,
                     snapshot_every=args.snapshot_every, lr_schedule="linear" if args.anneal_lr else None,
                     domain_randomization=False if args.no_domain_randomization else None,
                     augment_references=False if args.no_reference_augmentation else None,
                     references=args.references, residual_start_sd=args.residual_start_sd,
                     init_actor_from=None if args.init_actor_from is None else str(args.init_actor_from),
                     critic_warmup_updates=args.critic_warmup_updates, task_version=args.task_version,
                     init_log_std_no_contact=None if args.exploration_std_no_contact is None
                     else math.log(args.exploration_std_no_contact))
    if args.reference_weights is not None:
        if len(objects) != 1:
            raise UserError(f"--reference-weights weighs one object's references; this run trains on {len(objects)} "
                            "objects (train one specialist per object, or set reference_weights per object in a config)")
        overrides["reference_weights"] = {objects[0]: args.reference_weights}
    return SpecialistConfig.from_dict({**cfg.to_dict(), **{k: v for k, v in overrides.items() if v is not None}})


def _train_baseline(args) -> None:
    from unidex_bench.baselines.common import BaselineConfig
    from unidex_bench.baselines.train import train
    from unidex_bench.paths import baseline_config_path

    cfg = BaselineConfig.load(args.config or baseline_config_path(args.baseline, args.scale))
    default_seed = cfg.train.seed
    overrides = dict(steps=args.steps, time_budget_min=args.time_budget_min, num_workers=args.workers, seed=args.seed)
    for k, v in overrides.items():
        if v is not None:
            setattr(cfg.train, k, v)
    seed_tag = "" if cfg.train.seed == default_seed else f"_seed{cfg.train.seed}"
    out = args.out or Path("outputs/baselines") / f"{cfg.name}_{cfg.scale}{seed_tag}"
    train(cfg, args.data, out, logger=args.logger, max_steps=args.stop_at)
    print(f"checkpoint {out} (evaluate with: unidex-bench evaluate --policy {out} --objects ...)")


def _collect(args) -> None:
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.objects.specs import get_spec
    from unidex_bench.specialists.collect import CollectConfig, VerificationConfig, collect_object, write_card

    jobs = []
    for item in args.policy:
        object_id, sep, spec = item.partition("=")
        if not sep:
            raise UserError(f"--policy {item!r}: write OBJECT=POLICY, e.g. 005_tomato_soup_can=outputs/specialists/"
                             "specialist_005_tomato_soup_can")
        get_spec(object_id)
        jobs.append((object_id, spec))
    cfg = CollectConfig(per_object=args.per_object, verification=VerificationConfig(rollouts=args.verification_rollouts),
                        references=args.references, **({} if args.task_version is None else dict(task_version=args.task_version)))
    if args.executor == "ray":
        from unidex_bench.evaluation.distributed import absolute_spec, map_on_ray

        jobs = [(o, absolute_spec(p), args.out.resolve(), cfg, False, None, load_policy) for o, p in jobs]
        summaries = map_on_ray(collect_object, jobs, [j[0] for j in jobs], args.address, desc="collect")
    elif args.workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(min(args.workers, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
            summaries = list(pool.map(collect_object, *zip(*jobs), [args.out] * len(jobs), [cfg] * len(jobs),
                                      [True] * len(jobs), [None] * len(jobs), [load_policy] * len(jobs)))
    else:
        summaries = [collect_object(o, p, args.out, cfg, load_policy=load_policy) for o, p in jobs]
    card = write_card(args.out, summaries)
    print((args.out / "README.md").read_text())
    print(f"dataset card {card}")


def _references(args) -> None:
    from tqdm import tqdm

    from unidex_bench.objects.specs import SEEN_OBJECTS

    if args.action == "build":
        from unidex_bench.references.sets import describe_reference_sets, is_named_set, write_reference_set

        if not is_named_set(args.reference_set):
            raise UserError(f"--set {args.reference_set!r}: not a generated reference set; the registered sets are "
                            f"{describe_reference_sets()}")
        print(write_reference_set(args.reference_set, args.out, args.objects, args.seed, args.regenerate))
    elif args.action == "dexycb":
        from unidex_bench.references.dexycb import load_references

        for object_id in tqdm(args.objects or SEEN_OBJECTS, desc="DexYCB objects"):
            for i, ref in enumerate(load_references(args.root, object_id)):
                ref.save(args.out / f"{object_id}_{i}")
        print(f"references in {args.out}")
    elif args.action == "grid":
        from unidex_bench.references.figures import plot_reference_grid
        from unidex_bench.references.sets import resolve_reference_set

        refs = resolve_reference_set(args.references)
        objects = args.objects or SEEN_OBJECTS
        pools = {o: refs.pool(o, args.seed) for o in tqdm(objects, desc=f"{refs.id} references")}
        print(plot_reference_grid(pools, args.out, title=f"reference set {refs.id}"))
    elif args.action == "replay":
        from unidex_bench.evaluation.run import run_evaluation

        from unidex_bench.references.sets import DEFAULT_REFERENCE_SET, canonical_name, is_named_set

        # reference replay is the evaluator's built-in zero-residual policy on the first published seed, one
        # records file per set: a named set's run is named after it (scripted-v1's keeps its published
        # name), a folder's ends in the identity's hash, as evaluate's do
        spec = args.references or DEFAULT_REFERENCE_SET
        name = canonical_name(spec) if is_named_set(spec) else None
        run = (f"reference_replay_1x{args.trials}" if name == "scripted-v1" else
               f"reference_replay_{name}_1x{args.trials}" if name else None)
        run_evaluation("reference_replay", args.objects, 1, args.trials, args.workers, args.out, run=run,
                       references=spec)
        _rebuild_board(args.out)


def _rebuild_board(out: Path) -> None:
    """The board pages of ``out`` from its run files, after an evaluation wrote one there."""
    from unidex_bench.leaderboards.board import rebuild

    readme, page = rebuild(out)
    print(f"leaderboard {readme}, {page}")


if __name__ == "__main__":
    raise SystemExit(main())
