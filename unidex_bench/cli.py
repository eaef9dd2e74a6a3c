"""``unidex-bench`` command line."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="unidex-bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="the main job on the embedded defaults: robot script, references, "
                          "reference replay and random on the seeded protocol, leaderboard page")
    demo.add_argument("--out", type=Path, default=Path("outputs/demo"), help="where the picture goes")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--no-render", action="store_true", help="skip the picture (no Vulkan device needed)")
    demo.add_argument("--seeds", type=int, default=1, help="evaluation seeds (the full protocol: 5)")
    demo.add_argument("--trials", type=int, default=10, help="trials per seed (the full protocol: 100)")
    demo.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    demo.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 2))
    assets = sub.add_parser("assets", help="object assets (procedural YCB proxies)")
    assets.add_argument("action", choices=["build"], help="build every object's proxy and CoACD hulls")
    assets.add_argument("--into", type=Path, default=None,
                        help="folder to write (default: the repository's assets/objects, which is shipped)")
    refs = sub.add_parser("references", help="HOI references")
    refs_sub = refs.add_subparsers(dest="action", required=True)
    build = refs_sub.add_parser("build", help="write the synthesized default references (npz + json)")
    build.add_argument("--out", type=Path, default=None, help="folder (default: the cache's references/)")
    build.add_argument("--objects", nargs="*", default=None, help="object ids (default: all)")
    build.add_argument("--seed", type=int, default=0)
    dex = refs_sub.add_parser("dexycb", help="read a DexYCB root into references (npz + json)")
    dex.add_argument("root", type=Path)
    dex.add_argument("--out", type=Path, required=True)
    dex.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    rep = refs_sub.add_parser("replay", help="evaluate reference replay (zero residual)")
    rep.add_argument("--trials", type=int, default=100, help="seeded trials per object")
    rep.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    rep.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    rep.add_argument("--out", type=Path, default=Path("leaderboards"))
    ev = sub.add_parser("evaluate", help="the seeded evaluation protocol (5 seeds x 100 trials per object)")
    ev.add_argument("--policy", default="reference_replay",
                    help="reference_replay, random, a checkpoint dir, module:factory or ws://host:port")
    ev.add_argument("--objects", nargs="*", default=None, help="object ids (default: the 10 seen objects)")
    ev.add_argument("--seeds", type=int, default=5, help="how many of the 5 published evaluation seeds")
    ev.add_argument("--trials", type=int, default=100, help="trials per seed")
    ev.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 2))
    ev.add_argument("--run", default=None, help="run name (default: the policy name)")
    ev.add_argument("--out", type=Path, default=Path("leaderboards"))
    ev.add_argument("--timeout", type=float, default=30.0, help="remote policy timeout (s)")
    ev.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                    help="cpu: AsyncVectorEnv workers; cuda: batched GPU simulation (auto: cuda when present)")
    srv = sub.add_parser("serve", help="serve a local policy over a websocket (msgpack arrays)")
    srv.add_argument("--policy", default="reference_replay")
    srv.add_argument("--host", default="127.0.0.1")
    srv.add_argument("--port", type=int, default=8765)
    lb = sub.add_parser("leaderboard", help="rebuild leaderboards/README.md and index.html")
    lb.add_argument("--out", type=Path, default=Path("leaderboards"))
    args = parser.parse_args(argv)

    if args.command == "demo":
        from unidex_bench.demo import run_main_job

        run_main_job(args.out, seeds=args.seeds, trials=args.trials, objects=args.objects, workers=args.workers,
                     render=not args.no_render)
    elif args.command == "assets":
        from tqdm import tqdm

        from unidex_bench.tasks.objects.library import SHIPPED_DIR, object_asset
        from unidex_bench.tasks.objects.specs import OBJECTS

        into = args.into or SHIPPED_DIR
        for object_id in tqdm(list(OBJECTS), desc="object assets"):
            object_asset(object_id, build_into=into)
        print(f"assets in {into}")
    elif args.command == "references":
        _references(args)
    elif args.command == "evaluate":
        from unidex_bench.evaluation.run import run_evaluation

        run_evaluation(args.policy, args.objects, args.seeds, args.trials, args.workers, args.out, args.run,
                       timeout=args.timeout, device=args.device)
    elif args.command == "serve":
        from unidex_bench.evaluation.remote import serve
        from unidex_bench.evaluation.submission import load_policy

        policy = load_policy(args.policy)
        print(f"serving {policy.name} on ws://{args.host}:{args.port}")
        serve(policy, args.host, args.port)
    elif args.command == "leaderboard":
        from unidex_bench.leaderboards.board import rebuild

        readme, page = rebuild(args.out)
        print(f"wrote {readme} and {page}")
    return 0


def _references(args) -> None:
    from tqdm import tqdm

    from unidex_bench.tasks.objects.specs import OBJECTS, SEEN_OBJECTS

    if args.action == "build":
        from unidex_bench.paths import cache_dir
        from unidex_bench.references.synthesize import REFERENCES_PER_OBJECT, synthesize_reference

        out = args.out or cache_dir("references", "synthesized")
        objects = args.objects or list(OBJECTS)
        for object_id in tqdm(objects, desc="synthesized references"):
            for i in range(REFERENCES_PER_OBJECT):
                synthesize_reference(object_id, i, args.seed).save(out / f"{object_id}_{i}")
        print(f"{len(objects) * REFERENCES_PER_OBJECT} references in {out}")
    elif args.action == "dexycb":
        from unidex_bench.references.dexycb import load_references

        for object_id in tqdm(args.objects or SEEN_OBJECTS, desc="DexYCB objects"):
            for i, ref in enumerate(load_references(args.root, object_id)):
                ref.save(args.out / f"{object_id}_{i}")
        print(f"references in {args.out}")
    elif args.action == "replay":
        from unidex_bench.evaluation.run import run_evaluation

        # reference replay is the evaluator's built-in zero-residual policy on the first published seed
        run_evaluation("reference_replay", args.objects, 1, args.trials, args.workers, args.out,
                       run=f"reference_replay_1x{args.trials}")


if __name__ == "__main__":
    raise SystemExit(main())
