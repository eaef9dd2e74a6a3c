"""A training run's directory: what a resume must share with the run it continues, and this run's
time budget. The specialists' PPO and the baselines' training both resume by running the same command
on the same directory; both stop at a time budget that is each session's own."""

from __future__ import annotations

import time
from pathlib import Path

from unidex_bench.runs.records import differences


def check_resumable(out: Path, saved: dict, config: dict, what: str = "configuration") -> None:
    """Refuse to continue the run in ``out`` (saved with ``saved``) under another ``config``, naming the
    differences; both are the settings a resume must share (what may change between sessions left out)."""
    if saved != config:
        diffs = differences(saved, config) or [f"{type(saved).__name__} -> {type(config).__name__}"]
        raise ValueError(f"{out} holds a run with another {what}; use another --out, or the same "
                         f"{what} to resume it. Differences: {'; '.join(diffs)}")


class TimeBudget:
    """This session's minutes (None: no budget). A resumed run gets its own budget: a total across
    sessions would stop every resume at once after the first had used it."""

    def __init__(self, minutes: float | None):
        self.minutes = minutes
        self.started = time.monotonic()

    def elapsed_s(self) -> float:
        return time.monotonic() - self.started

    def over(self) -> bool:
        return self.minutes is not None and self.elapsed_s() >= 60.0 * self.minutes
