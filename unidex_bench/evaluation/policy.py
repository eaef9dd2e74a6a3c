"""The policy interface of the evaluator, and the built-in policies.

A policy has a ``name``, the ``obs_mode`` and ``control_mode`` it expects, ``reset()`` before each batch
of episodes, and a batched ``act(obs) -> action`` (numpy, shape (num_envs, action_dim)), so a policy
from any framework can be wrapped (or served remotely, see `remote.py`).

``reset(num_envs, keys)`` gets one random integer key per episode for the policies that sample (seed a
generator with it: the same trial gets the same key when its run is resumed or checked). Keys are not
the trials' seeds and say nothing about which trial an episode is (``protocol.trial_key``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unidex_bench.agents.residual_controller import RESIDUAL_DIM


class Policy:
    name: str = "policy"
    obs_mode: str = "state"
    control_mode: str = "pd_wrist_fingertip_residual"
    action_dim: int = RESIDUAL_DIM

    def reset(self, num_envs: int, keys=None) -> None:
        """Called before each batch of episodes (one per parallel env), with one random key per episode
        (never the trial's seed); None where the caller has none (then draw as if keys were 0 .. n-1)."""

    def act(self, obs) -> np.ndarray:
        raise NotImplementedError

    def metadata(self) -> dict:
        return dict(name=self.name, obs_mode=self.obs_mode, control_mode=self.control_mode, action_dim=self.action_dim)


class ReferenceReplayPolicy(Policy):
    """The zero residual: the robot follows the episode's mapped reference alone."""

    name = "reference_replay"
    obs_mode = "state"

    def reset(self, num_envs: int, keys=None) -> None:
        self._num_envs = num_envs

    def act(self, obs) -> np.ndarray:
        return np.zeros((self._num_envs, RESIDUAL_DIM), dtype=np.float32)


@dataclass
class RandomPolicy(Policy):
    """Uniform residuals in [-1, 1]: the floor of every table."""

    seed: int = 0
    name: str = "random"

    def reset(self, num_envs: int, keys=None) -> None:
        # one generator per env, seeded by its trial's key: outcomes do not depend on how trials are batched
        keys = keys if keys is not None else range(num_envs)
        self._rngs = [np.random.default_rng([self.seed, int(k)]) for k in keys]

    def act(self, obs) -> np.ndarray:
        return np.stack([r.uniform(-1.0, 1.0, size=RESIDUAL_DIM) for r in self._rngs]).astype(np.float32)


BUILTIN = {"reference_replay": ReferenceReplayPolicy, "replay": ReferenceReplayPolicy, "random": RandomPolicy}
