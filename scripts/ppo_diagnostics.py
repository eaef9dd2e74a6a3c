"""PPO's diagnostics of one or more specialist runs, side by side: a figure and a table by windows of
updates.

For each run (a run directory whose logs/scalars the trainer wrote): training success and mean reward per
step (what falls back when PPO falls back), the update's own KL (``approx_kl``) against the KL by which
the observation normalizer's update alone moved the policy (``normalizer_kl``), the critic's explained
variance and the clipped fraction. Runs logged before these diagnostics existed show only the first two.

    .venv/bin/python scripts/ppo_diagnostics.py outputs/specialists/run_a outputs/specialists/run_b \
        --labels a b --window 10 --out outputs/diagnostics
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from unidex_bench.paths import atomic_write_text
from unidex_bench.specialists.curves import read_progress

PANELS = (("success_rate", "training success"), ("reward_mean", "reward per step"),
          ("kl", "KL per update (log)"), ("explained_variance", "critic's explained variance"),
          ("clip_fraction", "clipped fraction"))


def windows(rows: list[dict], field: str, window: int) -> list[tuple[int, int, float | None]]:
    """(first update, last update, mean of ``field`` over the rows that logged it) per window of updates."""
    out = []
    for i in range(0, len(rows), window):
        part = rows[i:i + window]
        values = [r[field] for r in part if r.get(field) is not None and math.isfinite(r[field])]
        out.append((part[0]["update"], part[-1]["update"], sum(values) / len(values) if values else None))
    return out


def table(runs: dict[str, list[dict]], window: int) -> str:
    fields = ("success_rate", "reward_mean", "approx_kl", "normalizer_kl", "explained_variance", "clip_fraction")
    lines = ["| run | updates | " + " | ".join(fields) + " |", "|---" * (len(fields) + 2) + "|"]
    for label, rows in runs.items():
        columns = [windows(rows, f, window) for f in fields]
        for k, (first, last, _) in enumerate(columns[0]):
            cells = ["—" if col[k][2] is None else f"{col[k][2]:.3g}" for col in columns]
            lines.append(f"| {label} | {first}-{last} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure(runs: dict[str, list[dict]], window: int, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(4 * len(PANELS), 3.2))
    for (field, title), ax in zip(PANELS, axes):
        for label, rows in runs.items():
            if field == "kl":
                for name, style in (("approx_kl", "-"), ("normalizer_kl", ":")):
                    points = [((a + b) / 2, v) for a, b, v in windows(rows, name, window) if v is not None and v > 0]
                    if points:
                        ax.plot(*zip(*points), style, label=f"{label}: {name}")
                ax.set_yscale("log")
            else:
                points = [((a + b) / 2, v) for a, b, v in windows(rows, field, window) if v is not None]
                if points:
                    ax.plot(*zip(*points), label=label)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("update")
        ax.legend(fontsize=7)
    fig.suptitle(f"means over windows of {window} updates")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="specialist run directories")
    parser.add_argument("--labels", nargs="*", default=None, help="one label a run (default: the folder names)")
    parser.add_argument("--window", type=int, default=10, help="updates a window averages")
    parser.add_argument("--out", type=Path, default=Path("outputs/ppo_diagnostics"))
    args = parser.parse_args()
    labels = args.labels or [r.name for r in args.runs]
    if len(labels) != len(args.runs):
        raise SystemExit(f"{len(labels)} labels for {len(args.runs)} runs: give one label a run")
    runs = {label: read_progress(run) for label, run in zip(labels, args.runs)}
    for label, rows in runs.items():
        if not rows:
            raise SystemExit(f"{label}: no learning curve in its logs/scalars (is it a specialist run directory?)")
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "diagnostics.md", table(runs, args.window))
    figure(runs, args.window, args.out / "diagnostics.png")
    print((args.out / "diagnostics.md").read_text())
    print(f"wrote {args.out / 'diagnostics.md'} and {args.out / 'diagnostics.png'}")


if __name__ == "__main__":
    main()
