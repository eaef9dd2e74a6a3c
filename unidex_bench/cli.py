"""``unidex-bench`` command line."""

from __future__ import annotations

import argparse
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
