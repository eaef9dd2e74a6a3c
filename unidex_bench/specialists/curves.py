"""Learning curves like the paper's Fig. 7: success of finished training episodes per policy update."""

from __future__ import annotations

import csv
from pathlib import Path


def smoothed(values: list[float], window: int) -> list[float]:
    out, acc = [], []
    for v in values:
        acc.append(v)
        acc = acc[-window:]
        out.append(sum(acc) / len(acc))
    return out


def plot_learning_curve(csv_paths, png: Path, title: str = "", window: int = 20, reference_line: float | None = None,
                        reference_label: str = ""):
    """One or several progress.csv files (one line each) into a PNG; returns the path. ``reference_line``:
    a success rate (%) drawn across, labelled ``reference_label`` and its value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if isinstance(csv_paths, (str, Path)):
        csv_paths = {Path(csv_paths).parent.name: csv_paths}
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for label, path in csv_paths.items():
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r["success_rate"] not in ("", None)]
        if not rows:
            continue
        x = [int(r["update"]) for r in rows]
        y = [100 * float(r["success_rate"]) for r in rows]
        ax.plot(x, smoothed(y, window), label=label)
    if reference_line is not None:
        ax.axhline(reference_line, ls="--", color="gray", label=f"{reference_label} {reference_line:.1f}%".strip())
    ax.set_xlabel("policy update")
    ax.set_ylabel(f"training success % (mean of {window})")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    handles = ax.get_legend_handles_labels()[0]
    if len(handles) > 3:  # many curves (Fig. 7a's ten objects): beside the axes, where it hides none of them
        fig.set_size_inches(8.5, 3.6)
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    elif handles:
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    png = Path(png)
    fig.savefig(png, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return png
