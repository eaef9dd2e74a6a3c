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
    args = parser.parse_args(argv)

    if args.command == "demo":
        from unidex_bench.demo import run_demo

        run_demo(args.out, seed=args.seed, render=not args.no_render)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
