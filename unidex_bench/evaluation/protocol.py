"""The published evaluation protocol (paper Sec. "Experimental Setup"): per object, 5 evaluation seeds x
100 trials = 500 trials, fixed-length 200-step episodes with terminations ignored, each in a fresh
seeded scene. Trial seeds are EVAL_SEED * 1000 + trial index; training (specialists, data collection)
uses seeds below TRAIN_SEED_LIMIT, so the two never meet.

Protocol version 2 changed the fifth evaluation seed from 5,000,011 to 4,200,013: the old one gave trial
seeds above 2**32 - 1, which the simulator refuses, so no published record ever used it. The first four
are unchanged, and so are the records made with them. Every run file records PROTOCOL_VERSION, and
records of different versions are never pooled.
"""

from __future__ import annotations

from dataclasses import dataclass

PROTOCOL_VERSION = 2
EVAL_SEEDS = (1_000_003, 2_000_003, 3_000_017, 4_000_037, 4_200_013)  # trial seed = EVAL_SEED * 1000 + i
TRIALS_PER_SEED = 100
MAX_TRIALS_PER_SEED = 1000  # trial indices stay below the next evaluation seed's block
TRAIN_SEED_LIMIT = 1_000_000
MAX_SEED = 2**32 - 1  # numpy's RandomState, which ManiSkill seeds each episode with, takes no more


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
    if not 1 <= trials_per_seed <= MAX_TRIALS_PER_SEED:
        raise ValueError(f"trials per seed must be between 1 and {MAX_TRIALS_PER_SEED}, got {trials_per_seed}")
    if not object_ids:
        raise ValueError("no objects to evaluate: name at least one object id")
    return [Trial(o, s, i) for o in object_ids for s in EVAL_SEEDS[:num_seeds] for i in range(trials_per_seed)]


def protocol_info(objects, num_seeds: int, trials_per_seed: int) -> dict:
    """What a run file and a records identity say about the protocol; ``full`` marks the published 5 x 100."""
    return dict(version=PROTOCOL_VERSION, eval_seeds=list(EVAL_SEEDS[:num_seeds]), trials_per_seed=trials_per_seed,
                objects=list(objects), full=num_seeds == len(EVAL_SEEDS) and trials_per_seed == TRIALS_PER_SEED)
