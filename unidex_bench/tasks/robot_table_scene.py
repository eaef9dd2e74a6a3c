"""``UniDexRobotTable-v1``: the ``panda_allegro`` robot at its fixed base on ManiSkill's table, nothing else.

The scene every grasp-and-lift task builds on, and the one the robot tests and `bench_robot.py` use.
Physics: 100 Hz simulation, 20 Hz control (the paper's 20 Hz target rate, dt = 0.05 s), and a contact
offset of 5 mm instead of ManiSkill's 2 cm: contact pairs between the many small finger shapes are
what makes dexterous scenes slow on a CPU, and 5 mm is still far above the per-substep travel of
anything in the scene (< 1 mm at 0.1 m/s and 100 Hz). Measured by benchmarks/bench_physics.py (the
scripted top grasp on the 10 seen objects x 2 seeds): 12/20 lifted and held at both 5 mm and 20 mm,
with the same objects succeeding, and 164 vs 123 control steps/s (1.33x).
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding as gym_seeding
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.types import GPUMemoryConfig, SceneConfig, SimConfig

from unidex_bench.agents.panda_allegro import ROBOT_BASE_POSE, PandaAllegro
from unidex_bench.agents.target_shaping import shaping_limits
from unidex_bench.tasks.ids import drop_placeholders
from unidex_bench.tasks.versions import SUPPORTED_TASK_VERSIONS, TASK_VERSION

SIM_FREQ, CONTROL_FREQ = 100, 20
CONTACT_OFFSET = 0.005
GC_EVERY = 25


def unidex_sim_config(num_envs: int = 1) -> SimConfig:
    return SimConfig(
        sim_freq=SIM_FREQ,
        control_freq=CONTROL_FREQ,
        scene_config=SceneConfig(contact_offset=CONTACT_OFFSET, solver_position_iterations=15),
        gpu_memory_config=GPUMemoryConfig(
            max_rigid_contact_count=num_envs * 1024 * 4, max_rigid_patch_count=num_envs * 1024
        ),
    )


drop_placeholders(["UniDexRobotTable-v1"])  # the lazy placeholder of this id (see unidex_bench.tasks.ids)


@register_env("UniDexRobotTable-v1", max_episode_steps=100)
class RobotTableEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["panda_allegro"]
    agent: PandaAllegro

    def __init__(self, *args, robot_uids="panda_allegro", task_version: int = TASK_VERSION, **kwargs):
        if task_version not in SUPPORTED_TASK_VERSIONS:
            raise ValueError(f"task_version {task_version!r} is not one this release builds; choose one of "
                             f"{SUPPORTED_TASK_VERSIONS} (CHANGELOG.md says what each changed)")
        self.task_version = int(task_version)
        kwargs.setdefault("control_mode", "pd_wrist_fingertip_target")
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def reset(self, seed=None, options=None):
        # ManiSkill seeds its own episode RNGs; also seed gymnasium's np_random so gymnasium's tools
        # (its env checker among them) see a seeded env.
        if seed is not None:
            first = int(np.asarray(seed).reshape(-1)[0])
            self._np_random, self._np_random_seed = gym_seeding.np_random(first)
        return super().reset(seed=seed, options=options)

    def _clear(self):
        """ManiSkill's _clear, with its gc.collect() (there to free GPU memory) run only every
        GC_EVERY-th time on the CPU backend: with a fresh scene per evaluation trial it cost 0.16 s of
        each 1.3 s trial, and reference counting frees the old scene anyway."""
        self._clear_count = getattr(self, "_clear_count", 0) + 1
        if self.scene is None or self.gpu_sim_enabled or self._clear_count % GC_EVERY == 0:
            return super()._clear()
        self._close_viewer()
        self.agent = None
        self._sensors = dict()
        self._human_render_cameras = dict()
        self.scene = None
        self._hidden_objects = []

    @property
    def _default_sim_config(self):
        return unidex_sim_config(self.num_envs)

    @property
    def _default_sensor_configs(self):
        return []

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.45, -0.55, 0.55], [-0.08, 0.0, 0.18])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 100)

    def _load_agent(self, options: dict):
        # the agent class of this task version: its controllers shape targets from version 4 on
        agent_cls = PandaAllegro.with_target_shaping(shaping_limits() if self.task_version >= 4 else None)
        uids, self.robot_uids = self.robot_uids, agent_cls
        try:
            super()._load_agent(options, ROBOT_BASE_POSE)
        finally:
            self.robot_uids = uids

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self)
        self.table_scene.build()
        self.agent.contact_sensor.watch([self.table_scene.table, self.table_scene.ground])

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        # the controller resets after this, under a reset mask ManiSkill has set back to all sub-scenes:
        # tell it which ones this reset is for
        controller = self.agent.controller
        for c in getattr(controller, "controllers", {}).values() or [controller]:
            if hasattr(c, "pending_reset_idx"):
                c.pending_reset_idx = env_idx
        self.table_scene.initialize(env_idx)
        # TableSceneBuilder skips robots whose uid contains "allegro": place ours here.
        keyframe = self.agent.keyframes["rest"]
        qpos = np.zeros(len(self.agent.robot.get_active_joints()))
        names = [j.name for j in self.agent.robot.get_active_joints()]
        for name, value in zip(self.agent.arm_joint_names + self.agent.hand_joint_names, keyframe.qpos):
            qpos[names.index(name)] = value
        qpos = torch.as_tensor(qpos, dtype=torch.float32, device=self.device).repeat(len(env_idx), 1)
        self.agent.reset(qpos)
        self.agent.robot.set_pose(ROBOT_BASE_POSE)

    def evaluate(self):
        return {}

    def _get_obs_extra(self, info: dict):
        return {}

    def compute_dense_reward(self, obs, action, info):
        return torch.zeros(self.num_envs, device=self.device)

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info)
