"""The rig as a ManiSkill ``BaseRealAgent``, for users who build their own ``Sim2RealEnv`` tasks on this
robot. Joint vectors are in the simulated articulation's order (``SIM_JOINT_ORDER``: arm, then the hand
with its fingers interleaved, as SAPIEN loads the URDF), so ``get_qpos()`` lines up with the simulated
agent's; the depth camera is reported in ManiSkill's camera format.

The deployment loop itself does not go through this class (see ``loop.py`` for why). Nor do this
class's targets go through its safety filter and watchdog: ``set_target_qpos`` streams straight to
the drivers, for users' own loops; deploy policies with the deployment loop.
"""

from __future__ import annotations

import numpy as np
import torch

from mani_skill.agents.base_real_agent import BaseRealAgent

from unidex_bench.agents.panda_allegro import ARM_JOINTS, HAND_JOINTS
from unidex_bench.real.drivers import Rig
from unidex_bench.real.observation import base_to_world

# The simulated articulation's active joints, in order (a test keeps this equal to the simulator's).
SIM_JOINT_ORDER = ARM_JOINTS + [f"joint_{i}.0" for k in range(4) for i in (k, k + 4, k + 8, k + 12)]

CAMERA_NAME = "depth_camera"


class PandaAllegroRealAgent(BaseRealAgent):
    def __init__(self, rig: Rig, reset_speed: float = 0.3):
        super().__init__(sensor_configs={})
        self.rig = rig
        self.reset_speed = float(reset_speed)
        names = ARM_JOINTS + HAND_JOINTS  # the drivers' order
        self._to_sim = np.array([names.index(n) for n in SIM_JOINT_ORDER])
        self._from_sim = np.array([SIM_JOINT_ORDER.index(n) for n in names])
        self._frame = None

    def start(self):
        self.rig.connect()

    def stop(self):
        for device in (self.rig.arm, self.rig.hand):
            if device.is_connected:
                device.hold()
        self.rig.disconnect()

    def _split(self, qpos) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(qpos.cpu() if torch.is_tensor(qpos) else qpos, dtype=np.float64).reshape(-1)
        if q.shape != (len(SIM_JOINT_ORDER),):
            raise ValueError(f"qpos has {q.shape[0]} values; the robot has {len(SIM_JOINT_ORDER)} joints (sim order)")
        q = q[self._from_sim]
        return q[: len(ARM_JOINTS)], q[len(ARM_JOINTS):]

    def set_target_qpos(self, qpos):
        arm, hand = self._split(qpos)
        self.rig.arm.send_target(arm)
        self.rig.hand.send_target(hand)

    def set_target_qvel(self, qvel):
        raise NotImplementedError("the rig takes joint position targets only (the simulator's pd_joint_pos drives)")

    def reset(self, qpos):
        arm, hand = self._split(qpos)
        self.rig.hand.move_to(hand, max_speed=3 * self.reset_speed)
        self.rig.arm.move_to(arm, max_speed=self.reset_speed)

    def _joint(self, attr: str) -> torch.Tensor:
        arm, hand = self.rig.arm.get_state(), self.rig.hand.get_state()
        q = np.concatenate([getattr(arm, attr), getattr(hand, attr)])[self._to_sim]
        return torch.as_tensor(q, dtype=torch.float32)[None]

    def get_qpos(self):
        return self._joint("position")

    def get_qvel(self):
        return self._joint("velocity")

    def capture_sensor_data(self, sensor_names=None):
        self._frame = self.rig.camera.latest()

    def get_sensor_data(self, sensor_names=None):
        """ManiSkill's camera format: depth as int16 millimetres, (1, H, W, 1)."""
        if self._frame is None:
            self.capture_sensor_data()
        mm = np.clip(np.round(self._frame.metres() * 1000.0), 0, np.iinfo(np.int16).max).astype(np.int16)
        return {CAMERA_NAME: {"depth": torch.as_tensor(mm)[None, ..., None]}}

    def get_sensor_params(self, sensor_names=None):
        k = self.rig.camera.intrinsics
        cam_world = base_to_world() @ self.rig.camera_calibration.matrix()
        gl = cam_world @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV (y down, z forward) -> OpenGL (y up, z back)
        return {CAMERA_NAME: dict(intrinsic_cv=torch.as_tensor(k.matrix(), dtype=torch.float32)[None],
                                  extrinsic_cv=torch.as_tensor(np.linalg.inv(cam_world)[:3], dtype=torch.float32)[None],
                                  cam2world_gl=torch.as_tensor(gl, dtype=torch.float32)[None])}
