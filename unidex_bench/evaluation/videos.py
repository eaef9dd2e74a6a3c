"""Videos of evaluation trials through ManiSkill's ``RecordEpisode``: the first K trials per object are
run again, one at a time, in a rendering env with the trial's seed (a fresh seeded scene, as in the
evaluator), and written as ``<object>_<trial seed>_<success|failure mode>.mp4``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unidex_bench.evaluation.protocol import with_secret


def record_videos(policy, trials, out_dir: Path, per_object: int, references=None) -> list[Path]:
    """``trials`` carry their run's trial-key secret (``evaluate`` attaches it), so that a stochastic policy
    draws in its videos what it drew in its records; trials without one get a fresh secret."""
    import secrets

    import gymnasium as gym
    import torch
    from tqdm import tqdm

    from mani_skill.utils import common
    from mani_skill.utils.wrappers.record import RecordEpisode

    import unidex_bench  # noqa: F401
    from unidex_bench.evaluation.runner import EpisodeOutcome
    from unidex_bench.tasks.grasp_lift import EPISODE_STEPS

    out_dir = Path(out_dir)
    trials = with_secret(trials, secrets.token_bytes(32))
    chosen: dict[str, list] = {}
    for t in trials:
        if len(chosen.setdefault(t.object_id, [])) < per_object:
            chosen[t.object_id].append(t)
    written = []
    for object_id, group in chosen.items():
        env = gym.make("UniDexGraspLift-v1", object_ids=[object_id], obs_mode=policy.obs_mode,
                       control_mode=policy.control_mode, reconfiguration_freq=1, reward_mode="none",
                       render_mode="rgb_array", reference=references)
        env = RecordEpisode(env, str(out_dir), save_trajectory=False, save_on_reset=False, video_fps=20,
                            record_reward=False)
        try:
            for t in tqdm(group, desc=f"videos {object_id}"):
                obs, _ = env.reset(seed=t.seed)
                policy.reset(1, [t.policy_key])  # the run's keys (videos and records draw alike), not the seed
                outcome = EpisodeOutcome(1)
                for _ in range(EPISODE_STEPS):
                    action = np.asarray(policy.act(common.to_numpy(obs)), dtype=np.float32)
                    obs, _, _, _, info = env.step(torch.as_tensor(action))
                    outcome.update(common.to_numpy(info))
                record = outcome.records([None])[0]
                trial = t.seed if t.private_seed is None else f"private_{t.index}"  # a private seed is never written
                name = f"{object_id}_{trial}_{'success' if record['success_once'] else record['failure']}"
                env.flush_video(name=name)
                written.append(out_dir / f"{name}.mp4")
        finally:
            env.close()
    return written
