"""PPO training of residual specialists and of the multi-task RL baseline with TorchRL
(paper Sec. "Object-Specific Residual RL"; Fig. 7).

The loop is CleanRL-shaped: collect ``frames_per_batch`` transitions (``rollouts``: worker processes that
own an env and a copy of the actor on the CPU backend, TorchRL's collector on the GPU one), compute
GAE advantages, run ``epochs`` x ``minibatches`` steps of ClipPPOLoss, log the update's scalars
through TorchRL's logger, checkpoint every ``save_every`` updates. A run directory holds

    config.json + model.safetensors   the actor: a checkpoint the evaluator loads (``architecture: specialist``)
    snapshots/update_NNNN/            copies of it every ``snapshot_every`` updates
    trainer_state.safetensors         actor, critic, optimizer and counters, for resuming
    logs/scalars/*.csv                TorchRL's CSV logger, one file per scalar of ``PROGRESS_FIELDS``
                                      (``curves.read_progress`` reads them as one table; ``--logger
                                      tensorboard`` or ``wandb`` log there instead)
    learning_curve.png                the learning curve (success of finished training episodes)

Running the same command again on the same directory resumes from the last checkpoint.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from unidex_bench.paths import atomic_write_text, file_sha256
from unidex_bench.references.pool import reference_set_info
from unidex_bench.references.sets import UNRECORDED_REFERENCE_SET
from unidex_bench.runs.logs import scalars_dir, training_logger, trim_scalars
from unidex_bench.runs.run_dir import TimeBudget, check_resumable, training_segments
from unidex_bench.specialists.checkpoint import load_trainer_state, save_policy, save_trainer_state
from unidex_bench.specialists.config import SpecialistConfig
from unidex_bench.specialists.curriculum import ReferenceCurriculum, reference_counts
from unidex_bench.specialists.curves import PROGRESS_CSV, PROGRESS_FIELDS, plot_learning_curve, read_progress
from unidex_bench.specialists.env import CONTROL_MODE, GraspLiftTorchRLEnv
from unidex_bench.specialists.networks import Actor, Critic
from unidex_bench.specialists.rollouts import CollectorRollouts, WorkerRollouts
from unidex_bench.tasks.grasp_lift import state_slice
from unidex_bench.utils.provenance import versions


def make_env(cfg: SpecialistConfig, seed_offset: int = 0) -> GraspLiftTorchRLEnv:
    """``num_envs`` CPU workers, or one batched physx_cuda env of ``num_envs`` sub-scenes."""
    return GraspLiftTorchRLEnv(cfg.object_ids, num_envs=cfg.num_envs, sim_backend=cfg.sim_backend,
                               seed=cfg.seed * 1000 + seed_offset, **_env_kwargs(cfg))


def _env_kwargs(cfg: SpecialistConfig) -> dict:
    return dict(domain_randomization=cfg.domain_randomization, augment_references=cfg.augment_references,
                reference=cfg.references, reference_weights=cfg.reference_weights, residual_start_sd=cfg.residual_start_sd,
                task_version=cfg.task_version)


def make_rollouts(cfg: SpecialistConfig, seed_offset: int = 0, loop: str | None = None):
    """Where the transitions come from. ``loop``: "workers" (the CPU default: each worker process owns an
    env and a copy of the actor and returns whole rollouts) or "collector" (TorchRL's collector over
    ``GraspLiftTorchRLEnv``: the GPU backend's path; on CPU workers, the loop before worker rollouts).
    None: "workers" on physx_cpu, "collector" on physx_cuda."""
    loop = loop or ("workers" if cfg.sim_backend == "physx_cpu" else "collector")
    if loop == "workers":
        if cfg.sim_backend != "physx_cpu":
            raise ValueError("worker rollouts run CPU simulations; physx_cuda steps its sub-scenes with the collector")
        return WorkerRollouts(cfg.object_ids, cfg.num_envs, cfg.seed * 1000 + seed_offset, **_env_kwargs(cfg))
    if loop == "collector":
        return CollectorRollouts(make_env(cfg, seed_offset))
    raise ValueError(f"loop must be 'workers' or 'collector', got {loop!r}")


def build_modules(cfg: SpecialistConfig, obs_dim: int, action_dim: int, action_spec):
    actor_net = Actor(obs_dim, action_dim, cfg.hidden, cfg.init_log_std, cfg.init_log_std_no_contact,
                      None if cfg.init_log_std_no_contact is None else state_slice(CONTROL_MODE, "extra/contact"))
    critic_net = Critic(obs_dim, cfg.hidden)
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True, spec=action_spec)
    critic = ValueOperator(critic_net, in_keys=["observation"])
    return actor_net, critic_net, actor, critic


def make_optimizer(cfg: SpecialistConfig, actor_net, critic_net) -> torch.optim.Adam:
    """Adam with the actor at ``lr`` and the critic at ``critic_lr``, in torch's fused kernel: on the CPU
    torch's default is its per-tensor loop, 13.9 ms a step for the two networks against the fused
    kernel's 2.5 ms (2 threads, this 2-core AMD EPYC), a twentieth of a CPU update. The same update to
    float rounding."""
    if cfg.critic_lr is None:  # one group, as runs made before the critic had its own rate (they resume)
        return torch.optim.Adam([*actor_net.parameters(), *critic_net.parameters()], lr=cfg.lr, eps=cfg.adam_eps,
                                fused=True)
    return torch.optim.Adam([dict(params=actor_net.parameters(), lr=cfg.lr),
                             dict(params=critic_net.parameters(), lr=cfg.critic_lr)], eps=cfg.adam_eps, fused=True)


def load_optimizer_state(optim: torch.optim.Adam, state: dict) -> None:
    """A saved Adam state into ``optim``, which stays fused: torch restores every saved group setting,
    and states saved before the fused kernel say ``fused: None`` (their moments and steps are the same)."""
    optim.load_state_dict(state)
    for group in optim.param_groups:
        group["fused"], group["foreach"] = True, None


def actor_lr(cfg: SpecialistConfig, update: int, current: float | None = None) -> float:
    """The actor's learning rate for update ``update`` (0-based) under ``cfg.lr_schedule``; ``current``:
    the rate the optimizer holds (the adaptive schedule's, kept in its saved state), None for ``lr``."""
    if cfg.lr_schedule == "linear":
        return cfg.lr * (1.0 - update / cfg.updates)
    if cfg.lr_schedule == "adaptive" and current is not None:
        return current
    return cfg.lr


def adapted_lr(cfg: SpecialistConfig, lr: float, update_kl: float) -> float:
    """The adaptive schedule's next rate after an update whose exact KL was ``update_kl``."""
    if update_kl > 2.0 * cfg.desired_kl:
        lr /= 1.5
    elif update_kl < 0.5 * cfg.desired_kl:
        lr *= 1.5
    return min(max(lr, cfg.lr / 100.0), cfg.lr * 100.0)


def log_update(log, row: dict) -> None:
    """One update's scalars (``PROGRESS_FIELDS``) through the TorchRL logger ``log``, at step ``update``."""
    for name in PROGRESS_FIELDS[1:]:
        if row.get(name) is not None:  # e.g. no success rate in an update in which no episode finished
            log.log_scalar(name, float(row[name]), step=int(row["update"]))


def continue_logs(out: Path, update: int) -> None:
    """Before a run resumed at ``update`` opens its CSV logger: drop the lines logged past it; the
    progress.csv of a run made before the specialists logged through TorchRL becomes the logger's files
    (its rows up to ``update``, in the CSV logger's ``step,value`` lines), then goes. A conversion cut
    short is made again from the progress.csv, which goes last."""
    legacy = Path(out) / PROGRESS_CSV
    if legacy.is_file():
        rows = [r for r in read_progress(legacy) if r["update"] <= update]
        shutil.rmtree(scalars_dir(out), ignore_errors=True)
        for name in PROGRESS_FIELDS[1:]:
            lines = "".join(f"{r['update']},{float(r[name])}\n" for r in rows if r[name] is not None)
            atomic_write_text(scalars_dir(out) / f"{name}.csv", lines)
        legacy.unlink()
    trim_scalars(out, update)  # (before the logger holds the files open: they are replaced)


def train(cfg: SpecialistConfig, out: Path, progress_bar: bool = True, name: str | None = None,
          loop: str | None = None, until_update: int | None = None, logger: str = "csv") -> Path:
    """Train (or resume) into ``out``; returns ``out``. ``loop``: see ``make_rollouts`` (the default is
    the fast one for the backend). ``until_update``: stop and save there, as an interruption would,
    without changing the run's configuration (its schedule, its length); resuming goes on from it.
    ``logger``: TorchRL's logger for the learning curve (``runs.logs.LOGGERS``; only the CSV one's is
    read back, for learning_curve.png and the reproduction's figures)."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = name or ("multitask_rl" if cfg.multi_task else f"specialist_{cfg.object_ids[0]}")
    state = load_trainer_state(out) if (out / "trainer_state.safetensors").is_file() else None
    if state is not None:  # settings older runs did not record, at the values those runs used
        state["config"].setdefault("references", UNRECORDED_REFERENCE_SET)  # trained on this one
        state["config"].setdefault("critic_lr", None)  # the critic shared the actor's rate
        state["config"].setdefault("lr_schedule", "constant")
    if cfg.init_actor_from is not None and cfg.init_actor_sha256 is None:
        cfg = SpecialistConfig.from_dict({**cfg.to_dict(), "init_actor_sha256": _init_actor_sha256(cfg)})
    if state is not None:
        check_resumable(out, _fixed(state["config"]), _fixed(cfg.to_dict()))
    start = state["update"] if state else 0
    if cfg.reference_curriculum and (loop or "workers") != "workers":  # (the config refuses physx_cuda)
        raise ValueError("the reference curriculum needs each episode's reference, which the worker rollouts "
                         "report and TorchRL's collector does not: train with the worker rollouts")
    # the checkpoints record the set's identity; resolving it here names a wrong set before workers start
    reference_set = reference_set_info(cfg.object_ids, cfg.references)
    continued = state is not None and state.get("torch_rng") is not None and state.get("env_rng") is not None
    if continued:  # the random streams go on where the saved run left them
        rollouts = make_rollouts(cfg, loop=loop)
        rollouts.set_rng_states(state["env_rng"])
    else:  # a fresh run, or a state saved before generator states were kept: new seeds for the episodes
        torch.manual_seed(cfg.seed + 7919 * start)
        rollouts = make_rollouts(cfg, seed_offset=start * cfg.num_envs, loop=loop)
    obs_dim, action_dim = rollouts.obs_dim, rollouts.action_dim
    actor_net, critic_net, actor, critic = build_modules(cfg, obs_dim, action_dim, rollouts.action_spec)
    actor.to(rollouts.device), critic.to(rollouts.device)  # physx_cuda: the policy runs where the simulation is
    optim = make_optimizer(cfg, actor_net, critic_net)
    frames, wall = 0, 0.0
    if state:
        actor_net.load_state_dict({k: v.to(rollouts.device) for k, v in state["actor"].items()})
        critic_net.load_state_dict({k: v.to(rollouts.device) for k, v in state["critic"].items()})
        load_optimizer_state(optim, state["optim"])
        frames, wall = state["frames"], state["wall_s"]
    elif cfg.init_actor_from is not None:
        _load_initial_actor(cfg, actor_net)
    if continued:
        torch.set_rng_state(state["torch_rng"])  # after the networks are built, which drew from it
    if logger == "csv":
        continue_logs(out, start)
    log = training_logger(logger, out)

    if isinstance(rollouts, CollectorRollouts):
        rollouts.bind(actor, cfg.rollout_steps)
    curriculum = None
    if cfg.reference_curriculum:
        curriculum = ReferenceCurriculum.from_state(reference_counts(cfg.object_ids, cfg.references), cfg.curriculum_floor,
                                                    cfg.curriculum_rate, state.get("curriculum") if state else None)
    gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coeff,
                          critic_coeff=cfg.critic_coeff, loss_critic_type="l2", normalize_advantage=True)
    # which code trained which updates: a resumed run may span commits and machines
    meta = dict(obs_dim=obs_dim, action_dim=action_dim, hidden=cfg.hidden, name=name, reference_set=reference_set,
                segments=training_segments(state.get("segments") if state else None, start), versions=versions())
    bar = tqdm(total=cfg.updates, initial=start, desc=f"train {name}", disable=not progress_bar)
    budget, update = TimeBudget(cfg.time_budget_min), start
    try:
        stop = cfg.updates if until_update is None else min(cfg.updates, until_update)
        while update < stop:
            if curriculum is None:
                batch = rollouts.collect(actor_net, cfg.rollout_steps)
            else:  # this update's weights draw the episodes that start in its rollout
                batch = rollouts.collect(actor_net, cfg.rollout_steps, reference_weights=curriculum.weights())
                curriculum.observe(batch)
            lr = optim.param_groups[0]["lr"] = actor_lr(cfg, update, optim.param_groups[0]["lr"])
            train_actor = update >= cfg.critic_warmup_updates
            row = _ppo_update(cfg, batch, actor_net, critic_net, actor, gae, loss_fn, optim, train_actor=train_actor)
            row["actor_lr"] = lr  # group 0: the actor (or both, one group)
            if cfg.lr_schedule == "adaptive" and train_actor:  # (a warm-up's KL is 0: no signal)
                optim.param_groups[0]["lr"] = adapted_lr(cfg, lr, row["update_kl"])
            update += 1
            frames += batch.numel()
            elapsed = wall + budget.elapsed_s()
            row.update(update=update, frames=frames, wall_s=round(elapsed, 1))
            log_update(log, row)
            if curriculum is not None:  # each reference's running training success (None: none finished yet)
                for object_id, rates in curriculum.success.items():
                    for k, rate in enumerate(rates):
                        if rate is not None:
                            log.log_scalar(f"reference_success_{object_id}_{k}", rate, step=update)
            bar.update(1)
            bar.set_postfix(success=row["success_rate"], kl=row["approx_kl"])
            budget_over = budget.over()
            snapshot_due = cfg.snapshot_every and update % cfg.snapshot_every == 0
            if update % cfg.save_every == 0 or snapshot_due or update >= stop or budget_over:
                _save(out, cfg, meta, actor_net, critic_net, optim, update, frames, elapsed, rollouts.rng_states(),
                      None if curriculum is None else curriculum.state())
            if budget_over:
                break
    finally:
        bar.close()
        rollouts.close()
    if logger == "csv":
        plot_learning_curve(out, out / "learning_curve.png", title=name)
    return out


def _init_actor_sha256(cfg: SpecialistConfig) -> str:
    weights = Path(cfg.init_actor_from) / "model.safetensors"
    if not weights.is_file():
        raise ValueError(f"init_actor_from: {weights} does not exist; name a specialist checkpoint folder "
                         "(config.json + model.safetensors), e.g. a run directory or one of its snapshots")
    return file_sha256(weights)


def _load_initial_actor(cfg: SpecialistConfig, actor_net) -> None:
    """Fine-tuning: the checkpoint's mean network and normalizer; this run's exploration stds."""
    from safetensors.torch import load_file

    folder = Path(cfg.init_actor_from)
    saved = json.loads((folder / "config.json").read_text())
    if saved.get("architecture") != "specialist":
        raise ValueError(f"init_actor_from: {folder} holds a {saved.get('architecture')!r} checkpoint, not a specialist")
    mine = dict(obs_dim=actor_net.spec["obs_dim"], action_dim=actor_net.spec["action_dim"], hidden=actor_net.spec["hidden"])
    theirs = {k: saved.get(k) for k in mine}
    if theirs != mine:
        raise ValueError(f"init_actor_from: {folder} has {theirs}, this run's actor {mine}; fine-tune with the "
                         "checkpoint's --hidden and the same control mode")
    weights = load_file(str(folder / "model.safetensors"))
    stds = {k for k in actor_net.state_dict() if k.startswith("log_std")}
    missing, unexpected = actor_net.load_state_dict({k: v for k, v in weights.items() if k not in stds}, strict=False)
    if set(missing) - stds or unexpected:
        raise ValueError(f"init_actor_from: {folder}'s weights do not fit the actor (missing {sorted(set(missing) - stds)}, "
                         f"unexpected {sorted(unexpected)})")


def _fixed(config: dict) -> dict:
    """The settings a resumed run must share (how long to train may change, except under a linear
    schedule, whose length is part of it)."""
    fixed = {k: v for k, v in config.items() if k not in ("updates", "time_budget_min", "save_every", "snapshot_every")}
    defaults = SpecialistConfig.__dataclass_fields__
    for name in ("reward_scale", "adam_eps", "desired_kl", "reference_curriculum", "curriculum_floor", "curriculum_rate"):  # runs from before these existed resume under their defaults
        if fixed.get(name, defaults[name].default) == defaults[name].default:
            fixed.pop(name, None)
    if config.get("lr_schedule") == "linear":
        fixed["updates"] = config["updates"]
    return fixed


def _save(out, cfg, meta, actor_net, critic_net, optim, update, frames, wall_s, env_rng_states=None, curriculum=None):
    from unidex_bench.tasks.grasp_lift import state_layout

    provenance = {k: meta[k] for k in ("segments", "versions") if k in meta}
    policy_meta = dict({k: v for k, v in meta.items() if k not in provenance},
                       obs_layout=state_layout(meta.get("control_mode", "pd_wrist_fingertip_residual")),
                       training=dict(cfg.to_dict(), updates_done=update, frames=frames, **provenance))
    # the trainer state last: a resume starts from it, so a stop between these writes redoes the update
    # (and its snapshot) instead of resuming past a snapshot that was never written
    if cfg.snapshot_every and update % cfg.snapshot_every == 0:
        snap = out / "snapshots" / f"update_{update:04d}"
        snap.mkdir(parents=True, exist_ok=True)
        save_policy(snap, actor_net, policy_meta)
    save_policy(out, actor_net, policy_meta)
    save_trainer_state(out, cfg.to_dict(), actor_net, critic_net, optim, update, frames, wall_s, env_rng_states,
                       meta.get("segments"), curriculum)


def _ppo_update(cfg, batch, actor_net, critic_net, actor, gae, loss_fn, optim, train_actor: bool = True) -> dict:
    """One PPO update on a collected batch [envs, time]; returns the CSV row's statistics."""
    done = batch["next", "done"].squeeze(-1)
    finished = batch["next", "success_once"].squeeze(-1)[done]
    row = dict(episodes=int(done.sum()), success_rate=round(finished.float().mean().item(), 4) if done.any() else None,
               reward_mean=round(batch["next", "reward"].mean().item(), 4),
               action_std=round(actor_net.log_std.exp().mean().item(), 4))
    with torch.no_grad():  # the policy that acted: the statistics the batch was collected under
        acted = actor_net(batch["observation"])
    # Normalization statistics move with the data; the old log-probs are recomputed under them so that
    # the first PPO ratio is exactly 1. That move changes the policy with no objective behind it: its KL
    # (``normalizer_kl``) is logged beside the update's own (``approx_kl``), to tell the two apart.
    actor_net.norm.update(batch["observation"])
    critic_net.norm.load_state_dict(actor_net.norm.state_dict())
    with torch.no_grad():
        before = actor_net(batch["observation"])  # the policy the update starts from (the ratios' old one)
        row["normalizer_kl"] = gaussian_kl(*acted, *before).mean().item()
        dist = actor.get_dist(batch.clone())
        batch.set(loss_fn.tensor_keys.sample_log_prob, dist.log_prob(batch["action"]))
        if cfg.reward_scale != 1.0:  # the critic's target scale (the row above logged the unscaled reward)
            batch.set(("next", "reward"), batch["next", "reward"] * cfg.reward_scale)
        gae(batch)
        row["explained_variance"] = round(explained_variance(batch["state_value"], batch["value_target"]), 4)
    flat = batch.reshape(-1)
    n = flat.numel()
    mb = n // cfg.minibatches
    kls, objectives, critics, clipped = [], [], [], []
    epochs_run = 0
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, device=flat.device)
        epoch_kl = []
        for k in range(cfg.minibatches):
            sub = flat[perm[k * mb:(k + 1) * mb]]
            losses = loss_fn(sub)
            total = losses["loss_critic"]
            if train_actor:
                total = total + losses["loss_objective"] + losses.get("loss_entropy", 0.0)
            optim.zero_grad()
            total.backward()
            if cfg.critic_lr is None:
                torch.nn.utils.clip_grad_norm_([*actor_net.parameters(), *critic_net.parameters()], cfg.max_grad_norm)
            else:  # each network's own norm: clipped together, the critic's large early gradients shrank the actor's
                torch.nn.utils.clip_grad_norm_(actor_net.parameters(), cfg.max_grad_norm)
                torch.nn.utils.clip_grad_norm_(critic_net.parameters(), cfg.max_grad_norm)
            optim.step()
            objectives.append(losses["loss_objective"].item())
            critics.append(losses["loss_critic"].item())
            epoch_kl.append(losses["kl_approx"].item() if "kl_approx" in losses.keys() else 0.0)
            if "clip_fraction" in losses.keys():
                clipped.append(losses["clip_fraction"].item())
        epochs_run += 1
        kls.append(sum(epoch_kl) / len(epoch_kl))
        if cfg.target_kl is not None and kls[-1] > cfg.target_kl:
            break
    if not all(math.isfinite(x) for x in objectives + critics):
        raise FloatingPointError("PPO produced a non-finite loss; lower SpecialistConfig.lr")
    with torch.no_grad():
        # The update's exact KL on the whole batch, after its last step (TorchRL's kl_approx is a sample
        # estimate taken before each minibatch's step), and how far the policy now is from the zero
        # residual (reference replay under the same exploration): a KL that per update stays small can
        # still add up over a run, and the integrator turns a shifted mean into a drifting wrist.
        loc, scale = actor_net(batch["observation"])
        row["update_kl"] = round(gaussian_kl(*before, loc, scale).mean().item(), 6)
        row["kl_from_zero_residual"] = round(gaussian_kl(torch.zeros_like(loc), scale, loc, scale).mean().item(), 5)
    row.update(loss_objective=round(sum(objectives) / len(objectives), 5),
               loss_critic=round(sum(critics) / len(critics), 5), approx_kl=round(kls[-1], 5),
               epochs_run=epochs_run, clip_fraction=round(sum(clipped) / len(clipped), 4) if clipped else None)
    return row


def gaussian_kl(loc_p: torch.Tensor, scale_p: torch.Tensor, loc_q: torch.Tensor, scale_q: torch.Tensor) -> torch.Tensor:
    """KL(p || q) of two diagonal Gaussians, summed over the last dimension: also the KL of the
    tanh-squashed policies (an invertible map leaves it unchanged)."""
    ratio = (scale_p / scale_q) ** 2
    return 0.5 * (ratio + ((loc_p - loc_q) / scale_q) ** 2 - 1.0 - ratio.log()).sum(-1)


def explained_variance(values: torch.Tensor, targets: torch.Tensor) -> float:
    """1 - Var(targets - values) / Var(targets), as CleanRL's and ManiSkill's PPO log it: 1 for a critic
    that predicts its targets, 0 for one no better than their mean (nan when the targets are constant)."""
    var = targets.var()
    return float("nan") if var == 0 else (1.0 - (targets - values).var() / var).item()
