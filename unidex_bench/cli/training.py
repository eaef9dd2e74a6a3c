"""Commands that train: the PPO specialists and multi-task RL, learning curves, demonstration
collection, the baseline zoo, and the Table 4.1 reproduction end to end."""

from __future__ import annotations

import math
import os
from pathlib import Path

from unidex_bench.cli.options import NON_NEGATIVE, POSITIVE, POSITIVE_FLOAT, UserError, executor_options, references_option, three_floats, weights
from unidex_bench.runs.logs import LOGGERS


def add_commands(sub) -> None:
    from unidex_bench.references.sets import DEFAULT_REFERENCE_SET
    from unidex_bench.tasks.versions import SUPPORTED_TASK_VERSIONS

    for name, help_ in (("train-specialist", "PPO residual specialist for one object (TorchRL)"),
                        ("train-multitask", "the multi-task RL baseline: one PPO policy over several objects")):
        tr = sub.add_parser(name, help=help_)
        if name == "train-specialist":
            tr.add_argument("--object", nargs="+", required=True, help="object id, e.g. 005_tomato_soup_can; several "
                            "make a sweep, one specialist each (specialist_<object> under --out)")
            executor_options(tr, "a sweep's specialists: one after another here, or one Ray job each (of --num-envs "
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
        tr.add_argument("--gamma", type=POSITIVE_FLOAT, default=None, help="the discount (default 0.99)")
        tr.add_argument("--max-grad-norm", type=POSITIVE_FLOAT, default=None,
                        help="gradient clipping (default 1.0; ManiSkill's and CleanRL's PPO use 0.5)")
        tr.add_argument("--reward-scale", type=POSITIVE_FLOAT, default=None,
                        help="multiply the rewards by this before GAE: the scale of the critic's targets (default 1)")
        schedule = tr.add_mutually_exclusive_group()
        schedule.add_argument("--anneal-lr", action="store_true",
                              help="the actor's learning rate falls linearly to 0 at --updates")
        schedule.add_argument("--adaptive-lr-kl", type=POSITIVE_FLOAT, default=None, metavar="KL",
                              help="the actor's learning rate follows each update's KL towards this target "
                              "(rsl_rl's adaptive schedule: /1.5 past 2 x KL, x1.5 below KL / 2), e.g. 0.003")
        tr.add_argument("--adam-eps", type=POSITIVE_FLOAT, default=None,
                        help="Adam's epsilon (default torch's 1e-8; ManiSkill's and CleanRL's PPO use 1e-5)")
        tr.add_argument("--snapshot-every", type=POSITIVE, default=None,
                        help="updates between kept copies of the actor, for model selection (default 50)")
        tr.add_argument("--logger", default="csv", choices=LOGGERS,
                        help="TorchRL logger for the learning curve (csv: logs/scalars/, read by learning-curve)")
        tr.add_argument("--seed", type=NON_NEGATIVE, default=0)
        tr.add_argument("--no-domain-randomization", action="store_true", help="nominal mass, friction and scale")
        tr.add_argument("--no-reference-augmentation", action="store_true",
                        help="references exactly at the placement (no random shift and yaw)")
        tr.add_argument("--reference-weights", type=weights, default=None, metavar="W0,W1,...",
                        help="one object's references drawn in proportion to these weights in training (one per "
                        "reference of the set; default uniform, as evaluations draw). Set them on training seeds only")
        tr.add_argument("--reference-curriculum", action="store_true",
                        help="draw each reference in proportion to how often training fails on it (one rule for every "
                        "object, in place of --reference-weights; specialists.curriculum)")
        tr.add_argument("--exploration-std", type=POSITIVE_FLOAT, default=None, metavar="STD",
                        help="the exploration std of the residual's actions at the start (default 0.05; the "
                        "residual controller integrates the noise, so it costs grasps: scripts/exploration_cost.py "
                        "measures how many)")
        tr.add_argument("--exploration-std-no-contact", type=POSITIVE_FLOAT, default=None, metavar="STD",
                        help="the exploration std where no fingertip touches (default: the one std everywhere)")
        tr.add_argument("--residual-start-sd", type=three_floats, default=None, metavar="POS_M,ROT_DEG,TIP_M",
                        help="half the training episodes start from a random accumulated residual of these standard "
                        "deviations, e.g. 0.02,5,0.005 (exploration of offsets; default: all start at zero)")
        tr.add_argument("--critic-warmup-updates", type=NON_NEGATIVE, default=None, metavar="N",
                        help="updates that fit only the critic before the actor moves (default 10)")
        tr.add_argument("--init-actor-from", type=Path, default=None, metavar="CHECKPOINT",
                        help="fine-tune: start the actor from this specialist checkpoint folder (its mean network "
                        "and normalizer; this run's exploration stds and a fresh critic)")
        references_option(tr, DEFAULT_REFERENCE_SET)
        tr.add_argument("--task-version", type=int, choices=SUPPORTED_TASK_VERSIONS, default=None,
                        help="the task version to train on (default: the current one); recorded in the checkpoint")
        tr.set_defaults(command_handler=_train)
    cur = sub.add_parser("curves", help="Fig. 7-style learning curves of several training runs in one plot")
    cur.add_argument("runs", nargs="+", type=Path, help="training run directories (logged with --logger csv)")
    cur.add_argument("--out", type=Path, default=Path("outputs/specialists/learning_curves.png"))
    cur.add_argument("--line", type=float, default=None, help="a dashed reference line, in % (paper: 68.3)")
    cur.set_defaults(command_handler=_curves)
    col = sub.add_parser("collect", help="verified demonstrations from specialist rollouts (ManiSkill .h5 + .json)")
    col.add_argument("--policy", nargs="+", required=True, metavar="OBJECT=POLICY",
                     help="per object its specialist: 021_bleach_cleanser=outputs/specialists/specialist_021_bleach_cleanser "
                     "(a checkpoint dir, module:factory, ws://..., or reference_replay)")
    col.add_argument("--per-object", type=POSITIVE, default=1000, help="kept trajectories per object (paper: 1000)")
    col.add_argument("--verification-rollouts", type=POSITIVE, default=5)
    col.add_argument("--out", type=Path, default=Path("outputs/dataset"), help="dataset folder (resumed if present)")
    col.add_argument("--workers", type=POSITIVE, default=max(1, os.cpu_count() or 2), help="objects collected in parallel")
    executor_options(col, "the objects: --workers local processes, or one Ray job each on a cluster; each object's "
                      "collection resumes under either")
    references_option(col, f"the set each specialist was trained on, else {DEFAULT_REFERENCE_SET}")
    col.add_argument("--task-version", type=int, choices=SUPPORTED_TASK_VERSIONS, default=None,
                     help="the task version to roll out on (default: the current one); a dataset holds one")
    col.set_defaults(command_handler=_collect)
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
    tb.add_argument("--per-object", type=POSITIVE, default=None, help="train on the first N kept demonstrations of "
                    "each object only (the points of a data-scaling curve, each a subset of the next); trains into "
                    "<name>_<scale>_<N>per_object by default")
    tb.add_argument("--logger", default="csv", choices=LOGGERS, help="TorchRL logger")
    tb.set_defaults(command_handler=_train_baseline)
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
    rep.set_defaults(command_handler=_reproduce)
    sc = sub.add_parser("scaling-curve", help="the generalists' data-scaling curve: demonstrations from a published "
                        "reproduction's teachers, each point trained, selected on training seeds and evaluated "
                        "beside replay and the teachers; resumable (--dry-run: the plan and its cost)")
    sc.add_argument("--scale", choices=["cpu", "paper"], default="cpu",
                    help="cpu: 3 baselines at 30/100/200 per object (about 20 h on 2 cores); paper: the paper's sizes")
    sc.add_argument("--points", nargs="+", default=None, metavar="POINT",
                    help="run only these points (names as --dry-run lists them, e.g. act_pcd_contact_200per_object)")
    sc.add_argument("--out", type=Path, default=None, help="working folder (default outputs/scaling/<scale>)")
    sc.add_argument("--archive", type=Path, default=None,
                    help="where finished jobs' records go and are restored from on another machine (commit it)")
    sc.add_argument("--publish-to", type=Path, default=None,
                    help="once every point is done, copy the report, records and selections into <this>/<scale> "
                    "(e.g. leaderboards/baselines/scaling; only from a clean commit)")
    sc.add_argument("--dry-run", action="store_true", help="print every job and its projected cost")
    sc.add_argument("--demonstrations-only", action="store_true",
                    help="make the demonstrations the points (--points, or all) train on, then stop; each object's "
                    "collection goes into the archive as it finishes, so another machine rebuilds it from the seeds")
    sc.set_defaults(command_handler=_scaling_curve)


def _train(args) -> int:
    from unidex_bench.objects.specs import SEEN_OBJECTS

    if args.command == "train-specialist" and len(args.object) > 1:
        _sweep(args)
        return 0
    objects = args.object if args.command == "train-specialist" else (args.objects or SEEN_OBJECTS)
    cfg = _specialist_config(args, objects)
    name = f"specialist_{objects[0]}" if args.command == "train-specialist" else "multitask_rl"
    out = args.out or Path("outputs/specialists") / name
    _run_training([(cfg, out, name)], args)
    print(f"checkpoint {out} (evaluate with: unidex-bench evaluate --policy {out} --objects {' '.join(objects)})")
    return 0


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
            train(cfg, out, name=name, logger=args.logger)
        return
    from unidex_bench.evaluation.distributed import map_on_ray

    gpu = jobs[0][0].sim_backend == "physx_cuda"
    map_on_ray(train, [(cfg, Path(out).resolve(), False, name, None, None, args.logger) for cfg, out, name in jobs],
               [j[2] for j in jobs],
               args.address, cpus_per_job=1 if gpu else jobs[0][0].num_envs, gpus_per_job=1 if gpu else 0,
               desc="train")


def _specialist_config(args, objects):
    from unidex_bench.specialists.config import SpecialistConfig

    cfg = SpecialistConfig(object_ids=objects, updates=10000 if len(objects) > 1 else 1000)
    if args.gpu:
        cfg = cfg.for_gpu(args.num_envs or 8192)
    overrides = dict(num_envs=args.num_envs, updates=args.updates, time_budget_min=args.time_budget_min,
                     rollout_steps=args.rollout_steps, lr=args.lr, critic_lr=args.critic_lr, seed=args.seed,
                     snapshot_every=args.snapshot_every, lr_schedule="linear" if args.anneal_lr else "adaptive" if args.adaptive_lr_kl else None,
                     desired_kl=args.adaptive_lr_kl, adam_eps=args.adam_eps,
                     reference_curriculum=True if args.reference_curriculum else None,
                     domain_randomization=False if args.no_domain_randomization else None,
                     augment_references=False if args.no_reference_augmentation else None,
                     references=args.references, residual_start_sd=args.residual_start_sd,
                     init_actor_from=None if args.init_actor_from is None else str(args.init_actor_from),
                     critic_warmup_updates=args.critic_warmup_updates, task_version=args.task_version,
                     gamma=args.gamma, max_grad_norm=args.max_grad_norm, reward_scale=args.reward_scale,
                     init_log_std=None if args.exploration_std is None else math.log(args.exploration_std),
                     init_log_std_no_contact=None if args.exploration_std_no_contact is None
                     else math.log(args.exploration_std_no_contact))
    if args.reference_weights is not None:
        if len(objects) != 1:
            raise UserError(f"--reference-weights weighs one object's references; this run trains on {len(objects)} "
                            "objects (train one specialist per object, or set reference_weights per object in a config)")
        overrides["reference_weights"] = {objects[0]: args.reference_weights}
    return SpecialistConfig.from_dict({**cfg.to_dict(), **{k: v for k, v in overrides.items() if v is not None}})


def _curves(args) -> int:
    from unidex_bench.specialists.curves import has_progress, plot_learning_curve

    missing = [str(r) for r in args.runs if not has_progress(r)]
    if missing:
        raise UserError(f"no learning curve in {', '.join(missing)} (logs/scalars/ of TorchRL's CSV logger, or the "
                        "progress.csv of an older run): pass training run directories trained with --logger csv")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    png = plot_learning_curve({r.name: r for r in args.runs}, args.out, reference_line=args.line)
    print(f"wrote {png}")
    return 0


def _collect(args) -> int:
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
    return 0


def _train_baseline(args) -> int:
    from unidex_bench.baselines.common import BaselineConfig
    from unidex_bench.baselines.train import train
    from unidex_bench.paths import baseline_config_path

    cfg = BaselineConfig.load(args.config or baseline_config_path(args.baseline, args.scale))
    default_seed = cfg.train.seed
    overrides = dict(steps=args.steps, time_budget_min=args.time_budget_min, num_workers=args.workers, seed=args.seed,
                     per_object=args.per_object)
    for k, v in overrides.items():
        if v is not None:
            setattr(cfg.train, k, v)
    seed_tag = "" if cfg.train.seed == default_seed else f"_seed{cfg.train.seed}"
    data_tag = "" if cfg.train.per_object is None else f"_{cfg.train.per_object}per_object"
    out = args.out or Path("outputs/baselines") / f"{cfg.name}_{cfg.scale}{data_tag}{seed_tag}"
    train(cfg, args.data, out, logger=args.logger, max_steps=args.stop_at)
    print(f"checkpoint {out} (evaluate with: unidex-bench evaluate --policy {out} --objects ...)")
    return 0


def _scaling_curve(args) -> int:
    from unidex_bench.reproduction.scaling import ScalingCurve, get_scale

    kwargs = {} if args.publish_to is None else dict(publish_to=args.publish_to)
    curve = ScalingCurve(get_scale(args.scale), args.out or Path("outputs/scaling") / args.scale, archive=args.archive,
                         **kwargs)
    if args.dry_run:
        print(curve.format_plan())
        return 0
    import signal

    def stop(*_):  # `kill` stops it as Ctrl-C does: the job in progress records the time it spent
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise KeyboardInterrupt("SIGTERM")

    signal.signal(signal.SIGTERM, stop)
    try:
        curve.run(only_points=args.points, publish=args.publish_to is not None,
                  demonstrations_only=args.demonstrations_only)
    except (ValueError, FileNotFoundError) as e:
        raise UserError(str(e)) from None
    print(f"scaling curve {args.scale}: {curve.out} (plan.md, costs.md, report/)")
    return 0


def _reproduce(args) -> int:
    from unidex_bench.reproduction.costs import format_plan
    from unidex_bench.reproduction.pipeline import STAGES, Pipeline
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
