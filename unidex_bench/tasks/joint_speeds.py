"""PhysX's own joint speeds at every physics substep, against the robot's limits (task version 4's check).

``JointSpeedMonitor(task)`` wraps the task's scene step: after each substep it records the speed of every
joint of the agent (arm joints 1-7, then the hand's 16, the order of ``ROBOT_LIMITS``) as PhysX reports it,
and whether a robot link was in a contact with impulse then. PhysX's velocity of a link in contact carries
its solver's correction, so a speed check judges free motion (``free_motion``) apart from impacts.
"""

from __future__ import annotations

import numpy as np
import torch

from unidex_bench.agents.target_shaping import ROBOT_LIMITS


class JointSpeedMonitor:
    def __init__(self, task):
        agent = task.agent
        self._index = torch.cat([agent.arm_qpos_index, agent.hand_qpos_index]).cpu().numpy()
        self._task, self._step = task, task.scene.step
        self.limits = np.asarray(ROBOT_LIMITS.velocity)
        self.speeds: list[np.ndarray] = []
        self.touching: list[bool] = []
        task.scene.step = self._monitored_step

    def _monitored_step(self):
        self._step()
        task = self._task
        self.speeds.append(np.abs(task.agent.robot.get_qvel()[0].cpu().numpy()[self._index]))
        self.touching.append(any(sum(np.linalg.norm(p.impulse) for p in c.points) > 0
                                 and any("link" in b.entity.name for b in c.bodies)
                                 for c in task.scene.px.get_contacts()))

    def detach(self) -> None:
        self._task.scene.step = self._step

    def of_limit(self) -> np.ndarray:
        """(substeps, 23): each joint's speed as a share of its limit."""
        return np.asarray(self.speeds).reshape(-1, len(self.limits)) / self.limits

    def free_motion(self, settle_substeps: int = 10) -> np.ndarray:
        """(substeps,) True where no robot link touched anything in that substep or the ``settle_substeps``
        before it (a struck finger keeps the impact's speed for a few substeps after the contact ends)."""
        touching = np.asarray(self.touching, dtype=float)
        return ~np.convolve(touching, np.ones(settle_substeps + 1), mode="full")[: len(touching)].astype(bool)
