"""Training logs through TorchRL's logger interface, for every trainer (the PPO specialists and the
distilled baselines): CSV by default, TensorBoard or Weights & Biases when installed, as ManiSkill's
baselines let users choose.

TorchRL's CSV logger writes one file per scalar, ``<run>/logs/scalars/<name>.csv``, a ``step,value`` line
per call, flushed. What TorchRL does not do, and the trainers need, is here: dropping the lines past the
checkpoint a run resumes from (they are logged again), and reading the scalars back as a table (the
learning curves, the reproduction's Fig. 7, the benchmarks). Only the CSV logger's files can be read
back; runs logged to TensorBoard or W&B are read there.
"""

from __future__ import annotations

from pathlib import Path

from unidex_bench.paths import atomic_write_text

LOGGERS = ("csv", "tensorboard", "wandb")
LOG_DIR = "logs"  # TorchRL's experiment folder under the run directory


def training_logger(kind: str, run: Path):
    """A TorchRL logger of ``kind`` writing under ``run/logs``."""
    if kind not in LOGGERS:
        raise ValueError(f"logger {kind!r}: choose one of {', '.join(LOGGERS)}")
    from torchrl.record.loggers import get_logger

    return get_logger(kind, logger_name=str(run), experiment_name=LOG_DIR)


def scalars_dir(run: Path) -> Path:
    return Path(run) / LOG_DIR / "scalars"


def trim_scalars(run: Path, step: int) -> None:
    """Drop the CSV logger's lines past ``step`` (the checkpoint being resumed: they will be logged again)."""
    for f in scalars_dir(run).glob("*.csv"):
        rows = [r for r in f.read_text().splitlines() if r and int(float(r.split(",")[0])) <= step]
        atomic_write_text(f, "".join(r + "\n" for r in rows))


def read_scalar(run: Path, name: str) -> list[tuple[int, float]]:
    """(step, value) of one scalar the CSV logger wrote; [] if it wrote none."""
    f = scalars_dir(run) / f"{name}.csv"
    if not f.is_file():
        return []
    return [(int(float(a)), float(b)) for a, b in (r.split(",") for r in f.read_text().splitlines() if r)]


def read_scalar_table(run: Path, step_name: str = "step") -> list[dict]:
    """Every scalar the CSV logger wrote, one row per step (``step_name``: its column), in step order;
    a scalar not logged at a step is None there."""
    by_step: dict[int, dict] = {}
    names = sorted(f.stem for f in scalars_dir(run).glob("*.csv"))
    for name in names:
        for step, value in read_scalar(run, name):
            by_step.setdefault(step, {})[name] = value
    return [{step_name: step, **{n: values.get(n) for n in names}} for step, values in sorted(by_step.items())]
