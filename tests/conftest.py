import gymnasium as gym
import numpy as np
import pytest
import torch

import unidex_bench  # noqa: F401  (registers the agent and tasks)



@pytest.fixture(scope="module")
def robot_env():
    env = gym.make("UniDexRobotTable-v1", num_envs=1)
    env.reset(seed=0)
    yield env
    env.close()


def current_target(agent) -> torch.Tensor:
    """The 21-D action that holds the robot where it is now (one env)."""
    return agent.current_target()[0]


def random_qpos(limits: torch.Tensor, gen: np.random.Generator, margin=0.1) -> np.ndarray:
    lo, hi = limits[:, 0].numpy(), limits[:, 1].numpy()
    span = hi - lo
    return gen.uniform(lo + margin * span, hi - margin * span)
