"""The specialists' reward, eq. (reward) of the paper:

    r_t = w_obj r_obj + w_hand r_hand + w_wrist r_wrist + w_contact ||b_t||_1 + w_penalty (p_col + p_reg)

Tracking terms are exp(-k * error) against the episode's HOI reference at the current step: the object's
position and orientation, the mapped wrist's position and orientation, and the fingertip targets. Where a
reference lifts the object less than ``RewardConfig.min_goal_lift``, the goals' lift is raised to it (the
task's ``goals``); the reference the controller follows stays as mapped. p_col penalizes fingertip forces above
``max_tip_force`` and robot-body impacts with anything but the hand; p_reg = -a_v ||qdot||_2.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RewardConfig:
    """The weights of eq. (reward). The paper gives the terms, not their values; these are ours."""

    # omega: the weights of the five terms. Object tracking counts most (lifting the object is the task),
    # hand and wrist tracking half as much (they guide, the residual is there to depart from them), each
    # fingertip contact a tenth, and the penalties a tenth.
    w_obj: float = 1.0
    w_hand: float = 0.5
    w_wrist: float = 0.5
    w_contact: float = 0.1  # per fingertip in contact (the term is ||b_t||_1)
    w_penalty: float = 0.1
    # k: how fast each tracking term falls with its error (exp(-k error)): 1/e at 10 cm of object or wrist
    # error, 5 cm of mean fingertip error, 1 rad (57 deg) of object or wrist rotation error.
    k_obj: float = 10.0  # 1/m
    k_obj_rot: float = 1.0  # 1/rad
    k_hand: float = 20.0  # 1/m
    k_wrist: float = 10.0  # 1/m
    k_wrist_rot: float = 1.0  # 1/rad
    a_v: float = 0.05  # p_reg = -a_v ||qdot||_2 (rad/s), the joint-velocity regularization
    # p_col: forces above these count, relative to them; the real Allegro's fingertips take ~30 N
    max_tip_force: float = 30.0  # N, per fingertip
    max_body_force: float = 10.0  # N, on the robot's links other than the fingertips
    # The goals' least lift (m). A human reference may lift the object less than the task's 0.20 m success
    # line (the synthesized error model draws lifts from 0.18 m), and tracking it exactly then earns the
    # most reward for a failure: the bleach's reference 4 lifts 0.203 m, and a scripted residual that held
    # the bottle tracked it at 0.19-0.198 m. Below this lift, the reference's lift profile is scaled up to it
    # for the object, wrist and fingertip goals: 3 cm above the line for the sag of a heavy object in the
    # grip. None: the goals lift as the reference does (training before this setting).
    min_goal_lift: float | None = 0.23

    @property
    def max_reward(self) -> float:
        """The reward of perfect tracking with four contacts and no penalty."""
        return self.w_obj + self.w_hand + self.w_wrist + 4 * self.w_contact


def tracking_reward(cfg: RewardConfig, obj_pos, obj_goal, obj_rot_err, tips, tips_goal, wrist_pos, wrist_goal,
                    wrist_rot_err, contact_bits, tip_forces, body_force, qvel) -> dict[str, torch.Tensor]:
    """All terms (N,) and their weighted sum ``reward``. Rotation errors are angles (rad)."""
    norm = torch.linalg.vector_norm  # Tensor.norm's dispatch costs more than the norm at these sizes
    r_obj = torch.exp(-cfg.k_obj * norm(obj_pos - obj_goal, dim=-1) - cfg.k_obj_rot * obj_rot_err)
    r_hand = torch.exp(-cfg.k_hand * norm(tips - tips_goal, dim=-1).mean(-1))
    r_wrist = torch.exp(-cfg.k_wrist * norm(wrist_pos - wrist_goal, dim=-1) - cfg.k_wrist_rot * wrist_rot_err)
    r_contact = contact_bits.float().sum(-1)
    p_col = -(torch.relu(tip_forces - cfg.max_tip_force).sum(-1) / cfg.max_tip_force
              + torch.relu(body_force - cfg.max_body_force) / cfg.max_body_force)
    p_reg = -cfg.a_v * norm(qvel, dim=-1)
    reward = (cfg.w_obj * r_obj + cfg.w_hand * r_hand + cfg.w_wrist * r_wrist + cfg.w_contact * r_contact
              + cfg.w_penalty * (p_col + p_reg))
    return dict(reward=reward, r_obj=r_obj, r_hand=r_hand, r_wrist=r_wrist, r_contact=r_contact,
                p_col=p_col, p_reg=p_reg)
