import gymnasium as gym
import numpy as np
import pytest
import torch

import unidex_bench  # noqa: F401  (registers the agent and tasks)

# The modules that take longest (minutes: the reproduction's stages end to end), collected first, so
# that under `pytest -n 2 --dist loadfile` (`make test`) one worker starts them while the other takes the
# rest, instead of one starting them last and running on alone.
SLOWEST_MODULES = ("test_reproduction.py",)


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: item.path.name not in SLOWEST_MODULES)  # stable: the order is otherwise kept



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
