"""Diagnostic, on training seeds only: does a scripted residual rescue the trials of one reference?

A residual specialist corrects its reference with a bounded, integrating residual (eq. residual). When a
specialist never lifts the trials of some reference, this asks whether any correction within the bounds
would: a scripted residual drives the accumulated residual to a fixed offset from the first step (wrist
position in m and rotation in degrees, in the controller's frames), optionally adds ``lift`` m of wrist
height once the reference has risen 2 cm, and optionally moves every fingertip ``squeeze`` m toward the
fingertips' centre once two of them touch. It is evaluated on the trials of ``--block`` (a block of
training seeds, block * 1000 + i, below 10^6) that draw reference ``--reference``.

    .venv/bin/python scripts/residual_offsets.py --object 021_bleach_cleanser --reference 4 \\
        --offset zero=0,0,0 up2=0,0,0.02 up2_lift3_squeeze5=0,0,0.02,0,0,0,0.005,0.03

Each offset is NAME=x,y,z[,roll,pitch,yaw[,squeeze[,lift]]]; records go to --out/<name>.jsonl. This is a
diagnostic of what the residual can reach, not a policy: it reads the reference's own targets.
``--policy NAME=CHECKPOINT`` runs trained policies on the same trials, for comparison.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from unidex_bench.agents.residual_controller import RESIDUAL_DIM, ResidualConfig
from unidex_bench.evaluation.policy import Policy
from unidex_bench.evaluation.protocol import TRAIN_SEED_LIMIT, Trial
from unidex_bench.tasks.grasp_lift import state_slice

LAYOUT = {key: slice(*state_slice("pd_wrist_fingertip_residual", key))
          for key in ("agent/controller/residual_accumulated", "extra/reference", "extra/contact")}


class ScriptedOffset(Policy):
    """Drives the accumulated residual to ``target`` (18,), plus the lift and squeeze described above."""

    name = "scripted_offset"

    def __init__(self, target: np.ndarray, squeeze: float = 0.0, lift: float = 0.0):
        self.target, self.squeeze, self.lift = np.asarray(target, dtype=np.float64), squeeze, lift
        c = ResidualConfig()
        self.per_step = (c.scale() * c.dt).numpy().astype(np.float64)  # the residual's move at |u| = 1

    def reset(self, num_envs, keys=None):
        self.n, self.lowest_wrist = num_envs, None

    def act(self, obs):
        obs = np.asarray(obs, dtype=np.float64).reshape(self.n, -1)
        acc = obs[:, LAYOUT["agent/controller/residual_accumulated"]]
        ref = obs[:, LAYOUT["extra/reference"]][:, :21]
        target = np.broadcast_to(self.target, acc.shape).copy()
        z = ref[:, 2]
        self.lowest_wrist = z.copy() if self.lowest_wrist is None else np.minimum(self.lowest_wrist, z)
        target[:, 2] += self.lift * (z - self.lowest_wrist > 0.02)  # once the reference lifts
        if self.squeeze:
            tips = ref[:, 9:21].reshape(-1, 4, 3)
            inward = tips.mean(1, keepdims=True) - tips
            inward /= np.linalg.norm(inward, axis=-1, keepdims=True) + 1e-9
            touching = obs[:, LAYOUT["extra/contact"]].sum(-1) >= 2
            target[:, 6:] += (self.squeeze * inward * touching[:, None, None]).reshape(self.n, 12)
        return np.clip(0.5 * (target - acc) / self.per_step, -1, 1).astype(np.float32)


def parse_offset(text: str) -> tuple[str, ScriptedOffset]:
    name, sep, values = text.partition("=")
    v = [float(x) for x in values.split(",")] if sep else []
    if not name or not 3 <= len(v) <= 8:
        raise SystemExit(f"--offset {text!r}: write NAME=x,y,z[,roll,pitch,yaw[,squeeze[,lift]]]")
    v += [0.0] * (8 - len(v))
    target = np.zeros(RESIDUAL_DIM)
    target[:3], target[3:6] = v[:3], np.radians(v[3:6])
    return name, ScriptedOffset(target, squeeze=v[6], lift=v[7])


def trials_of_reference(object_id: str, reference: int, block: int, count: int, references: str) -> list[Trial]:
    """The first ``count`` trials of ``block`` whose seed draws ``reference`` (as the evaluator's env does)."""
    import gymnasium as gym

    import unidex_bench  # noqa: F401

    env = gym.make("UniDexGraspLift-v1", object_ids=[object_id], obs_mode="state", reward_mode="none",
                   control_mode="pd_wrist_fingertip_residual", reconfiguration_freq=1, reference=references)
    found = []
    for i in range(1000):
        t = Trial(object_id, block, i)
        env.reset(seed=t.seed)
        if int(env.unwrapped.ref_index[0]) == reference:
            found.append(t)
            if len(found) == count:
                break
    env.close()
    return found


def main() -> None:
    from unidex_bench.evaluation.runner import evaluate
    from unidex_bench.runs.identity import evaluation_identity
    from unidex_bench.utils.provenance import provenance

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", required=True)
    ap.add_argument("--reference", type=int, required=True, help="the reference's index in its set")
    ap.add_argument("--references", default="synthesized-v3", help="the reference set")
    ap.add_argument("--block", type=int, default=701, help="training-seed block (seeds block * 1000 + i)")
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--offset", nargs="*", default=[], metavar="NAME=x,y,z[,...]")
    ap.add_argument("--policy", nargs="*", default=[], metavar="NAME=CHECKPOINT", help="trained policies, e.g. "
                    "u40=outputs/specialists/run/snapshots/update_0040")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("outputs/residual_offsets"))
    args = ap.parse_args()
    if (args.block + 1) * 1000 > TRAIN_SEED_LIMIT:
        raise SystemExit(f"--block {args.block} reaches the evaluation seeds; use a block below {TRAIN_SEED_LIMIT // 1000}")
    trials = trials_of_reference(args.object, args.reference, args.block, args.trials, args.references)
    print(f"{len(trials)} trials of block {args.block} draw reference {args.reference}: {[t.index for t in trials]}")
    from unidex_bench.evaluation.submission import load_policy

    runs = [(*parse_offset(text), text) for text in args.offset]
    for text in args.policy:
        name, sep, spec = text.partition("=")
        if not sep:
            raise SystemExit(f"--policy {text!r}: write NAME=CHECKPOINT")
        runs.append((name, load_policy(spec), spec))
    for name, policy, spec in runs:  # each records file with its identity (the offset, or the checkpoint's sha256)
        identity = evaluation_identity(policy, spec, [args.object], args.references)
        recs = evaluate(policy, trials, args.out / f"{name}.jsonl", workers=args.workers, progress=False,
                        references=args.references, identity=identity)
        lifts = sorted(round(r["max_lift_m"], 3) for r in recs.values())
        print(f"{name}: {sum(r['success_once'] for r in recs.values())}/{len(recs)}  highest lifts {lifts}", flush=True)
    (args.out / "command.json").write_text(json.dumps(dict(vars(args), **provenance()), default=str, indent=1))


if __name__ == "__main__":
    main()
