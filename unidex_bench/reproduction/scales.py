"""The two named scales of the reproduction and the rates their projected costs come from.

``paper`` is the paper's configuration (Sec. "Experimental setup"): 8,192 GPU sub-scenes, 1,000 updates
per specialist, 10,000 multi-task updates, 1,000 verified demonstrations per object, the paper-scale zoo
configurations, 5 seeds x 100 trials. ``cpu`` is sized from the rates below to finish in about 20 hours
on 2 cores in total, in stages that each resume across runs of a couple of hours.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from unidex_bench.baselines.registry import ZOO
from unidex_bench.objects.specs import SEEN_OBJECTS, UNSEEN_OBJECTS

# Measured on this 2-core machine; each names where it was measured. Projections divide work by them.
RATES = dict(
    # PPO with 2 worker processes, transitions/s (benchmarks/results/pipeline/bench_pipeline_454fb9f.txt:
    # 185-214 over three rounds; the bleach recipe's 2,400-transition updates ran at 11.5-13 s each)
    ppo_transitions_per_s=200.0,
    # evaluation of a state policy (specialists, replay, state baselines), 2 worker processes, trials
    # ending once decided (selection of 13 bleach checkpoints x 50 trials took 8-12 min: 55-80/min)
    state_trials_per_min=60.0,
    # evaluation of a visuo-tactile ACT (the camera cloud assembled every step), 2 worker processes: the
    # shipped PCD+Contact checkpoint ran 24 trials (soup can and sugar box, 1 seed x 12) in 52 s on an
    # AMD EPYC's 2 cores, start-up included (27.7/min)
    visuotactile_trials_per_min=25.0,
    # verified collection with reference replay (about every candidate kept), kept/min on 2 workers
    # (bench_pipeline_454fb9f.txt: 13.8-15.3); a specialist that succeeds with rate p keeps about p^6
    kept_per_min_at_full_success=14.5,
    # a kept trajectory rebuilt from its recorded seed (one recorded rollout), kept/min in one of 2 worker
    # processes (benchmarks/results/rebuild/: 23.2 and 25.9 for the master chef can and the wood block)
    rebuilt_per_min_per_process=24.0,
    # zoo training, samples/s on 2 cores (leaderboards/baselines/HOW.md: 320,000 samples in 103 min for
    # PCD+Contact, 64,000 in 12 min for State+Contact, 1,024,000 in 33 min for DP, 768,000 in 39 min for BC-T)
    train_samples_per_s=dict(act=52.0, act_state=89.0, diffusion=517.0, bct=328.0),
)
# The paper's own figure for the GPU stages it reports (Sec. "Experimental setup"): "Training all ten
# specialists and collecting their rollouts takes approximately two days on one NVIDIA RTX 5090 GPU".
PAPER_GPU_SPECIALISTS_AND_COLLECTION_H = 48.0


@dataclass(frozen=True)
class ReproductionScale:
    name: str
    objects: tuple = tuple(SEEN_OBJECTS)
    unseen_objects: tuple = tuple(UNSEEN_OBJECTS)
    references: str = "synthesized"
    eval_device: str = "cpu"  # where evaluation and collection simulate ("cuda": batched physx_cuda)
    # specialists: SpecialistConfig fields, for every object, and per-object overrides (set on training
    # seeds only, each with its reason in the scale's notes)
    specialist: dict = field(default_factory=dict)
    specialist_overrides: dict = field(default_factory=dict)
    early_stop_rate: float | None = 0.9  # stop a specialist once a snapshot reaches this on the selection trials
    selection_trials: int = 50  # per object, training seeds (select)
    # demonstrations: kept per object, each a candidate whose verification rollouts (perturbed placements;
    # the paper's "Robot Demonstrations from Specialist Rollouts": 5) all succeed; candidates sized from the
    # chosen specialist's selection rate p (1 + 5 rollouts admit about p^6 of them), times this margin,
    # within the bounds
    demonstrations_per_object: int = 30
    verification_rollouts: int = 5
    candidate_margin: float = 1.5
    min_candidates: int = 40
    max_candidates_per_kept: int = 20
    baselines: tuple = tuple(ZOO)
    baseline_scale: str = "cpu"
    # training seeds per baseline (default 1): more than one reports the spread of a retrained baseline
    # beside its Wilson interval; seed i > 0 runs as the job ``<name>_seed<i>``
    baseline_seeds: dict = field(default_factory=dict)
    # multi-task RL: as many transitions as the specialists took together (as in the paper)
    multitask: dict = field(default_factory=dict)
    multitask_selection_trials: int = 10
    # evaluation: 1 or 5 published seeds; trials per seed on the seen and the unseen objects
    eval_seeds: int = 1
    eval_trials: int = 100  # the specialists and reference replay
    eval_trials_generalist: int = 100  # the zoo and multi-task RL, on the seen objects
    eval_trials_unseen: int = 100  # the zoo on the unseen objects
    workers: int = 2
    notes: tuple = ()

    def to_dict(self) -> dict:
        return asdict(self)

    def specialist_config(self, object_id: str) -> dict:
        return {**self.specialist, **self.specialist_overrides.get(object_id, {})}


# The recipe of the best bleach specialist on synthesized-v3 (leaderboards/specialists/021_bleach_cleanser_v3,
# recipe 8 without its bleach-specific reference weights): nominal physics, no reference augmentation, the
# actor at 1e-5 annealed to 0, the critic at 3e-4, exploration std 0.15 before contact.
_CPU_SPECIALIST = dict(num_envs=2, rollout_steps=1200, updates=120, lr=1e-5, critic_lr=3e-4, lr_schedule="linear",
                       domain_randomization=False, augment_references=False, init_log_std_no_contact=-1.8971199848858813,
                       snapshot_every=20, save_every=10)

# Both of RQ2's pairs are trained from 2 seeds each, the two headline generalists (PCD+Contact and PCD
# Only) and the two state rows (State+Contact and State): each pair's difference is one of the paper's
# claims, so how much a retrained row moves matters beside the trials' intervals. (The state rows' second
# seeds were added after their first seeds' gap, 7.2 points, came out about as large as PCD+Contact's
# 6.2-point seed spread.)
_RQ2_SEEDS = {"act_pcd_contact": 2, "act_pcd_only": 2, "act_state_contact": 2, "act_state": 2}

CPU = ReproductionScale(
    name="cpu",
    specialist=_CPU_SPECIALIST,
    specialist_overrides={"021_bleach_cleanser": dict(reference_weights={"021_bleach_cleanser": [1, 1, 1, 2, 3]})},
    multitask=dict(num_envs=2, rollout_steps=1200, lr=1e-5, critic_lr=3e-4, lr_schedule="linear",
                   domain_randomization=False, augment_references=False, init_log_std_no_contact=-1.8971199848858813,
                   snapshot_every=100, save_every=10),
    demonstrations_per_object=30,
    baseline_seeds=_RQ2_SEEDS,
    eval_trials=100, eval_trials_generalist=50, eval_trials_unseen=20,
    notes=("cpu scale: 120 updates of 2,400 transitions per specialist (288,000), not the paper's 1,000 "
           "updates of 8,192 sub-scenes",
           "the bleach cleanser's reference weights 1,1,1,2,3 were set from reference replay's failures on "
           "training seeds (leaderboards/specialists/021_bleach_cleanser_v3)"),
)

PAPER = ReproductionScale(
    name="paper",
    # SpecialistConfig.for_gpu: ManiSkill's GPU PPO takes short rollouts of many sub-scenes per update
    specialist=dict(sim_backend="physx_cuda", num_envs=8192, rollout_steps=50, minibatches=32, lr=3e-4, updates=1000,
                    snapshot_every=100, save_every=10),
    early_stop_rate=None,
    demonstrations_per_object=1000,
    baseline_scale="paper",
    baseline_seeds=_RQ2_SEEDS,
    multitask=dict(sim_backend="physx_cuda", num_envs=8192, rollout_steps=50, minibatches=32, lr=3e-4, updates=10000,
                   snapshot_every=1000, save_every=10),
    multitask_selection_trials=20,
    eval_seeds=5, eval_trials=100, eval_trials_generalist=100, eval_trials_unseen=100, eval_device="cuda",
    notes=("the paper's sizes; physx_cuda has not run on a GPU here, so its GPU cost is not measured",),
)

SCALES = {s.name: s for s in (CPU, PAPER)}


def get_scale(name: str, **changes) -> ReproductionScale:
    if name not in SCALES:
        raise ValueError(f"unknown reproduction scale {name!r}; choose one of {sorted(SCALES)}")
    return replace(SCALES[name], **changes) if changes else SCALES[name]


def baseline_label(name: str, seed_index: int) -> str:
    """The job and evaluation label of a baseline's ``seed_index``-th training seed."""
    return name if seed_index == 0 else f"{name}_seed{seed_index}"


def load_rates(path) -> dict:
    """``RATES`` with the values measured elsewhere (a JSON file with any of its keys, as
    ``benchmarks/measure_rates.py`` writes it), for projecting a scale's cost on another machine."""
    import json
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--rates {path}: no such file; write one with `python benchmarks/measure_rates.py --out {path}`")
    measured = json.loads(path.read_text())
    rates = {k: (dict(v) if isinstance(v, dict) else v) for k, v in RATES.items()}
    unknown = sorted(set(measured) - set(RATES) - {"machine", "measured"})
    if unknown:
        raise ValueError(f"--rates {path}: unknown rates {unknown}; the rates are {sorted(RATES)}")
    for key, value in measured.items():
        if key not in RATES:
            continue
        if isinstance(RATES[key], dict):
            bad = sorted(set(value) - set(RATES[key]))
            if bad:
                raise ValueError(f"--rates {path}: {key} has unknown families {bad}; they are {sorted(RATES[key])}")
            rates[key].update({k: float(v) for k, v in value.items()})
        else:
            rates[key] = float(value)
    return rates
