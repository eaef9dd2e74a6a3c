"""Can the shaped arm follow the default references? How far the version-4 shaper's target falls behind
the reference's own IK target, per object, on training seeds.

Replays the default reference set with a zero residual (task version 4) on training seeds (never
evaluation seeds). At every control step it reads the controller's unshaped joint target (the IK solution
of the reference frame) and the shaper's target for the arm's seven joints, and records:
- ``lag_rad``: the largest arm-joint gap between the two (how far the shaped arm is behind the reference);
- ``saturated``: whether an arm joint's shaped velocity is at its limit (the reference asks for more).
Per episode it reports the lag and saturation before the first contact (the approach from the start
pose) and from the first contact on (the grasp and lift, where a lagging arm would close the hand in the
wrong place), and whether the replay succeeded. Writes ``<out>/reference_tracking.json`` and ``.md``:

    .venv/bin/python scripts/reference_tracking.py --out leaderboards/task_versions/reference_tracking
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SEEDS = tuple(range(6))  # training seeds


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def track(object_id: str, seeds, steps: int = 200) -> list[dict]:
    import gymnasium as gym

    import unidex_bench  # noqa: F401
    from unidex_bench.agents.shaped_joint_controller import ShapedPDJointPosController

    env = gym.make("UniDexGraspLift-v1", object_ids=[object_id], obs_mode="none", task_version=4,
                   control_mode="pd_wrist_fingertip_residual", render_backend="none", reward_mode="none",
                   reconfiguration_freq=1)
    episodes = []
    try:
        for seed in seeds:
            env.reset(seed=int(seed))
            controller = env.unwrapped.agent.controller
            assert isinstance(controller, ShapedPDJointPosController), type(controller)
            limit = np.asarray(controller.shaper.limits.velocity[:7])
            lag, saturated, contact, success, reference = [], [], None, False, None
            for t in range(steps):
                _, _, _, _, info = env.step(np.zeros(18, np.float32))
                requested = _np(controller._requested).reshape(-1)[:7]
                shaped = _np(controller.shaper.position).reshape(-1)[:7]
                velocity = _np(controller.shaper.velocity).reshape(-1)[:7]
                lag.append(float(np.abs(requested - shaped).max()))
                saturated.append(bool((np.abs(velocity) >= 0.99 * limit).any()))
                if contact is None and int(np.asarray(info["num_contacts"]).reshape(-1)[0]) > 0:
                    contact = t
                success = success or bool(np.asarray(info["success"]).reshape(-1)[0])
                if reference is None and "reference_index" in info:
                    reference = int(np.asarray(info["reference_index"]).reshape(-1)[0])
            lag, saturated = np.asarray(lag), np.asarray(saturated)
            c = contact if contact is not None else steps
            episodes.append(dict(object_id=object_id, seed=int(seed), reference=reference, success=success,
                                 first_contact_step=contact,
                                 approach_max_lag_rad=round(float(lag[:c].max()), 4) if c else 0.0,
                                 approach_saturated_steps=int(saturated[:c].sum()),
                                 grasp_max_lag_rad=round(float(lag[c:].max()), 4) if c < steps else None,
                                 grasp_saturated_steps=int(saturated[c:].sum()),
                                 lag_at_contact_rad=round(float(lag[c]), 4) if c < steps else None))
    finally:
        env.close()
    return episodes


def main(argv=None) -> int:
    from tqdm import tqdm

    from unidex_bench.objects.specs import SEEN_OBJECTS
    from unidex_bench.paths import atomic_write_text
    from unidex_bench.references.sets import DEFAULT_REFERENCE_SET
    from unidex_bench.utils.provenance import provenance

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("outputs/reference_tracking"))
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    args = parser.parse_args(argv)
    rows = [e for o in tqdm(SEEN_OBJECTS, desc="objects") for e in track(o, args.seeds)]
    atomic_write_text(args.out / "reference_tracking.json",
                      json.dumps(dict(command=" ".join(sys.argv), **provenance(), task_version=4,
                                      references=DEFAULT_REFERENCE_SET, seeds=args.seeds, episodes=rows), indent=1))
    lines = ["| object | episodes | lifted | approach: max lag (rad) | approach: saturated steps | from first contact: "
             "max lag (rad) | from first contact: saturated steps |", "|---|---|---|---|---|---|---|"]
    for o in SEEN_OBJECTS:
        mine = [r for r in rows if r["object_id"] == o]
        grasp = [r["grasp_max_lag_rad"] for r in mine if r["grasp_max_lag_rad"] is not None]
        lines.append(f"| {o} | {len(mine)} | {sum(r['success'] for r in mine)} | "
                     f"{max(r['approach_max_lag_rad'] for r in mine):.3f} | "
                     f"{sum(r['approach_saturated_steps'] for r in mine)} | "
                     f"{(max(grasp) if grasp else float('nan')):.3f} | {sum(r['grasp_saturated_steps'] for r in mine)} |")
    atomic_write_text(args.out / "reference_tracking.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
