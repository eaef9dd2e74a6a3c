"""``unidex-bench`` command line."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="unidex-bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="the main job on the embedded defaults (a scripted robot rollout for now)")
    demo.add_argument("--out", type=Path, default=Path("outputs/demo"), help="where the picture goes")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--no-render", action="store_true", help="skip the picture (no Vulkan device needed)")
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
    args = parser.parse_args(argv)

    if args.command == "demo":
        from unidex_bench.demo import run_demo

        run_demo(args.out, seed=args.seed, render=not args.no_render)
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
        from unidex_bench.references.replay import replay, summarize, write_results

        records = replay(args.objects or SEEN_OBJECTS, args.trials, workers=args.workers)
        md, _ = write_results(records, args.out)
        for row in summarize(records):
            print(f"{row['object_id']:<24} {row['successes']:>4}/{row['trials']:<4} {100 * row['rate']:5.1f}%  "
                  f"[{100 * row['ci_low']:.1f}, {100 * row['ci_high']:.1f}]")
        rows = summarize(records)
        print(f"macro-average {100 * sum(r['rate'] for r in rows) / len(rows):.1f}% over {len(rows)} objects; table in {md}")


if __name__ == "__main__":
    raise SystemExit(main())
