"""One configuration for specialist and multi-task PPO, on CPU workers or ManiSkill's GPU simulation.

Defaults follow the paper ("Object-Specific Residual RL"): actor and critic MLPs [1024, 1024, 512, 256]
with ELU, domain randomization of references (translation and yaw about the object) and of object mass,
friction and scale, 1,000 policy updates. ``SpecialistConfig.for_gpu()`` is the paper's scale (8,192
physx_cuda envs); the CPU default runs ``num_envs`` worker processes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from unidex_bench.evaluation.protocol import TRAIN_SEED_LIMIT
from unidex_bench.references.sets import DEFAULT_REFERENCE_SET, canonical_name
from unidex_bench.tasks.versions import SUPPORTED_TASK_VERSIONS, TASK_VERSION


@dataclass
class SpecialistConfig:
    object_ids: list[str] = field(default_factory=lambda: ["005_tomato_soup_can"])
    sim_backend: str = "physx_cpu"  # or "physx_cuda"
    num_envs: int = 2  # CPU: worker processes with one sub-scene each; GPU: sub-scenes of one simulation
    rollout_steps: int = 400  # control steps per env per update (an episode is 200)
    updates: int = 1000
    time_budget_min: float | None = None  # stop (and save) after this many minutes of one run's training
    hidden: list[int] = field(default_factory=lambda: [1024, 1024, 512, 256])
    init_log_std: float = -3.0  # std 0.05: the accumulated residual turns noise into a random walk, and at
    # std 0.3 reference replay on the bleach cleanser falls from 62% to 12-19% (measured): explore gently
    # The exploration std where no fingertip touches (log; None: init_log_std everywhere). Before contact
    # noise only moves where the hand goes, and the integrator keeps it as an offset for the grasp.
    init_log_std_no_contact: float | None = None
    gamma: float = 0.99
    gae_lambda: float = 0.95
    epochs: int = 4
    minibatches: int = 4
    clip_epsilon: float = 0.2
    lr: float = 3e-5  # the actor's: small, at std 0.05 a loc change of 0.01 is already a KL of ~0.4 (lr 1e-4 drifted)
    # The critic's own rate. Returns reach ~50 (gamma 0.99, rewards ~0.5): at the actor's 1e-5 the critic's
    # loss was still falling after 176 updates (31 -> 1.6, the bleach run on synthesized-v3), and GAE
    # bootstrapped from that unfitted value all run. None: the actor's rate (runs made before this setting).
    critic_lr: float | None = 3e-4
    # The rewards (normalized_dense, in [0, 1]) times this before GAE: the scale of the critic's targets
    # (returns reach ~50 at gamma 0.99; CleanRL normalizes them, ManiSkill keeps gamma 0.8). Logged
    # rewards stay unscaled.
    reward_scale: float = 1.0
    entropy_coeff: float = 0.0
    critic_coeff: float = 0.5
    max_grad_norm: float = 1.0
    # "linear": the actor's rate falls linearly to 0 at ``updates`` (CleanRL's anneal_lr). Near a good
    # policy the gradient's signal shrinks while its noise does not, and at a constant rate the noise's
    # random walk undid the gain: both bleach runs on synthesized-v3 peaked near update 50-100, then fell.
    # "adaptive": the actor's rate follows the update's KL (rsl_rl's schedule, once per update on the
    # whole batch's exact KL): divided by 1.5 past 2 x ``desired_kl``, multiplied by 1.5 below half of
    # it, kept within [lr / 100, lr x 100]. At a constant rate the logged KL grew 1.6-3.9-fold over each
    # bleach run (the actor's zero last layer grows, so each Adam step moves the policy further); the
    # annealed run's fell 5-fold.
    lr_schedule: str = "constant"
    desired_kl: float = 0.003  # the "adaptive" schedule's target
    # Adam's epsilon: torch's default; ManiSkill's and CleanRL's PPO use 1e-5, which damps the steps of
    # weights whose gradients are tiny (the actor's deep layers, behind a last layer that starts at zero).
    adam_eps: float = 1e-8
    target_kl: float | None = 0.02  # stop an update's epochs early past this approximate KL
    critic_warmup_updates: int = 10  # fit the critic before the actor moves: early advantages are noise
    domain_randomization: bool = True
    augment_references: bool = True
    references: str = DEFAULT_REFERENCE_SET  # the reference set: a name or a folder (references.sets)
    # A curriculum over the references: per object, one weight per reference of the set (drawn in
    # proportion; None: uniformly, as evaluations draw). Set them from training seeds only, e.g. from
    # reference replay's failures there (`unidex-bench select` prints replay per reference).
    reference_weights: dict[str, list[float]] | None = None
    # Half the training episodes start from a random accumulated residual with these standard deviations
    # (wrist position m, wrist rotation deg, fingertips m): exploration of offsets the integrator's action
    # noise does not reach (the task's _start_residual). None: every episode starts at zero.
    residual_start_sd: list[float] | None = None
    # One rule for every object instead of hand-set reference_weights (``curriculum.ReferenceCurriculum``):
    # each reference drawn in proportion to floor + (1 - floor) x (1 - its running training success),
    # the running rate moving by ``curriculum_rate`` per update. CPU worker rollouts only.
    reference_curriculum: bool = False
    curriculum_floor: float = 0.25
    curriculum_rate: float = 0.1
    # Fine-tuning: a specialist checkpoint folder (config.json + model.safetensors) whose actor (its mean
    # network and observation normalizer) starts this run; the exploration stds are this run's, the
    # critic starts afresh and is fitted during the warm-up updates. ``init_actor_sha256`` records which
    # weights were loaded (set when the run starts). None: the actor starts from scratch.
    init_actor_from: str | None = None
    init_actor_sha256: str | None = None
    # The task version trained on (unidex_bench.tasks.versions; CHANGELOG.md). Checkpoints written before
    # it was recorded were trained on version 3 or earlier; their runs do not resume under this field.
    task_version: int = TASK_VERSION
    seed: int = 0
    save_every: int = 10  # updates between checkpoints
    snapshot_every: int = 50  # updates between kept copies of the actor (snapshots/update_NNNN), for model selection

    def __post_init__(self):
        if not self.object_ids:
            raise ValueError("SpecialistConfig.object_ids is empty; name at least one object")
        from unidex_bench.objects.specs import get_spec

        for object_id in self.object_ids:
            get_spec(object_id)  # a clear error for an unknown id
        self.references = canonical_name(str(self.references))
        if self.sim_backend not in ("physx_cpu", "physx_cuda"):
            raise ValueError(f"sim_backend must be 'physx_cpu' or 'physx_cuda', got {self.sim_backend!r}")
        if not self.reward_scale > 0:
            raise ValueError(f"reward_scale must be positive, got {self.reward_scale}")
        if not 0 < self.gamma <= 1 or not self.max_grad_norm > 0:
            raise ValueError(f"gamma must be in (0, 1] and max_grad_norm positive, got {self.gamma}, {self.max_grad_norm}")
        if self.critic_lr is not None and not self.critic_lr > 0:
            raise ValueError(f"critic_lr must be positive (or None for the actor's lr), got {self.critic_lr}")
        if self.reference_weights is not None:
            unknown = set(self.reference_weights) - set(self.object_ids)
            if unknown:
                raise ValueError(f"reference_weights names objects this run does not train on: {sorted(unknown)}")
        if self.reference_curriculum and self.reference_weights is not None:
            raise ValueError("reference_curriculum sets the reference weights itself; drop reference_weights")
        if self.reference_curriculum and self.sim_backend != "physx_cpu":
            raise ValueError("the reference curriculum runs on the CPU backend's worker rollouts; physx_cuda's "
                             "collector does not report each episode's reference yet")
        if not 0 < self.curriculum_floor <= 1 or not 0 < self.curriculum_rate <= 1:
            raise ValueError(f"curriculum_floor and curriculum_rate must be in (0, 1], got {self.curriculum_floor}, "
                             f"{self.curriculum_rate}")
        from unidex_bench.tasks.grasp_lift import check_residual_start_sd

        check_residual_start_sd(self.residual_start_sd)
        if self.task_version not in SUPPORTED_TASK_VERSIONS:
            raise ValueError(f"task_version {self.task_version!r} is not one this release builds; choose one of "
                             f"{SUPPORTED_TASK_VERSIONS}")
        if self.lr_schedule not in ("constant", "linear", "adaptive"):
            raise ValueError(f"lr_schedule must be 'constant', 'linear' or 'adaptive', got {self.lr_schedule!r}")
        if self.lr_schedule == "adaptive" and self.critic_lr is None:
            raise ValueError("the adaptive schedule sets the actor's rate alone: give the critic its own (critic_lr)")
        if not self.desired_kl > 0 or not self.adam_eps > 0:
            raise ValueError(f"desired_kl and adam_eps must be positive, got {self.desired_kl}, {self.adam_eps}")
        if self.num_envs < 1 or self.rollout_steps < 1 or self.updates < 1:
            raise ValueError("num_envs, rollout_steps and updates must be positive")
        if (self.num_envs * self.rollout_steps) % self.minibatches:
            raise ValueError(f"num_envs * rollout_steps = {self.num_envs * self.rollout_steps} is not divisible "
                             f"by minibatches = {self.minibatches}")
        if not 0 <= self.seed < TRAIN_SEED_LIMIT // 1000:
            raise ValueError(f"training seed must be in [0, {TRAIN_SEED_LIMIT // 1000}) so that episode seeds "
                             "stay below the evaluation seeds")

    @property
    def frames_per_batch(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def multi_task(self) -> bool:
        return len(self.object_ids) > 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SpecialistConfig":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown SpecialistConfig keys {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)

    def for_gpu(self, num_envs: int = 8192) -> "SpecialistConfig":
        """The paper's scale: 8,192 physx_cuda envs; ManiSkill's PPO uses short rollouts per update."""
        return replace(self, sim_backend="physx_cuda", num_envs=num_envs, rollout_steps=50, minibatches=32,
                       lr=3e-4)
