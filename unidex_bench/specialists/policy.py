"""A trained specialist as an evaluator policy: the deterministic residual tanh(loc) of its actor."""

from __future__ import annotations

import numpy as np
import torch

from unidex_bench.evaluation.policy import Policy
from unidex_bench.references.sets import UNRECORDED_REFERENCE_SET
from unidex_bench.specialists.networks import Actor


class SpecialistPolicy(Policy):
    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], name: str = "specialist",
                 obs_mode: str = "state", control_mode: str = "pd_wrist_fingertip_residual", training: dict | None = None,
                 obs_layout: list | None = None, reference_set: dict | None = None):
        check_state_layout(obs_layout, obs_dim, control_mode)
        self.obs_layout = obs_layout
        self.training = training or {}
        if self.training.get("init_log_std_no_contact") is None:
            self.net = Actor(obs_dim, action_dim, hidden)
        else:  # its second exploration scale travels with the weights (the deterministic action ignores it)
            from unidex_bench.tasks.grasp_lift import state_slice

            self.net = Actor(obs_dim, action_dim, hidden, init_log_std_no_contact=0.0,
                             contact_slice=state_slice(control_mode, "extra/contact"))
        self.net.eval()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.name, self.obs_mode, self.control_mode = name, obs_mode, control_mode
        self.reference_set = reference_set  # the identity (id, seed, sha256) of the set it was trained on

    @property
    def trained_reference_set(self) -> str:
        """The reference set (a name or folder) it was trained on: the evaluator's default for it."""
        return self.training.get("references", UNRECORDED_REFERENCE_SET)

    @property
    def trained_task_version(self) -> int | None:
        """The task version it was trained on (None for runs made before training recorded it)."""
        return self.training.get("task_version")

    def metadata(self) -> dict:
        return dict(super().metadata(), obs_layout=self.obs_layout or "unrecorded")

    def act(self, obs) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {x.shape[-1]} features; this specialist expects {self.obs_dim} "
                             "(the flat 'state' observation of UniDexGraspLift)")
        return self.net.deterministic(x).numpy()


def check_state_layout(recorded: list | None, obs_dim: int, control_mode: str) -> None:
    """Refuse a checkpoint whose recorded observation layout (keys and sizes, in order) is not the task's
    ``state`` layout today, naming the first difference. Checkpoints from before layouts were recorded
    are checked by their size alone."""
    from unidex_bench.tasks.grasp_lift import state_layout

    current = state_layout(control_mode)
    if recorded is None:
        size = sum(n for _, n in current)
        if obs_dim != size:
            raise ValueError(f"this specialist takes {obs_dim} observation features; the task's 'state' observation "
                             f"under {control_mode!r} has {size}")
        return
    recorded = [list(x) for x in recorded]
    if recorded != current:
        for i, (a, b) in enumerate(zip(recorded + [None] * len(current), current + [None] * len(recorded))):
            if a != b:
                raise ValueError(f"this specialist was trained on another 'state' layout: entry {i} is {a} in the "
                                 f"checkpoint and {b} in the task now (the task's observation changed since; retrain "
                                 "it, or evaluate it with the version of unidex-bench it was trained with)")
