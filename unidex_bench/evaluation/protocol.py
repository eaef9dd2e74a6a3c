"""The published evaluation protocol (paper Sec. "Experimental Setup"): per object, 5 evaluation seeds x
100 trials = 500 trials, fixed-length 200-step episodes with terminations ignored, each in a fresh
seeded scene. Trial seeds are EVAL_SEED * 1000 + trial index; training (specialists, data collection)
uses seeds below TRAIN_SEED_LIMIT, so the two never meet.

Protocol version 2 changed the fifth evaluation seed from 5,000,011 to 4,200,013: the old one gave trial
seeds above 2**32 - 1, which the simulator refuses, so no published record ever used it. The first four
are unchanged, and so are the records made with them. Every run file records PROTOCOL_VERSION, and
records of different versions are never pooled.

Protocol version 3: a policy no longer receives its trials' seeds. ``Policy.reset`` gets one random key
per trial (``trial_key``: an HMAC of the seed under a secret the evaluator keeps beside the records and
never sends), for the policies that sample; a policy that recorded what reset receives can no longer
tell which published trial it is in. The scenes, and so the outcomes of deterministic policies, are
those of version 2; stochastic policies (DP, BC-T, random) draw other noise. Private seed sets
(``private_trials``) draw the trial seeds themselves from an organizer's secret: a submission then
cannot have simulated its trials beforehand.
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass, field, replace
from pathlib import Path

PROTOCOL_VERSION = 3
EVAL_SEEDS = (1_000_003, 2_000_003, 3_000_017, 4_000_037, 4_200_013)  # trial seed = EVAL_SEED * 1000 + i
TRIALS_PER_SEED = 100
MAX_TRIALS_PER_SEED = 1000  # trial indices stay below the next evaluation seed's block
TRAIN_SEED_LIMIT = 1_000_000
MAX_SEED = 2**32 - 1  # numpy's RandomState, which ManiSkill seeds each episode with, takes no more
PRIVATE = "private"  # the eval_seed label of a private set's trials (their seeds are not published)
# Seed ranges that are public: the evaluation seeds' trial blocks and the real robot's placement seeds
# (``real.protocol.HARDWARE_SEED_BASE``). A private set's seeds are drawn outside all of them.
PUBLIC_SEED_BLOCKS = tuple((s * 1000, s * 1000 + MAX_TRIALS_PER_SEED) for s in EVAL_SEEDS) + (
    (600_000_000, 601_000_000),)
MIN_PRIVATE_SECRET_BYTES = 16
# The "secret" of records made before protocol version 3, whose policies got the trial seeds as keys: only
# for re-running such records (``verify``), never for a new evaluation.
SEEDS_AS_KEYS = b"protocol <= 2: the trial seed is the policy's key"


def _hmac(secret: bytes, message: str) -> bytes:
    return hmac.new(secret, message.encode(), hashlib.sha256).digest()


def trial_key(secret: bytes, seed: int) -> int:
    """The random key a policy's ``reset`` receives for a trial instead of its seed: 63 bits of an HMAC-SHA256
    of the seed under the run's secret. The same trial gets the same key in every run that shares the
    secret (a resumed run, a check of it); without the secret a key says nothing about its trial."""
    return int.from_bytes(_hmac(secret, f"trial key|{int(seed)}")[:8], "big") >> 1


@dataclass(frozen=True)
class Trial:
    """One trial: an object, a public evaluation seed (or ``PRIVATE``) and an index. ``secret`` is the run's
    trial-key secret (attached by the evaluator); a private trial carries its seed, which is never recorded."""

    object_id: str
    eval_seed: int | str
    index: int
    private_seed: int | None = field(default=None, repr=False)
    secret: bytes = field(default=b"", repr=False, compare=False)

    @property
    def seed(self) -> int:
        return self.private_seed if self.private_seed is not None else self.eval_seed * 1000 + self.index

    @property
    def key(self) -> str:
        return f"{self.object_id}/{self.eval_seed}/{self.index}"

    @property
    def policy_key(self) -> int:
        """What the policy's reset receives for this trial (``trial_key``)."""
        if not self.secret:
            raise ValueError(f"trial {self.key} has no trial-key secret: the evaluator attaches one before it runs")
        return self.seed if self.secret == SEEDS_AS_KEYS else trial_key(self.secret, self.seed)

    def seed_record(self) -> dict:
        """How the records name the trial's seed: the seed itself with the object's placement it draws (dx,
        dy in m from the nominal place, yaw in rad: what success is binned by), or for a private trial a
        keyed digest only: its placement with its reference index would let a submission simulate the
        trial offline should the organizer reuse the set."""
        if self.private_seed is None:
            from unidex_bench.tasks.grasp_lift import placement_from_seed

            if not 0 <= self.seed < 2**32:  # no scene is drawn from it (the trial fails as a simulation error)
                return dict(seed=self.seed)
            dx, dy, yaw = placement_from_seed(self.seed)
            return dict(seed=self.seed, placement=dict(dx_m=round(dx, 5), dy_m=round(dy, 5), yaw_rad=round(yaw, 5)))
        return dict(seed_digest=_hmac(self.secret, f"seed digest|{self.seed}").hex()[:32])


def with_secret(trials, secret: bytes) -> list[Trial]:
    """``trials`` with ``secret`` as the trial-key secret of those that have none yet."""
    return [t if t.secret else replace(t, secret=secret) for t in trials]


def load_private_secret(path) -> bytes:
    """An organizer's secret for a private seed set: the bytes of ``path`` (keep it out of every repository)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no private seed-set secret {path}: create one with `python -c \"import secrets; "
                                f"print(secrets.token_hex(32))\" > {path}` and keep it out of every repository")
    secret = path.read_bytes().strip()
    if len(secret) < MIN_PRIVATE_SECRET_BYTES:
        raise ValueError(f"the private seed-set secret {path} has {len(secret)} bytes; use at least "
                         f"{MIN_PRIVATE_SECRET_BYTES} random ones (e.g. secrets.token_hex(32))")
    return secret


def private_seed_set_id(secret: bytes) -> str:
    """How run files and identities name a private set: a fingerprint of its secret, not the secret."""
    return f"{PRIVATE}:{hashlib.sha256(b'seed set|' + secret).hexdigest()[:16]}"


def _private_seed(secret: bytes, object_id: str, index: int) -> int:
    for attempt in range(1000):
        h = int.from_bytes(_hmac(secret, f"seed|{object_id}|{index}|{attempt}")[:8], "big")
        seed = TRAIN_SEED_LIMIT + h % (MAX_SEED + 1 - TRAIN_SEED_LIMIT)
        if not any(low <= seed < high for low, high in PUBLIC_SEED_BLOCKS):
            return seed
    raise RuntimeError("no private seed outside the public blocks in 1000 draws")  # (1 - 1e-3)^1000: never


def private_trials(object_ids, secret: bytes, trials_per_object: int) -> list[Trial]:
    """A private set's trials: per object, ``trials_per_object`` seeds drawn from the secret (an HMAC of the
    object and the trial index) in [TRAIN_SEED_LIMIT, 2**32) outside every public block. The trial-key
    secret is derived from the same secret, so the organizer can re-run any trial."""
    if not object_ids:
        raise ValueError("no objects to evaluate: name at least one object id")
    if trials_per_object < 1:
        raise ValueError(f"a private set needs at least one trial per object, got {trials_per_object}")
    key_secret = _hmac(secret, "trial keys")
    return [Trial(o, PRIVATE, i, private_seed=_private_seed(secret, o, i), secret=key_secret)
            for o in object_ids for i in range(trials_per_object)]


def trials(object_ids, num_seeds: int = len(EVAL_SEEDS), trials_per_seed: int = TRIALS_PER_SEED) -> list[Trial]:
    if not 1 <= num_seeds <= len(EVAL_SEEDS):
        raise ValueError(f"num_seeds must be between 1 and {len(EVAL_SEEDS)}, got {num_seeds}")
    if not 1 <= trials_per_seed <= MAX_TRIALS_PER_SEED:
        raise ValueError(f"trials per seed must be between 1 and {MAX_TRIALS_PER_SEED}, got {trials_per_seed}")
    if not object_ids:
        raise ValueError("no objects to evaluate: name at least one object id")
    return [Trial(o, s, i) for o in object_ids for s in EVAL_SEEDS[:num_seeds] for i in range(trials_per_seed)]


def protocol_info(objects, num_seeds: int, trials_per_seed: int, seed_set: str = "public") -> dict:
    """What a run file and a records identity say about the protocol; ``full`` marks the published 5 x 100
    (on a private set: as many trials per object, from the set named by ``seed_set``)."""
    info = dict(version=PROTOCOL_VERSION, eval_seeds=list(EVAL_SEEDS[:num_seeds]), trials_per_seed=trials_per_seed,
                objects=list(objects), full=num_seeds == len(EVAL_SEEDS) and trials_per_seed == TRIALS_PER_SEED)
    if seed_set != "public":
        info.update(eval_seeds=[], seed_set=seed_set)
    return info
