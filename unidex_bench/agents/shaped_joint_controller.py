"""Joint position control whose targets reach the drives shaped to the robot's limits (task version 4).

``ShapedPDJointPosController`` is ManiSkill's ``PDJointPosController`` with one change: the target a
control step sets is not written to the drives at once but approached over the step's physics substeps
by ``TargetShaper`` (``target_shaping.py``: velocity, acceleration and jerk limits, along the line from
the previous step's target), each substep's shaped
position going to the drive with its shaped velocity as the drive's velocity target where the real robot's controller feeds velocity forward (the Panda's: the
drive's damping then brakes deviations from the shaped motion, not the motion itself). The Allegro's
driver is a PD loop on position targets alone (its damping acts on the measured velocity), so the hand's
drives get shaped positions with a zero velocity target, as on the robot; fed forward, the shaped finger
velocities also loosened grasps (zero-residual replay, training seeds: 11 of 48 lifts against 19 of 48
without, and 24 of 48 unshaped). Every control
mode of the agent is built on it: ManiSkill's joint modes directly, the task-space modes through
``PDWristFingertipController``. With ``shaping=None`` it is ManiSkill's controller (task version 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mani_skill.agents.controllers.pd_joint_pos import PDJointPosController, PDJointPosControllerConfig

from unidex_bench.agents.target_shaping import JointLimits, TargetShaper


@dataclass
class ShapedPDJointPosControllerConfig(PDJointPosControllerConfig):
    shaping: JointLimits | None = None  # limits of this controller's joints, in its joint order; None: unshaped
    # per joint (or one for all): whether its drive gets the shaped velocity as its velocity target
    velocity_feedforward: bool | tuple = True
    controller_cls = None  # set below


class ShapedPDJointPosController(PDJointPosController):
    config: ShapedPDJointPosControllerConfig
    # The sub-scenes the next reset() is for. ManiSkill sets scene._reset_mask back to all ones before it
    # resets controllers, so on a partial reset of a batched (GPU) scene the mask would reset every
    # sub-scene's controller state; the task sets this from its episode initialization instead. None:
    # every sub-scene (a full reset, or a reset to recorded env states).
    pending_reset_idx: torch.Tensor | None = None

    def _initialize_joints(self):
        super()._initialize_joints()
        # The CPU backend's one scene: drive targets go to PhysX's joints directly (ManiSkill's setter
        # converts every joint's value to a tensor and back, ~15 us a joint).
        self._cpu_joints = None if self.scene.gpu_sim_enabled else [j._objs[0] for j in self.joints]
        limits = self.config.shaping
        self.shaper = None
        if limits is not None:
            if len(limits) != len(self.joints):
                raise ValueError(f"shaping limits for {len(limits)} joints given to a controller of {len(self.joints)}")
            dt = 1.0 / (self._control_freq * self._sim_steps)  # the physics substep
            self.shaper = TargetShaper(limits, dt, self.scene.num_envs,
                                       device=self.device if self.scene.gpu_sim_enabled else None)
        feedforward = np.broadcast_to(np.asarray(self.config.velocity_feedforward, bool), (len(self.joints),))
        if limits is not None and feedforward.shape != (len(self.joints),):
            raise ValueError(f"velocity_feedforward needs one flag per joint ({len(self.joints)})")
        # None: no joint's velocity target is written (they stay 0)
        self._feedforward = feedforward.astype(np.float64) if feedforward.any() else None
        self._feedforward_columns = np.flatnonzero(feedforward)
        self._cpu_feedforward_joints = None if self._cpu_joints is None else [
            self._cpu_joints[i] for i in self._feedforward_columns]
        self._requested = None  # the control step's unshaped target
        self._plan: tuple | None = None  # a plan shaped elsewhere for the next control step (``follow_plan``)
        self._substep = 0

    def reset(self):
        super().reset()
        idx, self.pending_reset_idx = self.pending_reset_idx, None
        self.reset_subscenes(idx)

    def reset_subscenes(self, env_idx: torch.Tensor | None) -> None:
        """Start the shaper of sub-scenes ``env_idx`` (None: all) at rest where those robots were reset to."""
        if self.shaper is None:
            return
        q = self.qpos if env_idx is None else self.qpos[env_idx]
        self.shaper.reset(self._shaper_array(q), None if env_idx is None else self._shaper_index(env_idx))
        self._requested, self._plan = None, None
        # the reset rows at rest, the others where their shaping left them (what their drives hold already)
        self._drive(self.shaper.position, self.shaper.velocity)

    def _shaper_array(self, x):
        x = torch.as_tensor(x)
        return x.detach().cpu().double().numpy() if self.shaper.device is None else x.to(self.shaper.device)

    def _shaper_index(self, env_idx):
        return torch.as_tensor(env_idx).cpu().numpy() if self.shaper.device is None else env_idx

    def set_drive_targets(self, targets):
        if self.shaper is None:
            return self._drive(targets, None)
        self._requested = self._shaper_array(targets)
        self._substep = 0

    def follow_plan(self, positions, velocities) -> None:
        """Drive the next control step's substeps through ``positions``/``velocities`` ((substeps, num_envs,
        joints)), a plan the deployment loop's shaper already made (the digital twin replays the loop's
        plan), instead of shaping the step's target here; the shaper then continues from the plan's end."""
        if self.shaper is None:
            raise RuntimeError("follow_plan needs a shaped controller (task version 4 or later)")
        positions, velocities = self._shaper_array(positions), self._shaper_array(velocities)
        if positions.shape[0] != self._sim_steps:
            raise ValueError(f"a plan has one target per physics substep ({self._sim_steps}), got {positions.shape[0]}")
        self._plan = (positions, velocities)

    def before_simulation_step(self):
        super().before_simulation_step()
        if self.shaper is None or self._requested is None:
            return
        if self._plan is not None:
            position, velocity = self._plan[0][self._substep], self._plan[1][self._substep]
            if self._substep == self._sim_steps - 1:
                self.shaper.follow(position, velocity)
                self._plan = None
        else:
            position, velocity = self.shaper.substep(self._requested, self._substep, self._sim_steps)
        self._substep += 1
        self._drive(position, velocity)

    def _drive(self, position, velocity) -> None:
        """Position (and velocity) targets of every sub-scene's drives; velocities only of the joints that
        feed them forward."""
        if velocity is not None and self.shaper is not None and self._feedforward is None:
            velocity = None  # no joint feeds forward: the velocity targets stay 0
        if self._cpu_joints is not None:
            p = np.asarray(position.cpu() if isinstance(position, torch.Tensor) else position, dtype=np.float64)[0]
            for joint, target in zip(self._cpu_joints, p.tolist()):
                joint.set_drive_target(target)
            if velocity is not None:
                v = np.asarray(velocity.cpu() if isinstance(velocity, torch.Tensor) else velocity, dtype=np.float64)[0]
                if self.shaper is None:
                    joints = self._cpu_joints
                else:  # the others' velocity targets are never written: they stay 0
                    joints, v = self._cpu_feedforward_joints, v[self._feedforward_columns]
                for joint, target in zip(joints, v.tolist()):
                    joint.set_drive_velocity_target(target)
            return
        position = torch.as_tensor(position, dtype=torch.float32, device=self.device)
        self.articulation.set_joint_drive_targets(position, self.joints, self.active_joint_indices)
        if velocity is not None:
            velocity = torch.as_tensor(velocity, dtype=torch.float32, device=self.device)
            if self.shaper is not None and not self._feedforward.all():
                velocity = velocity * torch.as_tensor(self._feedforward, dtype=velocity.dtype, device=velocity.device)
            self.articulation.set_joint_drive_velocity_targets(velocity, self.joints, self.active_joint_indices)
        if self.shaper is not None and self.scene.gpu_sim_enabled:
            # the env applies GPU targets once, after set_action; shaped ones change every substep
            self.scene.px.gpu_apply_articulation_target_position()
            self.scene.px.gpu_apply_articulation_target_velocity()

    def get_state(self) -> dict:
        state = super().get_state()
        if self.shaper is not None:
            state.update({f"shaped_{k}": torch.as_tensor(v, dtype=torch.float32) for k, v in self.shaper.get_state().items()})
        return state

    def set_state(self, state: dict):
        super().set_state(state)
        if self.shaper is not None and state is not None and "shaped_position" in state:
            self.shaper.set_state({k: self._shaper_array(state[f"shaped_{k}"])
                                   for k in ("position", "velocity", "acceleration", "held")})
            self._requested, self._plan = None, None


ShapedPDJointPosControllerConfig.controller_cls = ShapedPDJointPosController
