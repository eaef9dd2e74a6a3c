"""Learning curves like the paper's Fig. 7: success of finished training episodes per policy update."""

from __future__ import annotations

import csv
from pathlib import Path

from unidex_bench.runs.logs import read_scalar_table, scalars_dir

# one row per policy update: what PPO logs (``ppo.train``, through TorchRL's logger)
PROGRESS_FIELDS = ["update", "frames", "wall_s", "episodes", "success_rate", "reward_mean", "loss_objective",
                   "loss_critic", "approx_kl", "epochs_run", "action_std",
                   # PPO's diagnostics, logged since they were added (None in older runs)
                   "normalizer_kl", "clip_fraction", "explained_variance",
                   "update_kl", "kl_from_zero_residual", "actor_lr"]
_COUNTS = ("update", "frames", "episodes", "epochs_run")
PROGRESS_CSV = "progress.csv"  # the table runs wrote before the specialists logged through TorchRL


def _number(field: str, value):
    if value in ("", None):
        return None
    return int(float(value)) if field in _COUNTS else float(value)


def read_progress(run: Path) -> list[dict]:
    """A training run's learning curve, one row per update (``PROGRESS_FIELDS``; None where nothing was
    logged, e.g. the success rate of an update in which no episode finished): from the CSV logger's files,
    or from the ``progress.csv`` of a run made before the specialists logged through TorchRL (as the
    published runs of then are). ``run``: the run directory, or its progress.csv."""
    legacy = _legacy_table(run)
    if legacy.is_file():
        with open(legacy, newline="") as f:
            rows = list(csv.DictReader(f))
    else:
        rows = read_scalar_table(run, step_name="update")
    return [{k: _number(k, r.get(k)) for k in PROGRESS_FIELDS} for r in rows]


def has_progress(run: Path) -> bool:
    """Whether ``run`` holds a learning curve ``read_progress`` can read."""
    return _legacy_table(run).is_file() or (scalars_dir(run) / "frames.csv").is_file()  # logged every update


def _legacy_table(run: Path) -> Path:
    """Where ``run`` (a run directory, or its progress.csv) keeps an older run's progress.csv."""
    run = Path(run)
    return run if run.name == PROGRESS_CSV else run / PROGRESS_CSV


def smoothed(values: list[float], window: int) -> list[float]:
    out, acc = [], []
    for v in values:
        acc.append(v)
        acc = acc[-window:]
        out.append(sum(acc) / len(acc))
    return out


def plot_learning_curve(runs, png: Path, title: str = "", window: int = 20, reference_line: float | None = None,
                        reference_label: str = ""):
    """The learning curves of one run or several (``{label: run}``; a run is its directory or its
    progress.csv, one line each) into a PNG; returns the path. ``reference_line``: a success rate (%)
    drawn across, labelled ``reference_label`` and its value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if isinstance(runs, (str, Path)):
        run = Path(runs)
        runs = {(run.parent if run.name == PROGRESS_CSV else run).name: run}
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for label, run in runs.items():
        rows = [r for r in read_progress(run) if r["success_rate"] is not None]
        if not rows:
            continue
        x = [r["update"] for r in rows]
        y = [100 * r["success_rate"] for r in rows]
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
