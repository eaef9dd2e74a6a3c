"""Lazy registration of the tasks with gymnasium, so that ``import unidex_bench`` (and the command line's
start-up) does not import torch, SAPIEN and ManiSkill.

``register_lazily()`` puts a placeholder spec for every task id into gymnasium's registry, with the same
time limit, default kwargs and ManiSkill time-limit wrapper as ManiSkill's ``register_env`` gives it. The
first ``gym.make`` of one of them imports the agents and tasks, which register with ManiSkill for real
(replacing the placeholders), and then makes the env through ManiSkill's ``make``, as ManiSkill's own
gymnasium entry point does. ``load()`` does the real registration directly (ManiSkill tools that read
ManiSkill's registry call it first).
"""

from __future__ import annotations

from functools import partial

from unidex_bench.tasks.objects.specs import OBJECTS

GRASP_LIFT_STEPS = 200  # = tasks.grasp_lift.EPISODE_STEPS (a test keeps the two equal)
ROBOT_TABLE_STEPS = 100


def task_ids() -> dict[str, tuple[int, dict]]:
    """Every task id with its time limit and default kwargs."""
    ids = {"UniDexRobotTable-v1": (ROBOT_TABLE_STEPS, {}), "UniDexGraspLift-v1": (GRASP_LIFT_STEPS, {})}
    for object_id in OBJECTS:
        ids[f"UniDexGraspLift-{object_id}-v1"] = (GRASP_LIFT_STEPS, {"object_ids": [object_id]})
    return ids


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


def drop_placeholders(env_ids=None) -> None:
    """Remove the placeholder specs of ``env_ids`` (default: all); a task module calls this for its own ids
    just before ManiSkill registers them for real, which gymnasium would otherwise report as overriding.
    Only its own: a module imported on its own must leave the other tasks' placeholders in place."""
    import gymnasium as gym

    for env_id in env_ids if env_ids is not None else task_ids():
        spec = gym.registry.get(env_id)
        if spec is not None and isinstance(spec.entry_point, partial) and spec.entry_point.func is _make:
            del gym.registry[env_id]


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
        gym.register(env_id, entry_point=partial(_make, env_id), vector_entry_point=partial(_make_vec, env_id),
                     max_episode_steps=steps, disable_env_checker=True, kwargs=dict(kwargs),
                     additional_wrappers=[WrapperSpec("MSTimeLimit",
                                                      entry_point="mani_skill.utils.registration:TimeLimitWrapper",
                                                      kwargs=dict(max_episode_steps=steps))])
