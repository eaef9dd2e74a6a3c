"""Reference replay's joint speeds against the robot's limits, task version 3 against version 4.

Replays the default reference set with a zero residual on training seeds (never evaluation seeds) under
both task versions and measures PhysX's joint velocities at every physics substep. Writes a figure (the
fastest arm joint's speed over time, and each joint's peak as a share of its limit) and the numbers
behind it as JSON:

    .venv/bin/python scripts/replay_joint_speeds.py --out leaderboards/task_versions
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

OBJECT = "005_tomato_soup_can"
SEEDS = (0, 1, 2)  # training seeds


def replay_speeds(task_version: int, object_id: str, seeds) -> dict:
    import gymnasium as gym

    import unidex_bench  # noqa: F401
    from unidex_bench.tasks.joint_speeds import JointSpeedMonitor

    env = gym.make("UniDexGraspLift-v1", object_ids=[object_id], obs_mode="none", task_version=task_version,
                   control_mode="pd_wrist_fingertip_residual", render_backend="none", reward_mode="none",
                   reconfiguration_freq=1)
    episodes = []
    try:
        for seed in seeds:
            env.reset(seed=int(seed))
            monitor = JointSpeedMonitor(env.unwrapped)
            success = False
            for _ in range(200):
                _, _, _, _, info = env.step(np.zeros(18, np.float32))
                success = success or bool(info["success"])
            monitor.detach()
            episodes.append(dict(seed=int(seed), success=success, speeds=np.asarray(monitor.speeds),
                                 free=monitor.free_motion()))
    finally:
        env.close()
    limits = monitor.limits
    all_speeds = np.concatenate([e["speeds"] for e in episodes])
    free = np.concatenate([e["free"] for e in episodes])
    return dict(episodes=episodes, limits=limits, peak_of_limit=(all_speeds.max(0) / limits).tolist(),
                free_peak_of_limit=(all_speeds[free].max(0) / limits).tolist(),
                successes=int(sum(e["success"] for e in episodes)))


def plot(results: dict, path: Path, object_id: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {3: "#d62728", 4: "#1f77b4"}
    fig, (ax_t, ax_j) = plt.subplots(1, 2, figsize=(12, 4.2))
    limits = results[3]["limits"]
    joint = int(np.argmax(results[3]["peak_of_limit"][:7]))  # the arm joint version 3 drives hardest
    # the episode in which version 3 drives that joint fastest, the same seed under both versions
    episode = int(np.argmax([e["speeds"][:, joint].max() for e in results[3]["episodes"]]))
    for version, r in results.items():
        e = r["episodes"][episode]
        t = np.arange(len(e["speeds"])) * 0.01
        ax_t.plot(t, e["speeds"][:, joint], color=colours[version], lw=1.0, label=f"task version {version}")
    ax_t.axhline(limits[joint], color="k", ls="--", lw=1, label=f"Panda limit {limits[joint]:g} rad/s")
    ax_t.set(xlabel="time (s)", ylabel=f"|joint {joint + 1} velocity| (rad/s)", xlim=(0, 6),
             title=f"reference replay, {object_id}, seed {results[3]['episodes'][episode]['seed']}")
    ax_t.legend(frameon=False)
    x = np.arange(7)
    for k, (version, r) in enumerate(results.items()):
        ax_j.bar(x + (k - 0.5) * 0.38, r["peak_of_limit"][:7], 0.38, color=colours[version], label=f"task version {version}")
    ax_j.axhline(1.0, color="k", ls="--", lw=1, label="the joint's limit")
    ax_j.axhline(1.05, color="grey", ls=":", lw=1, label="limit + 5%")
    ax_j.set(xticks=x, xticklabels=[f"J{i + 1}" for i in x], ylabel="peak |velocity| / limit",
             title=f"arm joints' peaks over {len(r['episodes'])} training seeds (PhysX, every substep)")
    ax_j.legend(frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("outputs/task_versions"))
    parser.add_argument("--object", default=OBJECT)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    args = parser.parse_args(argv)
    if any(s >= 10**6 for s in args.seeds):
        raise SystemExit("use training seeds (< 10^6): evaluation seeds are for published evaluations only")
    args.out.mkdir(parents=True, exist_ok=True)
    results = {v: replay_speeds(v, args.object, args.seeds) for v in (3, 4)}
    plot(results, args.out / "replay_joint_speeds.png", args.object)
    summary = {f"task_version_{v}": dict(object_id=args.object, seeds=args.seeds, successes=r["successes"],
                                         peak_of_limit=[round(x, 3) for x in r["peak_of_limit"]],
                                         free_motion_peak_of_limit=[round(x, 3) for x in r["free_peak_of_limit"]])
               for v, r in results.items()}
    from unidex_bench.paths import atomic_write_text
    from unidex_bench.utils.provenance import provenance

    summary["command"] = " ".join([".venv/bin/python scripts/replay_joint_speeds.py", *sys.argv[1:]])
    summary["provenance"] = provenance()

    atomic_write_text(args.out / "replay_joint_speeds.json", json.dumps(summary, indent=1))
    for v, r in results.items():
        arm = np.asarray(r["peak_of_limit"][:7])
        print(f"task version {v}: {r['successes']}/{len(args.seeds)} lifted; arm peak {arm.max():.2f} x limit "
              f"(joint {arm.argmax() + 1}); hand peak in free motion {max(r['free_peak_of_limit'][7:]):.2f} x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
