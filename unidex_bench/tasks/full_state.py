"""The grasp-and-lift task's full state: ManiSkill's (actors, articulations) plus the controller's and the
task's own, so that a saved state restores observations, controllers and success counting.

ManiSkill's ``get_state_dict`` holds actors and articulations only, and its ``set_state`` reads only those
from the flat vector, so the controller's IK and residual state and the task's state between steps
(contact measurement, hold counter, initial object position, step count) would be lost; ``FullState``
overrides the three. The flat vector follows ManiSkill's ``flatten_state_dict`` order (helpers below).
"""

from __future__ import annotations

import numpy as np
import torch


class FullState:
    """The saved-state part of the grasp-and-lift task (see the module's docstring)."""

    TASK_STATE = ("tip_forces", "body_force", "hold_steps", "init_obj_pos", "tip_vel")

    def get_state_dict(self):
        """ManiSkill's state (actors, articulations, controller) plus what the task keeps between steps:
        the contact measurement, the hold counter, the initial object position and the step count, so
        that ``set_state_dict`` restores observations (up to the last float32 bit of link poses that PhysX
        recomputes from the joints; the episode's reference comes from its reset seed)."""
        state = super().get_state_dict()
        # every leaf (N, d), as ManiSkill's state leaves are (its trajectory tools index them so)
        state["task"] = {k: getattr(self, k).clone().float().reshape(self.num_envs, -1) for k in self.TASK_STATE}
        state["task"]["elapsed_steps"] = self.elapsed_steps.clone().float().reshape(self.num_envs, 1)
        return state

    def set_state_dict(self, state: dict, env_idx=None):
        state = dict(state)
        task, controller = state.pop("task", None), state.pop("controller", None)
        super().set_state_dict(state, env_idx)
        if controller is not None:
            self.agent.set_controller_state(controller)
        if task is not None:
            as_t = lambda v: torch.as_tensor(np.asarray(v) if not torch.is_tensor(v) else v, device=self.device)
            for k in self.TASK_STATE:
                old = getattr(self, k)
                setattr(self, k, as_t(task[k]).to(old.dtype).reshape(old.shape))
            self._elapsed_steps[:] = as_t(task["elapsed_steps"]).to(self._elapsed_steps.dtype).reshape(-1)

    def set_state(self, state, env_idx=None):
        """The flat state vector of ``get_state()`` restored in full: ManiSkill's ``set_state`` reads only
        actors and articulations from it, so the controller's IK and residual state and the task's state
        (reference progress, hold counter, contacts) would be lost. The vector is split following the
        layout of ``get_state_dict()``, which ``get_state()`` flattens in order."""
        state = torch.as_tensor(np.asarray(state) if not torch.is_tensor(state) else state, device=self.device)
        if state.ndim == 1:
            state = state[None]
        template = self.get_state_dict()
        size = sum(leaf_width(v) for v in state_leaves(template))
        if state.shape[-1] != size:
            raise ValueError(f"state vector has {state.shape[-1]} values; this task's get_state() has {size} "
                             "(was it recorded with another object set or control mode?)")
        self.set_state_dict(unflatten_like(template, state), env_idx)


def state_leaves(d: dict):
    """The leaves of a nested state dict, in the order flatten_state_dict concatenates them."""
    for v in d.values():
        if isinstance(v, dict):
            yield from state_leaves(v)
        else:
            yield v


def leaf_width(v) -> int:
    return 1 if v.ndim == 1 else v.shape[-1]


def unflatten_like(template: dict, flat: torch.Tensor, start: int = 0) -> dict:
    """The nested dict of ``template``'s layout cut from ``flat`` (N, D), as flatten_state_dict orders it."""

    def cut(t: dict) -> dict:
        nonlocal start
        out = {}
        for k, v in t.items():
            if isinstance(v, dict):
                out[k] = cut(v)
                continue
            w = leaf_width(v)
            piece = flat[:, start : start + w]
            out[k] = (piece[:, 0] if v.ndim == 1 else piece).to(v.dtype)
            start += w
        return out

    return cut(template)
