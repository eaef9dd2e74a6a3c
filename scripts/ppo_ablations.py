"""The PPO ablations of ``experiments/specialists/ablations/PLAN.md``, run in the plan's order and kept.

Each (object, seed, arm) is trained with ``unidex-bench train-specialist`` (which resumes an interrupted
run), selected on the 50 training-seed selection trials with ``unidex-bench select``, and then copied,
without its weights, into ``experiments/specialists/ablations/<object>/<arm>_seed<seed>/`` (config.json,
the learning curve and its CSV logs, the selection and its records). A run already kept there is skipped,
so the command can be started again after an interruption, in a later session, on another machine.

Every arm must run the same training code: ``ledger.json`` beside the kept runs records, per run, the
commit and a hash of the source that trains and selects (``TRAINING_SOURCE``: agents, objects,
references, tasks, specialists and the evaluation modules selection runs). A run whose hash differs from the first run's is refused unless
``--allow-code-change REASON`` says why (the reason is kept in the ledger).

    .venv/bin/python scripts/ppo_ablations.py run --work outputs/ablations
    .venv/bin/python scripts/ppo_ablations.py status
    .venv/bin/python scripts/ppo_ablations.py report     # RESULTS.md and results.png from the kept runs

The adaptive arm's target KL is the control's own median ``update_kl`` over its first 50 updates (same
object and seed), the rule the plan fixed before any arm ran; the control runs first for that reason.
"""

from __future__ import annotations

import argparse
import importlib
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KEPT = Path("experiments/specialists/ablations")

OBJECTS = ("021_bleach_cleanser", "036_wood_block")
SEEDS = (0, 1)
BASE = ("--references synthesized-v3 --task-version 3 --no-domain-randomization --no-reference-augmentation "
        "--lr 1e-5 --critic-lr 3e-4 --rollout-steps 800 --critic-warmup-updates 0 --updates 180 "
        "--snapshot-every 25 --exploration-std 0.02").split()
# One change each against the control (PLAN.md); later flags override the base's (argparse keeps the last).
ARMS = {
    "control": (),
    "rollout_2400": ("--rollout-steps", "2400", "--updates", "60", "--snapshot-every", "10"),
    "gamma_0.95": ("--gamma", "0.95"),
    "reward_scale_0.1": ("--reward-scale", "0.1"),
    "grad_0.5": ("--max-grad-norm", "0.5"),
    "adam_eps_1e-5": ("--adam-eps", "1e-5"),
    "adaptive_kl": None,  # its target is read from the control's log
}
TARGET_UPDATES = 50
# The source that trains a specialist and scores its checkpoints on the selection trials: a change to any
# of it makes arms incomparable. The rest (statistics, reports, documentation, baselines, the CLI's other
# commands) may change between runs.
TRAINING_SOURCE = ("agents", "objects", "references", "tasks", "specialists", "registration.py",
                   *(f"evaluation/{m}.py" for m in ("select", "runner", "policy", "protocol", "results", "submission")))


def training_modules() -> list[str]:
    """The modules of ``TRAINING_SOURCE``, by name (packages with every module under them)."""
    import pkgutil

    names = []
    for part in TRAINING_SOURCE:
        name = "unidex_bench." + part.removesuffix(".py").replace("/", ".")
        names.append(name)
        if not part.endswith(".py"):
            package = importlib.import_module(name)
            names += [m.name for m in pkgutil.walk_packages(package.__path__, name + ".")]
    return sorted(names)


def training_source_sha256() -> str:
    from unidex_bench.utils.provenance import source_sha256

    return source_sha256(*training_modules())


def plan() -> list[tuple[str, int, str]]:
    return [(obj, seed, arm) for obj in OBJECTS for seed in SEEDS for arm in ARMS]


def kept_dir(obj: str, seed: int, arm: str) -> Path:
    return REPO / KEPT / obj / f"{arm}_seed{seed}"


def is_kept(obj: str, seed: int, arm: str) -> bool:
    return (kept_dir(obj, seed, arm) / "selection" / "selection.json").is_file()


def adaptive_target(control_run: Path) -> float:
    from unidex_bench.specialists.curves import read_progress

    values = [r["update_kl"] for r in read_progress(control_run)[:TARGET_UPDATES] if r.get("update_kl") is not None]
    if len(values) < TARGET_UPDATES:
        raise SystemExit(f"{control_run}: the control logged update_kl on {len(values)} of its first "
                         f"{TARGET_UPDATES} updates; the adaptive arm's target needs all of them (run the control first)")
    return statistics.median(values)


def arm_flags(obj: str, seed: int, arm: str, work: Path) -> list[str]:
    if ARMS[arm] is not None:
        return list(ARMS[arm])
    control = kept_dir(obj, seed, "control")
    if not control.is_dir():
        control = work / obj / f"control_seed{seed}"
    return ["--adaptive-lr-kl", f"{adaptive_target(control):.6g}"]


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, check=True, capture_output=True, text=True).stdout.strip()


def run_command(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, cwd=REPO, check=True)


def keep(run: Path, dest: Path) -> None:
    """Copy what the plan compares (no weights) into ``dest``, whole or not at all."""
    tmp = dest.with_name(dest.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in ("config.json", "learning_curve.png"):
        if (run / name).is_file():
            shutil.copy2(run / name, tmp / name)
    shutil.copytree(run / "logs" / "scalars", tmp / "logs" / "scalars")
    shutil.copytree(run / "selection", tmp / "selection")
    if dest.exists():
        shutil.rmtree(dest)
    tmp.rename(dest)


def read_ledger() -> dict:
    path = REPO / KEPT / "ledger.json"
    return json.loads(path.read_text()) if path.is_file() else {"runs": {}}


def write_ledger(ledger: dict) -> None:
    from unidex_bench.paths import atomic_write_text

    atomic_write_text(REPO / KEPT / "ledger.json", json.dumps(ledger, indent=2, sort_keys=True) + "\n")


def cmd_run(args) -> int:
    python = Path(sys.executable)
    cli = [str(python), "-m", "unidex_bench.cli"]
    source = training_source_sha256()
    ledger = read_ledger()
    first = next(iter(sorted(ledger["runs"].values(), key=lambda r: r["finished"])), None)
    if first and first["training_source"] != source and not args.allow_code_change:
        raise SystemExit(f"the training code changed since the first kept run (source {first['training_source']} "
                         f"at {first['commit'][:7]}, now {source}): arms would not be comparable. Run at a "
                         f"commit with the same source, or pass --allow-code-change REASON")
    todo = [p for p in plan() if (not args.objects or p[0] in args.objects) and not is_kept(*p)]
    print(f"{len(plan()) - len(todo)} of {len(plan())} runs kept; {len(todo)} to run", flush=True)
    for obj, seed, arm in todo[: args.max_runs]:
        if git("status", "--porcelain", "--untracked-files=no"):
            raise SystemExit("tracked files differ from the commit: commit or stash them first (every run "
                             "records the clean commit it was made at)")
        out = args.work / obj / f"{arm}_seed{seed}"
        flags = arm_flags(obj, seed, arm, args.work)
        started = time.time()
        run_command(cli + ["train-specialist", "--object", obj, *BASE, *flags, "--seed", str(seed), "--out", str(out)])
        run_command(cli + ["select", str(out), "--objects", obj, "--trials", "50", "--workers", str(args.workers)])
        dest = kept_dir(obj, seed, arm)
        keep(REPO / out, dest)
        ledger["runs"][f"{obj}/{arm}_seed{seed}"] = dict(
            commit=git("rev-parse", "HEAD"), training_source=source, flags=flags,
            session_wall_s=round(time.time() - started, 1), finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
            **({"code_change": args.allow_code_change} if args.allow_code_change else {}))
        write_ledger(ledger)
        print(f"kept {dest.relative_to(REPO)}", flush=True)
    return 0


def cmd_status(args) -> int:
    for obj, seed, arm in plan():
        print(f"{'kept' if is_kept(obj, seed, arm) else 'to run':7s} {obj} seed {seed} {arm}")
    print("training source now:", training_source_sha256())
    return 0


WINDOW = 30  # updates: the plan's "training success over the last 30 updates"
WINDOW_FRAMES = WINDOW * 1600  # in transitions, the control's 30 updates, so arms of other rollout sizes compare


def _successes(records: Path) -> dict[str, bool]:
    from unidex_bench.runs.records import load_records

    return {k: bool(r["success_once"]) for k, r in load_records(records).items()}


def _training_success(rows: list[dict], first: bool) -> float | None:
    """The share of training episodes that succeeded in the first (or last) WINDOW_FRAMES transitions."""
    total = rows[-1]["frames"] if rows else 0
    part = [r for r in rows if (r["frames"] <= WINDOW_FRAMES if first else r["frames"] > total - WINDOW_FRAMES)]
    part = [r for r in part if r.get("success_rate") is not None and r.get("episodes")]
    episodes = sum(r["episodes"] for r in part)
    return sum(r["success_rate"] * r["episodes"] for r in part) / episodes if episodes else None


def kept_summary(obj: str, seed: int, arm: str) -> dict | None:
    """What the plan compares, for one kept run: the last checkpoint's successes by selection trial, the
    best snapshot's count (the selection's choice), training success over the first and last windows."""
    from unidex_bench.specialists.curves import read_progress

    if not is_kept(obj, seed, arm):
        return None
    run = kept_dir(obj, seed, arm)
    selection = json.loads((run / "selection" / "selection.json").read_text())
    counts = {c["checkpoint"]: c["successes"] for c in selection["checkpoints"]}
    best = max(counts.values())
    rows = read_progress(run)
    return dict(last=_successes(run / "selection" / "records" / "last.jsonl"), last_count=counts["last"],
                best_count=best, chosen=selection["chosen"], trials=selection["trials_per_object"],
                replay=selection["reference_replay"]["successes"], updates=len(rows),
                train_first=_training_success(rows, True), train_last=_training_success(rows, False),
                wall_s=rows[-1].get("wall_s") if rows else None)


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def report_table() -> str:
    """Per object, each arm against the control, pooled over the seeds both have kept: the last
    checkpoint's paired exact test on the selection trials, training success in the first and last
    windows, best snapshot minus last. An arm with fewer seeds than the plan's says so."""
    from unidex_bench.evaluation.stats import paired_difference_interval, paired_exact_test

    lines = [f"Made by `scripts/ppo_ablations.py report` from the kept runs; selection trials 700000-700049 "
             f"(training seeds), task version 3, `synthesized-v3`. Training success: the share of training episodes "
             f"that succeeded in the first and the last {WINDOW_FRAMES:,} transitions ({WINDOW} of the control's updates). Last - control: the last checkpoint's paired difference on the selection "
             f"trials, pooled over the seeds both runs have, with Bonett and Price's 95% interval and the "
             f"two-sided exact McNemar p (uncorrected; 6 arms per object).", ""]
    for obj in OBJECTS:
        lines += [f"## {obj}", "", "| arm | seeds | last (per seed) | best snapshot - last | replay | "
                  "training success first -> last | last - control [95%] | p | minutes (per seed) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        kept = {arm: {seed: kept_summary(obj, seed, arm) for seed in SEEDS} for arm in ARMS}  # each run read once
        for arm in ARMS:
            runs = {seed: r for seed, r in kept[arm].items() if r is not None}
            if not runs:
                lines.append(f"| {arm} | 0 of {len(SEEDS)} | to run | | | | | | |")
                continue
            per_seed = lambda f: ", ".join(f(r) for r in runs.values())  # noqa: E731
            cells = [arm, f"{', '.join(map(str, runs))} ({len(runs)} of {len(SEEDS)})",
                     per_seed(lambda r: f"{r['last_count']}/{r['trials']}"),
                     per_seed(lambda r: f"{r['best_count'] - r['last_count']:+d}"),
                     per_seed(lambda r: f"{r['replay']}/{r['trials']}"),
                     per_seed(lambda r: f"{_fmt(r['train_first'])} -> {_fmt(r['train_last'])}")]
            controls = {seed: kept["control"][seed] for seed in runs}
            shared = [seed for seed, c in controls.items() if c is not None]
            if arm == "control" or not shared:
                cells += ["-", "-"]
            else:
                only_arm = only_control = pairs = 0
                for seed in shared:
                    a, c = runs[seed]["last"], controls[seed]["last"]
                    keys = a.keys() & c.keys()
                    pairs += len(keys)
                    only_arm += sum(a[k] and not c[k] for k in keys)
                    only_control += sum(c[k] and not a[k] for k in keys)
                low, high = paired_difference_interval(only_arm, only_control, pairs)
                diff = (only_arm - only_control) / pairs
                cells += [f"{diff:+.3f} [{low:+.3f}, {high:+.3f}] ({pairs} pairs, seeds {', '.join(map(str, shared))})",
                          f"{paired_exact_test(only_arm, only_control):.3g}"]
            cells.append(per_seed(lambda r: _fmt(r["wall_s"] / 60 if r["wall_s"] else None, 0)))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines + source_table())


def source_table() -> list[str]:
    """The training sources the kept runs were made on, in order, each with its runs and, after the first,
    what the ledger says changed: the reason given to ``--allow-code-change`` by the source's first run
    that gave one. Later runs on a source restate it (each run's own text stays in the ledger)."""
    by_source: dict[str, list] = {}
    for name, run in sorted(read_ledger()["runs"].items(), key=lambda item: item[1]["finished"]):
        by_source.setdefault(run["training_source"], []).append((name, run))
    lines = ["## Training source", "", "The hash of the source that trains and selects (`TRAINING_SOURCE`) each "
             "kept run was made on. A run on another source than the first kept run's was allowed with the "
             "reason given here, as its first run on that source gave it; every run's own reason is in "
             "`ledger.json`.", "", "| source | runs (commit) | what changed |", "|---|---|---|"]
    for source, runs in by_source.items():
        names = ", ".join(f"{name} ({run['commit'][:7]})" for name, run in runs)
        reasons = [run["code_change"] for _, run in runs if run.get("code_change")]
        changes = reasons[0] if reasons else "-"
        if len(set(reasons)) > 1:
            changes += f" ({len(set(reasons)) - 1} later run(s) of this source restate it in other words)"
        lines.append(f"| {source} | {names} | {changes} |")
    return lines + [""]


def report_figure(png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from unidex_bench.specialists.curves import read_progress

    fig, axes = plt.subplots(1, len(OBJECTS), figsize=(6 * len(OBJECTS), 3.6), squeeze=False)
    for ax, obj in zip(axes[0], OBJECTS):
        for i, arm in enumerate(ARMS):
            for seed in SEEDS:
                if not is_kept(obj, seed, arm):
                    continue
                rows = read_progress(kept_dir(obj, seed, arm))
                # windows of 16,000 transitions (10 of the control's updates), so arms of other rollout sizes
                # share the x axis; each window's share of successful episodes
                windows: dict[int, list[dict]] = {}
                for r in rows:
                    if r.get("success_rate") is not None and r.get("episodes"):
                        windows.setdefault(int((r["frames"] - 1) // 16_000), []).append(r)
                frames = [(k + 1) * 16 for k in sorted(windows)]
                success = [sum(r["success_rate"] * r["episodes"] for r in windows[k]) / sum(r["episodes"] for r in windows[k])
                           for k in sorted(windows)]
                ax.plot(frames, success, color=f"C{i}", linestyle="-" if seed == 0 else "--",
                        label=f"{arm} seed {seed}")
        ax.set_title(obj, fontsize=10)
        ax.set_xlabel("thousand transitions")
        ax.set_ylabel("training success (windows of 16,000 transitions)")
        if ax.lines:
            ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def cmd_report(args) -> int:
    from unidex_bench.paths import atomic_write_text

    out = REPO / KEPT
    atomic_write_text(out / "RESULTS.md", "# PPO ablations: results so far\n\n![training success](results.png)\n\n"
                      + report_table())
    report_figure(out / "results.png")
    print((out / "RESULTS.md").read_text())
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train, select and keep the runs not yet kept, in the plan's order")
    run.add_argument("--work", type=Path, default=Path("outputs/ablations"), help="where runs train (untracked)")
    run.add_argument("--objects", nargs="*", default=None, choices=OBJECTS)
    run.add_argument("--max-runs", type=int, default=None, help="stop after this many runs")
    run.add_argument("--workers", type=int, default=2, help="selection's evaluation workers")
    run.add_argument("--allow-code-change", default=None, metavar="REASON")
    run.set_defaults(func=cmd_run)
    status = sub.add_parser("status", help="which runs are kept")
    status.set_defaults(func=cmd_status)
    report = sub.add_parser("report", help="RESULTS.md and results.png from the kept runs")
    report.set_defaults(func=cmd_report)
    args = parser.parse_args()
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
