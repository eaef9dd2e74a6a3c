"""The task ids, their time limits and default kwargs, and how a task module finds the lazy placeholders
that ``unidex_bench.registration`` put into gymnasium's registry for them.

Importing this module imports neither ManiSkill nor SAPIEN: the placeholders are registered from it when
``unidex_bench`` is imported, and the task modules use it to drop their own placeholders just before they
register with ManiSkill for real.
"""

from __future__ import annotations

from unidex_bench.objects.specs import OBJECTS

GRASP_LIFT_STEPS = 200  # = tasks.grasp_lift.EPISODE_STEPS (a test keeps the two equal)
ROBOT_TABLE_STEPS = 100
# The attribute that marks a placeholder's entry point (a functools.partial), so that only placeholders
# are ever dropped, never a registration of the same id by ManiSkill or a user.
PLACEHOLDER_MARK = "unidex_bench_placeholder"


def task_ids() -> dict[str, tuple[int, dict]]:
    """Every task id with its time limit and default kwargs."""
    ids = {"UniDexRobotTable-v1": (ROBOT_TABLE_STEPS, {}), "UniDexGraspLift-v1": (GRASP_LIFT_STEPS, {})}
    for object_id in OBJECTS:
        ids[f"UniDexGraspLift-{object_id}-v1"] = (GRASP_LIFT_STEPS, {"object_ids": [object_id]})
    return ids


def is_placeholder(spec) -> bool:
    return bool(getattr(spec.entry_point, PLACEHOLDER_MARK, False))


def drop_placeholders(env_ids=None) -> None:
    """Remove the placeholder specs of ``env_ids`` (default: all); a task module calls this for its own ids
    just before ManiSkill registers them for real, which gymnasium would otherwise report as overriding.
    Only its own: a module imported on its own must leave the other tasks' placeholders in place."""
    import gymnasium as gym

    for env_id in env_ids if env_ids is not None else task_ids():
        spec = gym.registry.get(env_id)
        if spec is not None and is_placeholder(spec):
            del gym.registry[env_id]
