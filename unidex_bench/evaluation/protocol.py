"""The published evaluation protocol (paper Sec. "Experimental Setup"): per object, 5 evaluation seeds x
100 trials = 500 trials, fixed-length 200-step episodes with terminations ignored, each in a fresh
seeded scene. Trial seeds are EVAL_SEED * 1000 + trial index; training (specialists, data collection)
uses seeds below TRAIN_SEED_LIMIT, so the two never meet.
"""

from __future__ import annotations

from dataclasses import dataclass

EVAL_SEEDS = (1_000_003, 2_000_003, 3_000_017, 4_000_037, 5_000_011)  # trial seed = EVAL_SEED * 1000 + i
TRIALS_PER_SEED = 100
TRAIN_SEED_LIMIT = 1_000_000


@dataclass(frozen=True)
class Trial:
    object_id: str
    eval_seed: int
    index: int

    @property
    def seed(self) -> int:
        return self.eval_seed * 1000 + self.index

    @property
    def key(self) -> str:
        return f"{self.object_id}/{self.eval_seed}/{self.index}"


def trials(object_ids, num_seeds: int = len(EVAL_SEEDS), trials_per_seed: int = TRIALS_PER_SEED) -> list[Trial]:
    if not 1 <= num_seeds <= len(EVAL_SEEDS):
        raise ValueError(f"num_seeds must be between 1 and {len(EVAL_SEEDS)}, got {num_seeds}")
    return [Trial(o, s, i) for o in object_ids for s in EVAL_SEEDS[:num_seeds] for i in range(trials_per_seed)]
