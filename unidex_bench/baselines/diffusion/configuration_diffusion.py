"""Configuration of the state-based Diffusion Policy baseline (Chi et al. 2023; paper Sec. "Compared
configurations": proprioception, one-hot object id and ground-truth object pose)."""

from __future__ import annotations

from dataclasses import dataclass, field

from unidex_bench.baselines.common import StateInputs


@dataclass
class DiffusionConfig(StateInputs):
    obs_horizon: int = 2
    action_horizon: int = 8  # actions executed per plan
    horizon: int = 16  # predicted; the window starts at the oldest observation step, as in DP
    action_dim: int = 21
    contact: bool = False  # the state inputs plus the 4 contact bits
    down_dims: list[int] = field(default_factory=lambda: [64, 128, 256])  # DP: [256, 512, 1024]
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128  # DP: 256
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True  # to [-1, 1]: actions are min-max scaled to that range
    # deployment: "ddpm" with num_train_timesteps steps (DP's default) or "ddim" with fewer
    inference_scheduler: str = "ddpm"
    num_inference_steps: int = 100

    def __post_init__(self):
        if self.inference_scheduler not in ("ddpm", "ddim"):
            raise ValueError(f"inference_scheduler must be 'ddpm' or 'ddim', got {self.inference_scheduler!r}")
        if self.obs_horizon - 1 + self.action_horizon > self.horizon:
            raise ValueError("obs_horizon - 1 + action_horizon must fit in horizon")
        if self.horizon % (2 ** (len(self.down_dims) - 1)):
            raise ValueError(f"horizon {self.horizon} must be divisible by 2^(len(down_dims) - 1)")
