"""Entry-point policies for the Ray tests (imported by the cluster's workers, which have this folder on
their PYTHONPATH)."""

import os
from pathlib import Path

from unidex_bench.evaluation.policy import ReferenceReplayPolicy
from unidex_bench.evaluation.protocol import trial_key

KILL_SEED = 1_000_003_000  # the first trial of the first evaluation seed
# The tests fix the runs' trial-key secret, so that these policies can tell KILL_SEED's trial by its key (a
# policy never sees seeds).
TEST_KEY_SECRET = b"the ray tests' trial-key secret"
KILL_KEY = trial_key(TEST_KEY_SECRET, KILL_SEED)


class DiesOnce(ReferenceReplayPolicy):
    """Reference replay whose process dies at its first step of KILL_SEED's trial, once per marker folder
    (UNIDEX_RAY_TEST_DIR): the retry of the task finds the marker and runs the trial."""

    def reset(self, num_envs, keys=None):
        super().reset(num_envs, keys)
        self._keys = list(keys or [])

    def act(self, obs):
        marker = Path(os.environ["UNIDEX_RAY_TEST_DIR"]) / "died"
        if KILL_KEY in self._keys and not marker.exists():
            marker.touch()
            os._exit(1)
        return super().act(obs)


def dies_once():
    return DiesOnce()


def unpreparable():
    """Fails wherever the cluster runs it (its nodes set UNIDEX_RAY_TEST_NODE), as a checkpoint missing on
    the nodes would."""
    if os.environ.get("UNIDEX_RAY_TEST_NODE") == "1":
        raise RuntimeError("this node cannot prepare the policy")
    return ReferenceReplayPolicy()


class DiesAlways(DiesOnce):
    """Reference replay whose process dies at its first step of KILL_SEED's trial, every time."""

    def act(self, obs):
        if KILL_KEY in self._keys:
            os._exit(1)
        return ReferenceReplayPolicy.act(self, obs)


def dies_always():
    return DiesAlways()


class HangsOnKillSeed(ReferenceReplayPolicy):
    """Reference replay that hangs at its first step of KILL_SEED's trial."""

    def reset(self, num_envs, keys=None):
        super().reset(num_envs, keys)
        self._keys = list(keys or [])

    def act(self, obs):
        if KILL_KEY in self._keys:
            import time

            time.sleep(3600)
        return super().act(obs)


def hangs():
    return HangsOnKillSeed()
