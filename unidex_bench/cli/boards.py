"""Commands for the published results: the leaderboard pages, publishing a run into a board, and the
inventory of the artifacts behind every published row."""

from __future__ import annotations

from pathlib import Path


def add_commands(sub) -> None:
    ar = sub.add_parser("artifacts", help="which published rows can be re-run from the repository: "
                        "leaderboards/ARTIFACTS.md")
    ar.add_argument("--out", type=Path, default=None, help="where to write it (default: leaderboards/ARTIFACTS.md)")
    ar.add_argument("--check", action="store_true", help="exit 1 if the checkout holds more checkpoints than the size budget")
    ar.add_argument("--restore", nargs="+", metavar="SHA256|all", default=None,
                    help="restore weights pruned from the checkout (by sha256 or its first 12 digits, or all) from git "
                    "history into outputs/artifacts/<sha256[:16]>/")
    ar.set_defaults(command_handler=_artifacts)
    lb = sub.add_parser("leaderboard", help="rebuild leaderboards/README.md and index.html")
    lb.add_argument("--out", type=Path, default=Path("leaderboards"))
    lb.set_defaults(command_handler=_leaderboard)
    pub = sub.add_parser("publish", help="copy an evaluated run (records, identity, run file) into a published "
                         "leaderboard and rebuild its pages; only runs made from a clean commit")
    pub.add_argument("run", help="the run name (a file runs/<run>.json under --from)")
    pub.add_argument("--from", dest="source", type=Path, default=Path("outputs/leaderboard"))
    pub.add_argument("--to", type=Path, default=Path("leaderboards"))
    pub.set_defaults(command_handler=_publish)


def _artifacts(args) -> int:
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
    return 0


def _leaderboard(args) -> int:
    from unidex_bench.leaderboards.board import rebuild

    readme, page = rebuild(args.out)
    print(f"wrote {readme} and {page}")
    return 0


def _publish(args) -> int:
    from unidex_bench.leaderboards.board import publish

    readme, _ = publish(args.source, args.run, args.to)
    print(f"published {args.run} into {args.to} ({readme})")
    return 0
