"""Lazy registration of the tasks with gymnasium, so that ``import unidex_bench`` (and the command line's
start-up) does not import torch, SAPIEN and ManiSkill.

``register_lazily()`` puts a placeholder spec for every task id into gymnasium's registry, with the same
time limit, default kwargs and ManiSkill time-limit wrapper as ManiSkill's ``register_env`` gives it. The
first ``gym.make`` of one of them imports the agents and tasks, which register with ManiSkill for real
(replacing the placeholders), and then makes the env through ManiSkill's ``make``, as ManiSkill's own
gymnasium entry point does. ``load()`` does the real registration directly (ManiSkill tools that read
ManiSkill's registry call it first). The ids, and how a task module drops its placeholders, are in
``tasks.ids``: this module sits above the tasks it registers, and they never import it.
"""

from __future__ import annotations

from functools import partial

from unidex_bench.tasks.ids import PLACEHOLDER_MARK, task_ids

_loaded = False


def load() -> None:
    """Import the agents and tasks: they register with ManiSkill and gymnasium (replacing the placeholders)."""
    global _loaded
    if _loaded:
        return
    import unidex_bench.agents  # noqa: F401
    import unidex_bench.tasks.grasp_lift  # noqa: F401
    import unidex_bench.tasks.robot_table_scene  # noqa: F401

    _loaded = True


def _make(env_id: str, **kwargs):
    load()
    from mani_skill.utils.registration import make

    return make(env_id, **kwargs)


def _make_vec(env_id: str, **kwargs):
    load()
    from mani_skill.utils.registration import make_vec

    return make_vec(env_id, **kwargs)


def register_lazily() -> None:
    import gymnasium as gym
    from gymnasium.envs.registration import WrapperSpec

    for env_id, (steps, kwargs) in task_ids().items():
        if env_id in gym.registry:
            continue
        entry_point = partial(_make, env_id)
        setattr(entry_point, PLACEHOLDER_MARK, True)  # what tasks.ids.drop_placeholders looks for
        gym.register(env_id, entry_point=entry_point, vector_entry_point=partial(_make_vec, env_id),
                     max_episode_steps=steps, disable_env_checker=True, kwargs=dict(kwargs),
                     additional_wrappers=[WrapperSpec("MSTimeLimit",
                                                      entry_point="mani_skill.utils.registration:TimeLimitWrapper",
                                                      kwargs=dict(max_episode_steps=steps))])
