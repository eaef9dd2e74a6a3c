"""Which reference each episode follows, and the tracking goals the reward reads from it (paper Sec.
"Object-Specific Residual RL": the residual policy tracks a human-like reference moved to the object's
placement).

``ReferenceTracking`` is the grasp-and-lift task's part that owns the references: at each reset a
reference of the sub-scene's object is drawn from the episode seed (uniformly, or by training's
reference weights), aligned to the placement (``references.align``), and its per-step goals tabulated
once; each step reads one row. The task (``grasp_lift.UniDexGraspLiftEnv``) provides
``_reference_pools``, ``object_specs``, ``reward_config``, ``augment_references``, ``agent`` and the
ManiSkill state (``num_envs``, ``device``, ``elapsed_steps``, ``_batched_episode_rng``).
"""

from __future__ import annotations

import numpy as np
import torch

from unidex_bench.references.align import align_to_placement, augment
from unidex_bench.utils.rotations import matrix_to_quaternion, quaternion_to_matrix, rotation_6d_to_matrix


class ReferenceTracking:
    def _check_reference_weights(self, weights: dict[str, list[float]]) -> dict[str, np.ndarray]:
        out = {}
        for object_id, w in weights.items():
            if object_id not in self._reference_pools:
                raise ValueError(f"reference_weights names {object_id!r}, which this task does not hold "
                                 f"(its objects: {sorted(self._reference_pools)})")
            w = np.asarray(w, dtype=np.float64)
            n = len(self._reference_pools[object_id])
            if w.shape != (n,) or (w < 0).any() or not w.sum() > 0:
                raise ValueError(f"reference_weights[{object_id!r}] must be {n} non-negative weights (one per "
                                 f"reference of its set), not all zero; got {w.tolist()}")
            out[object_id] = np.cumsum(w) / w.sum()
        return out

    def set_reference_weights(self, weights: dict[str, list[float]]) -> None:
        """Training's reference weights from the next reset on (a curriculum that moves during training:
        ``specialists.curriculum``); an object not built yet has its pool read now."""
        for object_id in weights:
            if object_id not in self._reference_pools:
                self._reference_pools[object_id] = self.reference_set.pool(object_id, self._reference_seed)
        self.reference_weights = self._check_reference_weights(weights)

    def _choose_references(self, env_idx: torch.Tensor, obj_pos: torch.Tensor, yaw: torch.Tensor) -> None:
        """Per reset sub-scene: a reference of its object, drawn from the seed, moved to the placement."""
        n, specs = self.num_envs, [self.object_specs[i % len(self.object_specs)] for i in range(self.num_envs)]
        horizon = max(len(r) for s in specs for r in self._reference_pools[s.object_id])
        if not hasattr(self, "ref_actions") or self.ref_actions.shape[:2] != (n, horizon):
            self.ref_actions = torch.zeros(n, horizon, 21, device=self.device)
            self.ref_object_pos = torch.zeros(n, horizon, 3, device=self.device)
            self.ref_object_quat = torch.zeros(n, horizon, 4, device=self.device)
            self.ref_index = torch.zeros(n, dtype=torch.long, device=self.device)
            self.goal_lift_raise = torch.zeros(n, horizon, device=self.device)
        picks = self._batched_episode_rng[env_idx].randint(0, 2**31, size=())
        for j, i in enumerate(env_idx.tolist()):
            pool = self._reference_pools[specs[i].object_id]
            pick = int(np.asarray(picks).reshape(-1)[j])
            cdf = self.reference_weights.get(specs[i].object_id)
            # training's reference weights (a curriculum); uniform otherwise, as evaluations draw
            k = pick % len(pool) if cdf is None else min(int(np.searchsorted(cdf, pick / 2**31, side="right")), len(pool) - 1)
            ref = align_to_placement(pool[k], obj_pos[j].cpu().numpy(), float(yaw[j]))
            if self.augment_references:  # after alignment: the reference is then off the object a little
                ref = augment(ref, np.random.default_rng(pick))
            actions = ref.robot_actions().to(self.device)
            pad = horizon - len(actions)  # shorter references hold their last frame
            self.ref_actions[i] = torch.cat([actions, actions[-1:].expand(pad, -1)])
            pos = torch.as_tensor(ref.object_pose[:, :3], dtype=torch.float32, device=self.device)
            self.ref_object_pos[i] = torch.cat([pos, pos[-1:].expand(pad, -1)])
            quat = torch.as_tensor(ref.object_pose[:, 3:], dtype=torch.float32, device=self.device)
            self.ref_object_quat[i] = torch.cat([quat, quat[-1:].expand(pad, -1)])
            self.ref_index[i] = k
            self.goal_lift_raise[i] = self._goal_lift_raise(self.ref_object_pos[i, :, 2])
        self._update_goal_table(env_idx)
        if hasattr(self.agent.controller, "attach_reference"):
            self.agent.controller.attach_reference(self.reference_targets)

    def _goal_lift_raise(self, ref_object_z: torch.Tensor) -> torch.Tensor:
        """(horizon,) how far the reward's goals rise above one reference's, per step: a reference that lifts
        the object less than ``RewardConfig.min_goal_lift`` has its lift profile scaled up to that lift."""
        lift = ref_object_z - ref_object_z[0]
        least, final = self.reward_config.min_goal_lift, float(lift[-1])
        if least is None or final >= least or final <= 0.01:  # lifts enough, or lifts nothing to scale
            return torch.zeros_like(lift)
        return lift.clamp(min=0.0) * (least / final - 1.0)

    def _ref_step(self) -> torch.Tensor:
        return self.elapsed_steps.clamp(max=self.ref_actions.shape[1] - 1).long()

    def reference_targets(self) -> torch.Tensor:
        """(N, 21) the mapped reference's robot targets at the current control step."""
        return self.ref_actions[torch.arange(self.num_envs, device=self.device), self._ref_step()]

    def _update_goal_table(self, env_idx: torch.Tensor) -> None:
        """Every step's tracking goals (N, horizon, ...) of the reset sub-scenes' references, computed once
        per reset: the reward reads one row a step instead of converting rotations each step. Only the
        reset rows are computed (a batched GPU scene resets a few sub-scenes at a time)."""
        target = self.ref_actions[env_idx]
        b, horizon = target.shape[:2]
        R = rotation_6d_to_matrix(target[..., 3:9])
        up = torch.zeros(b, horizon, 3, device=self.device)
        up[..., 2] = self.goal_lift_raise[env_idx]
        wrist = target[..., :3] + up
        tips = target[..., 9:].reshape(b, horizon, 4, 3) @ R.transpose(-1, -2) + wrist[..., None, :]
        rows = dict(obj=self.ref_object_pos[env_idx] + up, obj_quat=self.ref_object_quat[env_idx], wrist=wrist,
                    wrist_rot=R, wrist_quat=matrix_to_quaternion(R), tips=tips)
        table = getattr(self, "_goal_table", None)
        if table is None or table["obj"].shape[:2] != (self.num_envs, horizon):
            self._goal_table = table = {k: torch.zeros((self.num_envs, *v.shape[1:]), device=self.device)
                                        for k, v in rows.items()}
        for k, v in rows.items():
            table[k][env_idx] = v

    def goals(self) -> dict[str, torch.Tensor]:
        """The reward's tracking goals: the reference's object pose, wrist pose and fingertips now,
        raised where the reference lifts less than ``RewardConfig.min_goal_lift`` (the hand carries the
        object, so all three rise alike)."""
        g = self._goals_now()
        return dict(obj=g["obj"], obj_rot=quaternion_to_matrix(g["obj_quat"]), wrist=g["wrist"], wrist_rot=g["wrist_rot"],
                    tips=g["tips"])

    def _goals_now(self) -> dict[str, torch.Tensor]:
        rows, step = torch.arange(self.num_envs, device=self.device), self._ref_step()
        return {k: v[rows, step] for k, v in self._goal_table.items()}
