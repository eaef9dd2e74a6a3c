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
