"""A TorchRL environment over the UniDex grasp-and-lift task, for PPO specialists and multi-task RL.

TorchRL ships no ManiSkill wrapper (pytorch/rl#2736), so this is a thin ``EnvBase`` with batch size
``[num_envs]``. On ``physx_cuda`` it holds one ManiSkill env with thousands of sub-scenes and resets the
finished ones in place; on the CPU backend it drives ``num_envs`` one-scene worker processes through
gymnasium's AsyncVectorEnv, as ManiSkill recommends for its CPU backend (measured here: about 1.7x the
throughput of TorchRL's ParallelEnv for the same two workers). Observation: the flat privileged
``state`` ("Privileged observation"); action: the 18-D raw residual u_t of eq. (residual) in [-1, 1];
reward: eq. (reward), normalized. Episodes are the task's 200 control steps; falling off the table
terminates one early, success does not.

PPO on the CPU backend does not step this env: its worker processes build the same one-scene envs
(``_CPUWorker``) and sample their own actions (``rollouts.WorkerRollouts``), which crosses processes once
per rollout instead of twice per step. This env is the GPU backend's, and through TorchRL's collector
the reference loop of ``benchmarks/bench_pipeline.py``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from unidex_bench.agents.residual_controller import RESIDUAL_DIM
from unidex_bench.evaluation.protocol import TRAIN_SEED_LIMIT
from unidex_bench.tasks.grasp_lift import EPISODE_STEPS
from unidex_bench.tasks.versions import TASK_VERSION

CONTROL_MODE = "pd_wrist_fingertip_residual"


def _task_kwargs(domain_randomization, augment_references, reference, reference_weights=None,
                 residual_start_sd=None, task_version=TASK_VERSION):
    # the config holds a list (JSON); the task is typed for a tuple
    return dict(obs_mode="state", control_mode=CONTROL_MODE, reward_mode="normalized_dense",
                domain_randomization=domain_randomization, augment_references=augment_references,
                reference=reference, reference_weights=reference_weights,
                residual_start_sd=None if residual_start_sd is None else tuple(residual_start_sd),
                task_version=int(task_version))


class _CPUWorker:
    """Builds one worker's env (picklable for spawn). Several objects: one drawn per episode."""

    def __init__(self, object_ids, seed, **kwargs):
        self.object_ids, self.seed, self.kwargs = list(object_ids), seed, kwargs

    def __call__(self):
        from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

        import unidex_bench  # noqa: F401  (registers the tasks)

        from threadpoolctl import threadpool_limits

        torch.set_num_threads(1)  # two workers on two cores: no intra-op threads fighting over them
        threadpool_limits(1)  # nor numpy's BLAS threads (the rollout workers' actor runs its products)
        # a fresh scene per episode: domain randomization draws at reconfiguration, and PhysX keeps no
        # contact caches from one episode to the next
        # and no renderer: state observations need none, and without one each scene builds faster
        env = gym.make("UniDexGraspLift-v1", object_ids=self.object_ids[:1], reconfiguration_freq=1,
                       render_backend="none", **_task_kwargs(**self.kwargs))
        # terminations are decided by GraspLiftTorchRLEnv (fail only); the TimeLimit truncates at 200
        return ObjectSampler(CPUGymWrapper(env, ignore_terminations=True), self.object_ids, self.seed)


class ObjectSampler(gym.Wrapper):
    """Draws each episode's object and seed from the worker's own generator (multi-task RL on CPU
    workers). Seeds are drawn explicitly below TRAIN_SEED_LIMIT: left to itself, ManiSkill draws the next
    episode's seed below 2**31, a range that holds the evaluation seeds."""

    def __init__(self, env, object_ids: list[str], seed: int):
        super().__init__(env)
        self.object_ids = object_ids
        self.rng = np.random.default_rng(seed)

    def reset(self, *, seed=None, options=None):
        options = dict(options or {})
        if len(self.object_ids) > 1:
            options["object_id"] = self.object_ids[int(self.rng.integers(len(self.object_ids)))]
        if seed is None:
            seed = int(self.rng.integers(TRAIN_SEED_LIMIT))
        return self.env.reset(seed=seed, options=options)

    @property
    def rng_state(self) -> dict:
        """The generator's state (JSON-able): a resumed training run continues from it."""
        return self.rng.bit_generator.state

    @rng_state.setter
    def rng_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state


def first_seeds(seed: int, num_envs: int) -> np.ndarray:
    """The first episode seeds of ``num_envs`` sub-scenes or workers: consecutive from ``seed``, wrapped
    below TRAIN_SEED_LIMIT (a resumed run's ``seed`` grows with updates x num_envs, which at thousands of
    GPU sub-scenes would reach the evaluation seeds)."""
    return (int(seed) + np.arange(num_envs, dtype=np.int64)) % TRAIN_SEED_LIMIT


def next_seeds(current: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The sub-scenes' episode seeds after a reset of those in ``mask``: new draws below TRAIN_SEED_LIMIT
    there, the current seeds elsewhere."""
    out = np.array(current, dtype=np.int64)
    out[mask] = rng.integers(TRAIN_SEED_LIMIT, size=int(mask.sum()))
    return out


class GraspLiftTorchRLEnv(EnvBase):
    """``object_ids``: one object (a specialist) or several (multi-task RL). Several objects on the CPU
    backend are drawn per episode from the worker's seed; on the GPU backend sub-scene i holds
    ``object_ids[i % len(object_ids)]``."""

    def __init__(self, object_ids: list[str], num_envs: int = 1, sim_backend: str = "physx_cpu", seed: int = 0,
                 domain_randomization: bool = True, augment_references: bool = True, reference=None,
                 reference_weights: dict[str, list[float]] | None = None,
                 residual_start_sd: tuple[float, float, float] | None = None, task_version: int = TASK_VERSION):
        import unidex_bench  # noqa: F401  (registers the tasks)

        self.object_ids = list(object_ids)
        self.gpu = sim_backend != "physx_cpu"
        kwargs = dict(domain_randomization=domain_randomization, augment_references=augment_references,
                      reference=reference, reference_weights=reference_weights, residual_start_sd=residual_start_sd,
                      task_version=task_version)
        if self.gpu:
            self._env = gym.make("UniDexGraspLift-v1", object_ids=self.object_ids, num_envs=num_envs,
                                 sim_backend=sim_backend, **_task_kwargs(**kwargs)).unwrapped
            device = torch.device(self._env.device)
            obs_dim = int(np.prod(self._env.single_observation_space.shape))
        else:
            fns = [_CPUWorker(self.object_ids, seed + i, **kwargs) for i in range(num_envs)]
            vec = gym.vector.AsyncVectorEnv if num_envs > 1 else gym.vector.SyncVectorEnv
            extra = dict(context="spawn") if num_envs > 1 else {}
            self._env = vec(fns, autoreset_mode=gym.vector.AutoresetMode.DISABLED, **extra)
            device = torch.device("cpu")
            obs_dim = int(np.prod(self._env.single_observation_space.shape))
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self._num = num_envs
        self._elapsed = torch.zeros(num_envs, dtype=torch.long)
        b = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*b, obs_dim), device=device),
            success_once=Unbounded(shape=(*b, 1), dtype=torch.bool, device=device),
            shape=b, device=device)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*b, RESIDUAL_DIM), device=device)
        self.reward_spec = Unbounded(shape=(*b, 1), device=device)
        self.done_spec = Composite(
            done=Unbounded(shape=(*b, 1), dtype=torch.bool, device=device),
            terminated=Unbounded(shape=(*b, 1), dtype=torch.bool, device=device),
            truncated=Unbounded(shape=(*b, 1), dtype=torch.bool, device=device),
            shape=b, device=device)
        self._seed = seed
        self._seeded_once = False
        self._gpu_rng = np.random.default_rng(seed)
        self._gpu_seeds = first_seeds(seed, num_envs)
        self._success_once = torch.zeros(num_envs, 1, dtype=torch.bool, device=device)

    # -------------------------------------------------------------- resuming
    def rng_states(self) -> list[dict] | None:
        """Each CPU worker's episode generator state (None on the GPU backend, whose episodes ManiSkill
        seeds itself)."""
        if self.gpu:
            return None
        return list(self._env.get_attr("rng_state"))

    def set_rng_states(self, states: list[dict]) -> None:
        """Continue the workers' generators where a saved run left them: the next episodes are the ones an
        uninterrupted run would have drawn next (the episodes in flight at the save start over)."""
        if self.gpu or states is None:
            return
        if len(states) != self._num:
            raise ValueError(f"saved generator states of {len(states)} workers; this run has {self._num}")
        self._env.set_attr("rng_state", list(states))
        self._seeded_once = True  # the first reset draws from the restored generators, not the initial seeds

    # -------------------------------------------------------------- helpers
    def _obs(self, obs) -> TensorDict:
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(self._num, -1)
        return TensorDict(observation=obs, success_once=self._success_once.clone(), batch_size=self.batch_size,
                          device=self.device)

    # -------------------------------------------------------------- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = None if mask is None or mask.all() else mask.reshape(-1)
        seeds = None
        if not self._seeded_once:  # the first reset seeds every worker; later episodes follow their generators
            seeds = first_seeds(self._seed, self._num).tolist()
            self._seeded_once, mask = True, None
        if self.gpu:
            if mask is not None:
                # explicit seeds below the training limit (left to itself ManiSkill draws them below 2**31);
                # ManiSkill takes the whole list, so the other sub-scenes keep theirs
                self._gpu_seeds = next_seeds(self._gpu_seeds, mask.cpu().numpy(), self._gpu_rng)
                obs, _ = self._env.reset(seed=self._gpu_seeds.tolist(), options={"env_idx": mask.nonzero().reshape(-1)})
            else:
                self._gpu_seeds = np.asarray(seeds if seeds is not None else
                                             next_seeds(self._gpu_seeds, np.ones(self._num, bool), self._gpu_rng))
                obs, _ = self._env.reset(seed=self._gpu_seeds.tolist())
        else:
            options = {} if mask is None else {"reset_mask": mask.cpu().numpy()}
            obs, _ = self._env.reset(seed=seeds, options=options)
        reset = torch.ones(self._num, dtype=torch.bool, device=self.device) if mask is None else mask.to(self.device)
        self._success_once[reset] = False
        self._elapsed[reset.cpu()] = 0
        out = self._obs(obs)
        zeros = torch.zeros((self._num, 1), dtype=torch.bool, device=self.device)
        out.update(dict(done=zeros, terminated=zeros.clone(), truncated=zeros.clone()))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(self._num, RESIDUAL_DIM)
        if not self.gpu:
            action = action.detach().cpu().numpy()
        obs, reward, _, _, info = self._env.step(action)
        as_col = lambda x, dt: torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x, dtype=dt,
                                               device=self.device).reshape(self._num, 1)
        self._elapsed += 1
        self._success_once |= as_col(info["success"], torch.bool)
        terminated = as_col(info["fail"], torch.bool)  # success does not end a training episode
        truncated = (self._elapsed >= EPISODE_STEPS).reshape(-1, 1).to(self.device) & ~terminated
        out = self._obs(obs)
        out.update(dict(reward=as_col(reward, torch.float32), terminated=terminated, truncated=truncated,
                        done=terminated | truncated))
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._seed = int(seed)
            self._seeded_once = False

    def close(self, *, raise_if_closed: bool = True):
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)
