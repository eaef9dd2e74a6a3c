"""Where PPO's transitions come from: worker processes that each own an env and a copy of the actor and
return whole rollouts (the CPU backend), or TorchRL's ``Collector`` over ``GraspLiftTorchRLEnv`` (ManiSkill's
GPU simulation, whose thousands of sub-scenes step as one batch next to the policy).

Why the CPU backend has its own loop: through the collector, every control step crossed processes twice
(actions out, observations back) and ran the policy and TensorDict plumbing in the main process while
the workers waited: about half of each update's time (profile in ``benchmarks/bench_pipeline.py``). A
worker that samples its own actions from the actor (one thread, its forward in numpy: ``ActorInference``)
crosses once per rollout, so the two workers step their simulations back to back. The batch it returns has
the keys, shapes and episode semantics the collector's had: [envs, time], episodes of 200 control steps
that carry over from one rollout to the next, reset on fail or time limit, the ``success_once`` flag
before and after each step. Actions are drawn from the same tanh-Gaussian (``TanhNormal``); each worker
draws from its own torch generator, seeded from the run's seed and saved for resuming with its episode
generator.
"""

from __future__ import annotations

import base64
import os
import traceback

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.modules.distributions.continuous import SafeTanhTransform

from unidex_bench.agents.residual_controller import RESIDUAL_DIM
from unidex_bench.specialists.env import EPISODE_STEPS, GraspLiftTorchRLEnv, _CPUWorker, first_seeds
from unidex_bench.specialists.networks import Actor, ActorInference
from unidex_bench.utils.processes import preloaded_context, take_environment


def _worker_main(conn, make_env: _CPUWorker, first_seed: int, action_seed: int, environ: dict) -> None:
    """One worker: reports its observation size once built, then answers ("rollout", actor_spec, weights,
    steps), ("get_rng",), ("set_rng", state) and ("close",) on ``conn``; every answer is ("ok", payload),
    or ("error", traceback) for an exception, which the main process re-raises naming the worker."""
    take_environment(environ)  # forked from the fork server: its variables, not the trainer's
    try:
        env = make_env()  # sets one torch thread: the two workers own the two cores
        torch.manual_seed(action_seed)
        obs_dim = int(np.prod(env.observation_space.shape))
        conn.send(("ok", obs_dim))
    except Exception:  # noqa: BLE001 (the main process names the worker and re-raises)
        conn.send(("error", traceback.format_exc()))
        return
    task, object_ids = env.unwrapped, list(make_env.object_ids)
    actor, obs, success_once, elapsed, episode = None, None, False, 0, (0, 0)
    reset_seed = first_seed  # the first episode's seed; afterwards the worker's episode generator draws
    while True:
        msg = conn.recv()
        try:
            if msg[0] == "close":
                env.close()
                conn.send(("ok", None))
                return
            if msg[0] == "get_rng":
                conn.send(("ok", dict(episodes=env.rng_state, actions=_encode(torch.get_rng_state()))))
            elif msg[0] == "set_rng":
                state = msg[1]
                if "episodes" in state:
                    env.rng_state = state["episodes"]
                    torch.set_rng_state(_decode(state["actions"]))
                else:  # saved by the collector loop: the episode generator only (actions continue seeded)
                    env.rng_state = state
                reset_seed, obs = None, None  # the next episode is drawn from the restored generator
                conn.send(("ok", None))
            elif msg[0] == "rollout":  # (a curriculum's reference weights, when given, apply from the next reset)
                _, actor_spec, weights, steps, *reference_weights = msg
                if reference_weights and reference_weights[0] is not None:
                    task.set_reference_weights(reference_weights[0])
                if actor is None:
                    with torch.random.fork_rng(devices=[]):  # its initial weights are overwritten: draw nothing
                        actor = Actor(**actor_spec)
                actor.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
                policy = ActorInference(actor)  # the forward in numpy (its docstring says why)
                out = {k: [] for k in ("observation", "success_once", "action", "next_observation", "reward",
                                       "terminated", "truncated", "next_success_once", "object_index",
                                       "reference_index")}
                for _ in range(steps):
                    if obs is None:
                        obs, _ = env.reset(seed=reset_seed)
                        reset_seed, success_once, elapsed = None, False, 0
                        episode = (object_ids.index(task.object_specs[0].object_id), int(task.ref_index[0]))
                    x = np.asarray(obs, dtype=np.float32).reshape(-1)
                    action = sample_tanh_normal(*policy(x))[0]
                    next_obs, reward, _, _, info = env.step(action.numpy())
                    elapsed += 1
                    out["observation"].append(x)
                    out["success_once"].append(success_once)
                    success_once = success_once or bool(info["success"])
                    terminated = bool(info["fail"])  # success does not end a training episode
                    truncated = elapsed >= EPISODE_STEPS and not terminated
                    out["action"].append(action.numpy())
                    out["next_observation"].append(np.asarray(next_obs, dtype=np.float32).reshape(-1))
                    out["reward"].append(float(reward))
                    out["terminated"].append(terminated)
                    out["truncated"].append(truncated)
                    out["next_success_once"].append(success_once)
                    out["object_index"].append(episode[0])  # which of object_ids, which reference of its set
                    out["reference_index"].append(episode[1])
                    obs = None if terminated or truncated else next_obs
                conn.send(("ok", {k: np.asarray(v) for k, v in out.items()}))
            else:
                raise ValueError(f"unknown command {msg[0]!r}")
        except Exception:  # noqa: BLE001
            conn.send(("error", traceback.format_exc()))


_SQUASH = SafeTanhTransform()  # TanhNormal's transform on [-1, 1] (no affine part at these bounds)


def sample_tanh_normal(loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """A draw of ``TanhNormal(loc, scale, low=-1, high=1).sample()``: the same normal draw from the same
    generator, squashed by the same transform (the same bits, tested), without building the distribution
    objects each control step (~0.3 ms, a twentieth of the step)."""
    loc, scale = torch.broadcast_tensors(loc, scale)
    return _SQUASH(torch.normal(loc, scale))


def _encode(state: torch.Tensor) -> str:
    return base64.b64encode(state.numpy().tobytes()).decode()


def _decode(text: str) -> torch.Tensor:
    return torch.frombuffer(bytearray(base64.b64decode(text)), dtype=torch.uint8)


class WorkerRollouts:
    """``num_envs`` worker processes, worker i with one env seeded ``seed + i`` and actions seeded
    ``seed + i`` in torch. ``collect(actor_net, steps)`` returns one batch [num_envs, steps]. The workers
    fork from a server that has imported this module once (``preloaded_context``): a short run, a sweep's
    or a fine-tuning's next run, starts its workers in milliseconds, not seconds each."""

    def __init__(self, object_ids: list[str], num_envs: int, seed: int, **env_kwargs):
        ctx = preloaded_context(["unidex_bench.specialists.rollouts"])
        self._conns, self._procs = [], []
        self.num_envs = num_envs
        seeds = first_seeds(seed, num_envs)
        try:
            for i in range(num_envs):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker_main, daemon=True, name=f"ppo-rollout-{i}",
                                   args=(child, _CPUWorker(object_ids, seed + i, **env_kwargs), int(seeds[i]), seed + i,
                                         dict(os.environ)))
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
            dims = self._gather()
        except BaseException:
            self.close()
            raise
        self.obs_dim = dims[0]
        self.action_dim = RESIDUAL_DIM
        self.device = torch.device("cpu")
        self.action_spec = Bounded(-1.0, 1.0, shape=(num_envs, RESIDUAL_DIM))
        self.is_closed = False

    def _gather(self) -> list:
        results = []
        for i, conn in enumerate(self._conns):
            try:
                status, payload = conn.recv()
            except EOFError:
                self._procs[i].join(timeout=5)
                raise RuntimeError(f"PPO rollout worker {i} died (exit code {self._procs[i].exitcode}); "
                                   "its env could not be built or stepped") from None
            if status == "error":
                raise RuntimeError(f"PPO rollout worker {i} failed:\n{payload}")
            results.append(payload)
        return results

    def _ask(self, *msgs) -> list:
        for conn, msg in zip(self._conns, msgs):
            conn.send(msg)
        return self._gather()

    def collect(self, actor_net, steps: int, reference_weights: dict[str, list[float]] | None = None) -> TensorDict:
        """``reference_weights``: the workers' reference weights from their next episodes on (a curriculum;
        None: unchanged). Each step carries its episode's ``object_index`` and ``reference_index``."""
        spec = actor_net.spec
        weights = {k: v.detach().cpu().numpy() for k, v in actor_net.state_dict().items()}
        parts = self._ask(*[("rollout", spec, weights, steps, reference_weights)] * self.num_envs)
        stack = lambda key, dtype: torch.as_tensor(np.stack([p[key] for p in parts]), dtype=dtype)
        col = lambda key, dtype: stack(key, dtype).unsqueeze(-1)
        terminated, truncated = col("terminated", torch.bool), col("truncated", torch.bool)
        false = torch.zeros_like(terminated)
        return TensorDict(
            observation=stack("observation", torch.float32), success_once=col("success_once", torch.bool),
            action=stack("action", torch.float32), done=false, terminated=false.clone(), truncated=false.clone(),
            object_index=stack("object_index", torch.long), reference_index=stack("reference_index", torch.long),
            next=TensorDict(observation=stack("next_observation", torch.float32), reward=col("reward", torch.float32),
                            terminated=terminated, truncated=truncated, done=terminated | truncated,
                            success_once=col("next_success_once", torch.bool), batch_size=(self.num_envs, steps)),
            batch_size=(self.num_envs, steps))

    def rng_states(self) -> list[dict]:
        """Each worker's episode generator and action generator (JSON-able)."""
        return self._ask(*[("get_rng",)] * self.num_envs)

    def set_rng_states(self, states: list[dict]) -> None:
        """Continue where a saved run left them: the next episodes and actions are the ones an uninterrupted
        run would have drawn (the episodes in flight at the save start over). States saved by the collector
        loop hold the episode generators only."""
        if len(states) != self.num_envs:
            raise ValueError(f"saved generator states of {len(states)} workers; this run has {self.num_envs}")
        self._ask(*[("set_rng", s) for s in states])

    def close(self) -> None:
        for conn, proc in zip(self._conns, self._procs):
            try:
                if proc.is_alive():
                    conn.send(("close",))
                    conn.recv()
            except (EOFError, BrokenPipeError, OSError):
                pass
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []
        self.is_closed = True


class CollectorRollouts:
    """TorchRL's ``Collector`` over ``GraspLiftTorchRLEnv``: the GPU backend's path (and, on CPU workers,
    the loop before worker rollouts, which ``benchmarks/bench_pipeline.py`` keeps as its reference)."""

    def __init__(self, env: GraspLiftTorchRLEnv):
        self.env = env
        self.num_envs = env.batch_size[0]
        self.obs_dim = env.observation_spec["observation"].shape[-1]
        self.action_dim = env.action_spec.shape[-1]
        self.action_spec, self.device = env.action_spec, env.device
        self._collector, self._batches, self._steps = None, None, None

    @property
    def is_closed(self) -> bool:
        return self.env.is_closed

    def bind(self, actor, steps: int) -> None:
        """The collector steps ``actor`` (the ProbabilisticActor around the actor network) itself, so its
        weights are always the current ones."""
        from torchrl.collectors import Collector

        self._collector = Collector(self.env, actor, frames_per_batch=self.num_envs * steps, total_frames=-1,
                                    auto_register_policy_transforms=False)
        self._batches, self._steps = iter(self._collector), steps

    def collect(self, actor_net, steps: int) -> TensorDict:
        if self._collector is None or steps != self._steps:
            raise RuntimeError(f"CollectorRollouts.bind(actor, {steps}) first")
        return next(self._batches)

    def rng_states(self):
        return self.env.rng_states()

    def set_rng_states(self, states) -> None:
        # worker rollouts save each worker's episode and action generators: the episodes' are the env's
        self.env.set_rng_states(None if states is None else [s.get("episodes", s) for s in states])

    def close(self) -> None:
        if self._collector is not None:
            self._collector.shutdown()
        if not self.env.is_closed:
            self.env.close()
