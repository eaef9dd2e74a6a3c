"""ManiSkill tasks of unidex-bench. Importing ``tasks.grasp_lift`` or ``tasks.robot_table_scene``
registers them with ManiSkill (``unidex_bench.registration.load()`` imports both)."""


def __getattr__(name: str):
    if name in ("RobotTableEnv", "UniDexGraspLiftEnv"):
        from unidex_bench.tasks import grasp_lift, robot_table_scene

        return getattr(grasp_lift if name == "UniDexGraspLiftEnv" else robot_table_scene, name)
    raise AttributeError(f"module 'unidex_bench.tasks' has no attribute {name!r}")
