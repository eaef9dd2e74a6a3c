"""The specialists' reward, eq. (reward) of the paper:

    r_t = w_obj r_obj + w_hand r_hand + w_wrist r_wrist + w_contact ||b_t||_1 + w_penalty (p_col + p_reg)

Tracking terms are exp(-k * error) against the episode's HOI reference at the current step (the object
pose, the mapped wrist pose and the fingertip targets). p_col penalizes fingertip forces above
``max_tip_force`` and robot-body impacts with anything but the hand; p_reg = -a_v ||qdot||_2.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RewardConfig:
    w_obj: float = 1.0
    w_hand: float = 0.5
    w_wrist: float = 0.5
    w_contact: float = 0.1
    w_penalty: float = 0.1
    k_obj: float = 10.0  # 1/m
    k_hand: float = 20.0  # 1/m
    k_wrist: float = 10.0  # 1/m
    k_wrist_rot: float = 1.0  # 1/rad
    a_v: float = 0.05  # joint-velocity regularization
    max_tip_force: float = 30.0  # N
    max_body_force: float = 10.0  # N

    @property
    def max_reward(self) -> float:
        """The reward of perfect tracking with four contacts and no penalty."""
        return self.w_obj + self.w_hand + self.w_wrist + 4 * self.w_contact


def tracking_reward(cfg: RewardConfig, obj_pos, obj_goal, tips, tips_goal, wrist_pos, wrist_goal,
                    wrist_rot_err, contact_bits, tip_forces, body_force, qvel) -> dict[str, torch.Tensor]:
    """All terms (N,) and their weighted sum ``reward``."""
    r_obj = torch.exp(-cfg.k_obj * (obj_pos - obj_goal).norm(dim=-1))
    r_hand = torch.exp(-cfg.k_hand * (tips - tips_goal).norm(dim=-1).mean(-1))
    r_wrist = torch.exp(-cfg.k_wrist * (wrist_pos - wrist_goal).norm(dim=-1) - cfg.k_wrist_rot * wrist_rot_err)
    r_contact = contact_bits.float().sum(-1)
    p_col = -(torch.relu(tip_forces - cfg.max_tip_force).sum(-1) / cfg.max_tip_force
              + torch.relu(body_force - cfg.max_body_force) / cfg.max_body_force)
    p_reg = -cfg.a_v * qvel.norm(dim=-1)
    reward = (cfg.w_obj * r_obj + cfg.w_hand * r_hand + cfg.w_wrist * r_wrist + cfg.w_contact * r_contact
              + cfg.w_penalty * (p_col + p_reg))
    return dict(reward=reward, r_obj=r_obj, r_hand=r_hand, r_wrist=r_wrist, r_contact=r_contact,
                p_col=p_col, p_reg=p_reg)
