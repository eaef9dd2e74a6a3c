"""A training run's directory: what a resume must share with the run it continues, this run's time
budget, and which code trained which steps. The specialists' PPO and the baselines' training both resume
by running the same command on the same directory; both stop at a time budget that is each session's
own, and both record one provenance segment per session."""

from __future__ import annotations

import time
from pathlib import Path

from unidex_bench.runs.records import differences
from unidex_bench.utils.provenance import provenance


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


def training_segments(saved: list | None, start: int) -> list[dict]:
    """A run's provenance, one segment per training session: ``saved`` (the segments of the run being
    resumed, None for a fresh one or a state written before segments were recorded) and this session's,
    from step ``start`` (a PPO update, a baseline's optimizer step): its commit, whether the tree
    differed from it and the sha256 of that difference, and the CPU model. A resumed run may span commits
    and machines; each step is trained by the segment with the last ``from_step`` at or before it."""
    segments = list(saved or [])
    if start > 0 and not segments:
        segments = [dict(from_step=0, code_commit="unrecorded")]
    here = provenance()
    segments.append(dict(from_step=start, code_commit=here["code_commit"], code_dirty=here["code_dirty"],
                         code_diff_sha256=here["code_diff_sha256"], cpu=here["cpu"]))
    return segments
