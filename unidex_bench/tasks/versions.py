"""Task versions (light: the command line reads them without importing the simulator)."""

# The version of what trial outcomes depend on here (task, controllers, success): recorded by every run
# file; records of different versions are never pooled. CHANGELOG.md says what each version changed.
# 2: residual actions are clipped to [-1, 1] before the EMA (version 1 passed them through unbounded).
# 3: the wrist-rotation residual turns the reference's own frame (version 2 added it to absolute Euler
#    angles); the reward tracks the object's orientation too.
# 4: every control mode shapes its joint targets to the Panda's and the Allegro's velocity, acceleration
#    and jerk limits per physics substep (``agents.target_shaping``), as the robot's deployment loop does.
# ``task_version=3`` builds version 3 again (its published numbers stay reproducible); the env ids stay
# ``-v1``: they name the task family, and the version each run file records is what keeps outcomes apart.
TASK_VERSION = 4
SUPPORTED_TASK_VERSIONS = (3, 4)


def task_version_for_policy(policy, requested: int | None = None) -> int:
    """The task version to run ``policy`` on: ``requested`` when given, else the version it was trained on
    (a checkpoint's ``trained_task_version``, where its training recorded one), else TASK_VERSION, as
    the reference set defaults to the trained one. A requested version other than the trained one is
    used, with a warning: a policy scored on another task than it learned is a transfer measurement."""
    import sys

    trained = getattr(policy, "trained_task_version", None)
    if requested is None:
        return int(trained) if trained is not None else TASK_VERSION
    if int(requested) not in SUPPORTED_TASK_VERSIONS:
        raise ValueError(f"task version {requested} is not one this release builds: {SUPPORTED_TASK_VERSIONS}")
    if trained is not None and int(trained) != int(requested):
        print(f"warning: {policy.name} was trained on task version {trained}; running it on version {requested} "
              "as asked", file=sys.stderr)
    return int(requested)
