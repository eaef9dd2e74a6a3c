"""Commands for the embedded data: the main job (`demo`), the object assets, the reference sets, and
ManiSkill's trajectory replay with the tasks registered."""

from __future__ import annotations

import os
from pathlib import Path

from unidex_bench.cli.options import NON_NEGATIVE, POSITIVE, UserError, references_option, rebuild_board


def add_commands(sub) -> None:
    from unidex_bench.references.sets import DEFAULT_REFERENCE_SET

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
    demo.set_defaults(command_handler=_demo)
    assets = sub.add_parser("assets", help="object assets (procedural YCB proxies)")
    assets.add_argument("action", choices=["build"], help="build every object's proxy and CoACD hulls")
    assets.add_argument("--into", type=Path, default=None,
                        help="folder to write (default: the repository's assets/objects, which is shipped)")
    assets.set_defaults(command_handler=_assets)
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
    references_option(grid, DEFAULT_REFERENCE_SET)
    rep = refs_sub.add_parser("replay", help="evaluate reference replay (zero residual)")
    rep.add_argument("--trials", type=POSITIVE, default=100, help="seeded trials per object")
    rep.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    rep.add_argument("--workers", type=POSITIVE, default=max(1, (os.cpu_count() or 2)))
    rep.add_argument("--out", type=Path, default=Path("outputs/leaderboard"))
    references_option(rep, DEFAULT_REFERENCE_SET)
    refs.set_defaults(command_handler=_references)
    tool = sub.add_parser("replay-trajectory", help="ManiSkill's replay_trajectory tool with the tasks registered "
                          "(convert recorded episodes to other observation modes); its own arguments, see "
                          "`replay-trajectory --help`")
    tool.set_defaults(command_handler=lambda args: replay_trajectory([]))  # main() hands it its arguments before parsing


def _demo(args) -> int:
    from unidex_bench.demo import run_main_job

    run_main_job(args.out, seeds=args.seeds, trials=args.trials, objects=args.objects, workers=args.workers,
                 render=not args.no_render, grasp_seed=args.seed)
    return 0


def _assets(args) -> int:
    from tqdm import tqdm

    from unidex_bench.objects.library import SHIPPED_DIR, object_asset
    from unidex_bench.objects.specs import OBJECTS

    into = args.into or SHIPPED_DIR
    for object_id in tqdm(list(OBJECTS), desc="object assets"):
        object_asset(object_id, build_into=into)
    print(f"assets in {into}")
    return 0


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


def _references(args) -> int:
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
        rebuild_board(args.out)
    return 0
