"""ManiSkill tasks of unidex-bench, registered on import."""

from unidex_bench.tasks.robot_table_scene import RobotTableEnv  # noqa: F401
from unidex_bench.tasks.grasp_lift import UniDexGraspLiftEnv  # noqa: F401,E402
