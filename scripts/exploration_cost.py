"""What exploration noise alone costs a residual specialist before it has learned anything.

A specialist's actor starts at the zero residual (its last layer is zeroed), so at update 0 its training
episodes are reference replay plus the exploration noise: actions tanh(std * e), e ~ N(0, 1) each step,
which the residual controller integrates. This scores that policy on the selection trials (training
seeds 700000 + i, never published ones) for each exploration std asked, beside replay itself (std 0),
by reference: a reference the noise alone breaks gives PPO no successful episode to learn from.

    .venv/bin/python scripts/exploration_cost.py --object 021_bleach_cleanser --references synthesized-v3 \
        --task-version 3 --stds 0 0.01 0.02 0.05 --trials 50 --out outputs/exploration_cost
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from unidex_bench.evaluation.policy import RESIDUAL_DIM, RandomPolicy
from unidex_bench.evaluation.results import per_reference
from unidex_bench.evaluation.runner import Simulations, evaluate
from unidex_bench.evaluation.select import SELECTION_BLOCK, selection_trials
from unidex_bench.evaluation.stats import wilson_interval
from unidex_bench.paths import atomic_write_text, command_line
from unidex_bench.runs.identity import evaluation_identity
from unidex_bench.tasks.versions import TASK_VERSION
from unidex_bench.utils.provenance import provenance


@dataclass
class NoisyZeroResidual(RandomPolicy):
    """The untrained specialist's stochastic policy: tanh(std * e) per step, drawn (as ``RandomPolicy``
    draws) from one generator per trial key."""

    std: float = 0.05

    def __post_init__(self):
        self.std = float(self.std)
        self.name = f"zero_residual_noise_{self.std:g}"

    def act(self, obs) -> np.ndarray:
        return np.tanh(self.std * np.stack([r.standard_normal(RESIDUAL_DIM) for r in self._rngs])).astype(np.float32)

    def metadata(self) -> dict:
        return dict(super().metadata(), std=self.std, seed=self.seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--object", required=True)
    parser.add_argument("--references", default=None, help="the reference set (default: the default set)")
    parser.add_argument("--task-version", type=int, default=None)
    parser.add_argument("--stds", type=float, nargs="+", default=[0.0, 0.01, 0.02, 0.05])
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("outputs/exploration_cost"))
    args = parser.parse_args()
    version = TASK_VERSION if args.task_version is None else args.task_version
    trials = selection_trials([args.object], args.trials)
    rows = []
    with Simulations() as simulations:
        for std in args.stds:
            policy = NoisyZeroResidual(std=std)
            label = f"std_{std:g}"
            identity = dict(evaluation_identity(policy, policy.name, [args.object], args.references, version),
                            selection_block=SELECTION_BLOCK)
            recs = evaluate(policy, trials, args.out / "records" / f"{label}.jsonl", workers=args.workers,
                            identity=identity, references=args.references, simulations=simulations,
                            task_version=version)
            k = sum(bool(r["success_once"]) for r in recs.values())
            lo, hi = wilson_interval(k, len(recs))
            refs = per_reference(recs).get(args.object, {})
            rows.append(dict(std=std, successes=k, trials=len(recs), ci=[round(lo, 3), round(hi, 3)],
                             by_reference={str(i): list(c) for i, c in refs.items()}))
            print(f"std {std:<5g} {k}/{len(recs)}  [{100 * lo:.1f}, {100 * hi:.1f}]  by reference "
                  + ", ".join(f"{i}: {s}/{n}" for i, (s, n) in refs.items()))
    result = dict(object=args.object, references=identity["references"], task_version=version,
                  seeds=[SELECTION_BLOCK * 1000, SELECTION_BLOCK * 1000 + args.trials - 1], rows=rows,
                  command=command_line(), **provenance())
    atomic_write_text(args.out / "exploration_cost.json", json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out / 'exploration_cost.json'}")


if __name__ == "__main__":
    main()
