"""A trained specialist as an evaluator policy: the deterministic residual tanh(loc) of its actor."""

from __future__ import annotations

import numpy as np
import torch

from unidex_bench.evaluation.policy import Policy
from unidex_bench.specialists.networks import Actor


class SpecialistPolicy(Policy):
    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], name: str = "specialist",
                 obs_mode: str = "state", control_mode: str = "pd_wrist_fingertip_residual", training: dict | None = None):
        self.net = Actor(obs_dim, action_dim, hidden)
        self.net.eval()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.name, self.obs_mode, self.control_mode = name, obs_mode, control_mode
        self.training = training or {}

    def act(self, obs) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {x.shape[-1]} features; this specialist expects {self.obs_dim} "
                             "(the flat 'state' observation of UniDexGraspLift)")
        return self.net.deterministic(x).numpy()
