"""Specialist PPO (TorchRL), the verification filter, demonstration files and the Dataset."""

import json
import math

import numpy as np
import pytest
import torch

from unidex_bench.baselines.dataset import DemonstrationDataset, split_value
from unidex_bench.evaluation.submission import load_policy
from unidex_bench.specialists.collect import (
    COLLECT_SEED_BASE, CollectConfig, RegenerationDiverged, VerificationConfig, collect_object, kept_seeds,
    regenerate_object, trajectories_sha256, verify, write_card,
)
from unidex_bench.specialists.config import SpecialistConfig
from unidex_bench.specialists.curves import read_progress
from unidex_bench.specialists.ppo import train
from unidex_bench.specialists.trajectory_io import TrajectoryFileError, shards

OBJ = "005_tomato_soup_can"
# reference replay collects on scripted-v1, whose replays lift the soup can: few candidates per kept one
REPLAY_SET = "scripted-v1"


def tiny_config(**kw):
    return SpecialistConfig(object_ids=[OBJ], num_envs=1, rollout_steps=8, updates=2, hidden=[32, 32],
                            minibatches=2, epochs=2, save_every=1, snapshot_every=2, critic_warmup_updates=1, **kw)


def test_tiny_ppo_updates_saves_reloads_and_resumes(tmp_path):
    out = train(tiny_config(), tmp_path / "run", progress_bar=False)
    rows = read_progress(out)  # TorchRL's CSV logger: one file per scalar
    assert [int(r["update"]) for r in rows] == [1, 2] and (out / "logs" / "scalars" / "frames.csv").is_file()
    for r in rows:
        assert math.isfinite(float(r["loss_objective"])) and math.isfinite(float(r["loss_critic"]))
        assert 0 <= r["clip_fraction"] <= 1 and r["explained_variance"] <= 1  # PPO's diagnostics
    # the actor's zeroed last layer ignores its inputs, so while it is untrained (the critic's warm-up
    # update, then the first actor update) a normalizer update moves nothing
    assert rows[0]["normalizer_kl"] == rows[1]["normalizer_kl"] == 0
    assert (out / "learning_curve.png").stat().st_size > 0
    assert load_policy(str(out / "snapshots" / "update_0002")).obs_dim > 0
    before = load_policy(str(out))
    obs = np.random.default_rng(0).normal(size=(3, before.obs_dim)).astype(np.float32)
    a = before.act(obs)
    assert a.shape == (3, 18) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
    config = json.loads((out / "config.json").read_text())
    assert before.checkpoint_sha256 and config["architecture"] == "specialist"
    # the checkpoint names the reference set it was trained on and records its identity
    assert config["training"]["references"] == "synthesized-v3" == before.trained_reference_set
    assert config["reference_set"]["id"] == "synthesized-v3" and len(config["reference_set"]["sha256"]) == 64
    # the PPO steps moved the weights away from the zero-initialized output layer
    assert before.net.body[-1].weight.abs().sum() > 0
    # the saved state holds the random streams, so a resumed run continues them instead of reseeding
    from unidex_bench.specialists.checkpoint import load_trainer_state

    saved = load_trainer_state(out)
    assert saved["torch_rng"] is not None and len(saved["env_rng"]) == tiny_config().num_envs
    assert saved["env_rng"][0]["episodes"]["bit_generator"] == "PCG64" and saved["env_rng"][0]["actions"]
    # resuming with more updates continues the count, from the saved weights; a run made before the
    # specialists logged through TorchRL (a progress.csv, no logs/) continues its curve in the logger's files
    import csv
    import shutil

    from unidex_bench.specialists.curves import PROGRESS_FIELDS

    with open(out / "progress.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=PROGRESS_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    shutil.rmtree(out / "logs")
    cfg3 = SpecialistConfig(**{**tiny_config().to_dict(), "updates": 3})
    train(cfg3, out, progress_bar=False)
    resumed = read_progress(out)
    assert [int(r["update"]) for r in resumed] == [1, 2, 3] and not (out / "progress.csv").exists()
    assert resumed[:2] == rows  # the older rows, as they were logged
    assert resumed[2]["normalizer_kl"] > 0  # trained once, the actor's policy moves with the normalizer
    # the checkpoint says which code trained which updates: one segment per session, with its CPU model
    training = json.loads((out / "config.json").read_text())["training"]
    assert [seg["from_step"] for seg in training["segments"]] == [0, 2] and training["versions"]["torch"]
    assert all(seg["code_commit"] and seg["cpu"] for seg in training["segments"])
    # a different configuration is refused, naming the difference
    with pytest.raises(ValueError, match="lr"):
        train(SpecialistConfig(**{**tiny_config().to_dict(), "lr": 1e-3}), out, progress_bar=False)


def test_worker_rollouts_give_the_collectors_transitions():
    """The CPU loop's workers sample their own actions; with one worker and the collector's action seed they
    draw the collector's actions from the same normal draws, across a time-limit reset and from one rollout
    to the next. Their forward is numpy's (``ActorInference``), equal to the module's to float32 rounding,
    so the two batches agree to rounding until the first contacts, where the simulation amplifies it, and
    again from the next episode's start; the batches' keys, shapes and episode boundaries are the same."""
    from unidex_bench.specialists.ppo import build_modules, make_rollouts

    cfg = SpecialistConfig(object_ids=[OBJ], num_envs=1, hidden=[32, 32], seed=3)
    batches = {}
    for loop in ("collector", "workers"):
        rollouts = make_rollouts(cfg, loop=loop)
        try:
            torch.manual_seed(0)
            actor_net, _, actor, _ = build_modules(cfg, rollouts.obs_dim, rollouts.action_dim, rollouts.action_spec)
            with torch.no_grad():  # a policy that is not reference replay
                actor_net.body[-1].weight.normal_(0, 0.01)
            torch.manual_seed(cfg.seed * 1000)  # worker i draws its actions from seed * 1000 + i
            if loop == "collector":
                rollouts.bind(actor, 105)
            batches[loop] = torch.cat([rollouts.collect(actor_net, 105) for _ in range(2)], 1)
        finally:
            rollouts.close()
    old, new = batches["collector"], batches["workers"]
    assert new.batch_size == old.batch_size == (1, 210)
    # the collector adds its own (loc, scale, ...); the workers each step's episode's reference
    assert set(new.keys(True, True)) - {"object_index", "reference_index"} <= set(old.keys(True, True))
    for batch in (old, new):
        assert batch["next", "truncated"].squeeze(-1).nonzero().tolist() == [[0, 199]]  # the 200-step limit
        assert not batch["next", "terminated"].any()
    for steps in (slice(0, 40), slice(200, 210)):  # before the first contacts; the next episode
        torch.testing.assert_close(new["action"][:, steps], old["action"][:, steps], rtol=0, atol=1e-6)
        for key in ("observation", ("next", "observation"), ("next", "reward")):
            torch.testing.assert_close(new[key][:, steps], old[key][:, steps], rtol=1e-5, atol=1e-4)
    assert torch.equal(new["observation"][:, 200], old["observation"][:, 200])  # a reset, the same episode


def test_worker_generators_round_trip_and_a_collector_runs_state_resumes():
    from unidex_bench.specialists.rollouts import WorkerRollouts

    rollouts = WorkerRollouts([OBJ], 1, seed=5, domain_randomization=False, augment_references=False,
                              reference=REPLAY_SET)
    try:
        (state,) = rollouts.rng_states()
        assert state["episodes"]["bit_generator"] == "PCG64" and isinstance(state["actions"], str)
        moved = dict(state["episodes"], state=dict(state["episodes"]["state"], state=12345))
        rollouts.set_rng_states([moved])  # a state the collector loop saved: the episode generator alone
        (after,) = rollouts.rng_states()
        assert after["episodes"] == moved and after["actions"] == state["actions"]
        rollouts.set_rng_states([state])
        assert rollouts.rng_states() == [state]
        with pytest.raises(ValueError, match="2 workers; this run has 1"):
            rollouts.set_rng_states([state, state])
    finally:
        rollouts.close()


def test_a_rollout_worker_that_fails_is_named():
    from unidex_bench.specialists.rollouts import WorkerRollouts

    with pytest.raises(RuntimeError, match="(?s)PPO rollout worker 0 failed.*no-such-set"):
        WorkerRollouts([OBJ], 1, seed=0, domain_randomization=False, augment_references=False,
                       reference="no-such-set")


def test_the_critic_learns_at_its_own_rate():
    from unidex_bench.specialists.networks import Actor, Critic
    from unidex_bench.specialists.ppo import make_optimizer

    actor, critic = Actor(5, 18, [8]), Critic(5, [8])
    groups = make_optimizer(tiny_config(lr=1e-5, critic_lr=3e-4), actor, critic).param_groups
    assert [g["lr"] for g in groups] == [1e-5, 3e-4]
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in critic.parameters()}
    # runs made before the setting (critic_lr None) keep their one group, so their saved optimizers resume
    (old,) = make_optimizer(tiny_config(lr=1e-5, critic_lr=None), actor, critic).param_groups
    assert old["lr"] == 1e-5 and len(old["params"]) == len([*actor.parameters(), *critic.parameters()])
    with pytest.raises(ValueError, match="critic_lr"):
        tiny_config(critic_lr=0.0)


def test_adam_is_fused_and_resumes_a_state_saved_by_the_unfused_loop():
    from unidex_bench.specialists.networks import Actor, Critic
    from unidex_bench.specialists.ppo import load_optimizer_state, make_optimizer

    torch.manual_seed(0)
    actor, critic = Actor(5, 18, [8]), Critic(5, [8])
    params = [*actor.parameters(), *critic.parameters()]
    optim = make_optimizer(tiny_config(), actor, critic)
    assert all(g["fused"] for g in optim.param_groups)
    # a state saved by torch's per-tensor loop (fused None), moments and steps included
    unfused = torch.optim.Adam([dict(params=actor.parameters(), lr=3e-5), dict(params=critic.parameters(), lr=3e-4)])
    for p in params:
        p.grad = torch.randn_like(p)
    unfused.step()
    load_optimizer_state(optim, unfused.state_dict())
    assert all(g["fused"] and g["foreach"] is None for g in optim.param_groups)
    start = [p.detach().clone() for p in params]
    optim.step()  # the fused kernel continues the loop's moments: the same step to float rounding
    fused_step = [p.detach().clone() for p in params]
    with torch.no_grad():
        for p, p0 in zip(params, start):
            p.copy_(p0)
    unfused.step()
    for p, expected in zip(params, fused_step):
        torch.testing.assert_close(p, expected, rtol=1e-6, atol=1e-7)


def test_the_workers_numpy_actor_gives_the_modules_distribution():
    from unidex_bench.specialists.networks import Actor, ActorInference

    torch.manual_seed(0)
    for contact_slice in (None, (2, 6)):
        actor = Actor(12, 18, [64, 32], init_log_std=-2.0, contact_slice=contact_slice,
                      init_log_std_no_contact=None if contact_slice is None else -1.0)
        torch.nn.init.normal_(actor.body[-1].weight, std=0.3)  # the last layer starts at zero
        actor.norm.update(torch.randn(64, 12) * 3.0 + 1.0)
        inference = ActorInference(actor)
        obs = torch.randn(32, 12) * 8.0  # some features past the normalizer's clip
        obs[:, 2:6] = (torch.rand(32, 4) < 0.3).float()  # contact bits, all zero in some rows
        obs[:4, 2:6] = 0.0
        for row in obs:
            loc, scale = actor(row[None])
            loc_np, scale_np = inference(row.numpy())
            assert loc_np.shape == loc.shape and loc_np.dtype == torch.float32
            torch.testing.assert_close(loc_np, loc, rtol=1e-5, atol=1e-6)
            assert torch.equal(scale_np, scale)


def test_the_linear_schedule_anneals_the_actor_to_zero_at_the_last_update():
    from unidex_bench.specialists.ppo import actor_lr

    cfg = SpecialistConfig(**{**tiny_config(lr=1e-5, lr_schedule="linear").to_dict(), "updates": 4})
    assert [actor_lr(cfg, u) for u in range(4)] == pytest.approx([1e-5, 7.5e-6, 5e-6, 2.5e-6])
    assert actor_lr(tiny_config(lr=1e-5), 3) == 1e-5  # constant, the default
    with pytest.raises(ValueError, match="lr_schedule"):
        tiny_config(lr_schedule="cosine")


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="unknown object id"):
        SpecialistConfig(object_ids=["no_such_object"])
    with pytest.raises(ValueError, match="divisible"):
        SpecialistConfig(num_envs=1, rollout_steps=7, minibatches=2)
    with pytest.raises(ValueError, match="unknown SpecialistConfig keys"):
        SpecialistConfig.from_dict({"learning_rate": 1.0})


@pytest.mark.parametrize("candidate, outcomes, admitted, run", [
    (True, [True] * 5, True, 5),
    (True, [True, True, False, True, True], False, 3),  # stops at the first failure
    (False, [True] * 5, False, 0),  # a failed candidate is never verified
    (True, [True] * 4 + [False], False, 5),
])
def test_verification_filter_on_scripted_outcomes(candidate, outcomes, admitted, run):
    calls = []

    def rollout(j):
        calls.append(j)
        return outcomes[j]

    r = verify(candidate, rollout, rollouts=5)
    assert r.admitted is admitted and r.rollouts_run == run == len(calls)
    assert r.rollouts_succeeded == (run if admitted else max(0, run - 1))


def test_verification_perturbations_vary_and_are_seeded():
    v = VerificationConfig()
    p = [v.perturbation(123, j) for j in range(5)]
    assert len(set(p)) == 5 and p == [v.perturbation(123, j) for j in range(5)]
    assert all(abs(dx) <= 0.01 and abs(dy) <= 0.01 and abs(dyaw) <= math.radians(5) for dx, dy, dyaw in p)


class Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    """Two verified trajectories, collected with an interruption after the first."""
    out = tmp_path_factory.mktemp("dataset")
    cfg = CollectConfig(per_object=2, verification=VerificationConfig(rollouts=1), shard_size=1, references=REPLAY_SET)

    def stop(n):
        raise Interrupt

    with pytest.raises(Interrupt):
        collect_object(OBJ, "reference_replay", out, cfg, progress=False, on_kept=stop)
    first = kept_seeds(out / OBJ)
    summary = collect_object(OBJ, "reference_replay", out, cfg, progress=False)
    write_card(out, [summary])
    return out, first, summary


def test_interrupted_collection_resumes_without_duplicates_or_losses(dataset_dir):
    out, first, summary = dataset_dir
    seeds = kept_seeds(out / OBJ)
    assert len(first) == 1 and seeds[:1] == first
    assert len(seeds) == len(set(seeds)) == 2 and summary["kept"] == 2
    assert all(s >= COLLECT_SEED_BASE for s in seeds)
    # every candidate was counted once: kept + rejected = tried
    assert summary["candidates"] == summary["kept"] + summary["candidate_failures"] + summary["verification_rejections"]
    card = json.loads((out / "dataset_card.json").read_text())
    assert card["total_kept"] == 2 and card["objects"][0]["bytes"] > 0
    # a finished collection asked again does nothing
    again = collect_object(OBJ, "reference_replay", out, CollectConfig(per_object=2, references=REPLAY_SET), progress=False)
    assert again["candidates"] == summary["candidates"]


def test_the_kept_seeds_rebuild_the_same_trajectories_without_the_rejected_candidates_or_verification(
        dataset_dir, tmp_path, monkeypatch):
    import unidex_bench.specialists.collect as collect

    out, _, summary = dataset_dir
    seeds = summary["kept_seeds"]
    assert seeds == kept_seeds(out / OBJ)
    cfg = CollectConfig(per_object=2, verification=VerificationConfig(rollouts=1), shard_size=2, references=REPLAY_SET)
    # the first, finished (its shard sealed short of full), then resumed to both: another shard layout
    # than the collection's, the same trajectories
    regenerate_object(OBJ, "reference_replay", tmp_path / "rebuilt", seeds[:1], cfg, progress=False)
    rebuilt = regenerate_object(OBJ, "reference_replay", tmp_path / "rebuilt", seeds, cfg, progress=False)
    assert rebuilt["kept_seeds"] == seeds and rebuilt["kept"] == 2
    assert [len(s.episodes()) for s in shards(tmp_path / "rebuilt" / OBJ)] == [1, 1]
    assert trajectories_sha256(tmp_path / "rebuilt" / OBJ) == trajectories_sha256(out / OBJ)
    # a kept seed that fails when rolled out again (another processor's bits) stops the rebuild, keeping
    # what came before it, and a folder that holds other seeds is refused
    rollout = collect.RolloutEnv.run
    monkeypatch.setattr(collect.RolloutEnv, "run", lambda self, policy, seed, *a, **kw:
                        (False, None) if seed == seeds[1] else rollout(self, policy, seed, *a, **kw))
    with pytest.raises(RegenerationDiverged, match=f"kept seed {seeds[1]} fails"):
        regenerate_object(OBJ, "reference_replay", tmp_path / "diverged", seeds, cfg, progress=False)
    assert kept_seeds(tmp_path / "diverged" / OBJ) == seeds[:1]
    with pytest.raises(ValueError, match="not a prefix"):
        regenerate_object(OBJ, "reference_replay", tmp_path / "diverged", seeds[1:], cfg, progress=False)


def test_a_regenerated_dataset_card_names_the_objects_whose_trajectories_differ(dataset_dir, tmp_path):
    import shutil

    import h5py

    out, _, summary = dataset_dir
    previous = json.loads((out / "dataset_card.json").read_text())
    assert previous["cpu"] and len(previous["objects"][0]["content_sha256"]) == 64
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    card = json.loads(write_card(copy, [summary], previous=previous).read_text())
    assert card["regenerated"]["same"] == [OBJ] and card["regenerated"]["different"] == []
    # one stored number changed (what another processor's PhysX could do): the object differs
    with h5py.File(sorted((copy / OBJ).glob("shard_*.h5"))[0], "r+") as f:
        group = next(iter(f.keys()))
        f[group]["actions"][0, 0] += 1.0
    card = json.loads(write_card(copy, [summary], previous=previous).read_text())
    assert card["regenerated"]["different"] == [OBJ] and f"different for {OBJ}" in (copy / "README.md").read_text()
    # from another specialist the trajectories are not expected to match
    other = dict(summary, source=dict(summary["source"], checkpoint_sha256="0" * 64))
    card = json.loads(write_card(copy, [other], previous=previous).read_text())
    assert card["regenerated"]["not_comparable"] == [OBJ]


class _CountingPolicy:
    """Reference replay plus a constant residual, counting the control steps it is asked for."""

    obs_mode, control_mode, name = "state", "pd_wrist_fingertip_residual", "counting"

    def __init__(self, residual):
        self.residual, self.steps = np.asarray(residual, np.float32), 0

    def reset(self, num_envs, keys=None):
        self.n = num_envs

    def act(self, obs):
        self.steps += 1
        return np.tile(self.residual, (self.n, 1))


def test_rollouts_stop_once_decided_with_the_same_outcomes():
    from unidex_bench.evaluation.policy import ReferenceReplayPolicy
    from unidex_bench.references.sets import DEFAULT_REFERENCE_SET, reference_set_for_policy
    from unidex_bench.specialists.collect import RolloutEnv

    assert reference_set_for_policy(ReferenceReplayPolicy(), None) == DEFAULT_REFERENCE_SET
    env = RolloutEnv(OBJ, REPLAY_SET)
    lifted_away = np.zeros(18, np.float32)
    lifted_away[2] = 1.0  # the wrist 10 cm above the reference: it never closes on the object
    try:
        for residual, succeeds in [(np.zeros(18), True), (lifted_away, False)]:
            for record in (False, True):
                full, stopped = _CountingPolicy(residual), _CountingPolicy(residual)
                assert env.run(full, COLLECT_SEED_BASE, record=record)[0] is succeeds
                assert env.run(stopped, COLLECT_SEED_BASE, record=record, stop_when_decided=True)[0] is succeeds
                assert full.steps == 200
                if not succeeds:  # never lifted: out of reach once fewer than 60 steps are left
                    assert stopped.steps == 141
                elif record:  # a recorded success runs on, to be kept whole
                    assert stopped.steps == 200
                else:  # a verification rollout ends at its first success
                    assert 60 <= stopped.steps < 200
    finally:
        env.close()


def test_collection_keeps_the_same_trajectories_with_every_rollout_run_to_the_end(dataset_dir, tmp_path):
    out, _, summary = dataset_dir
    cfg = CollectConfig(per_object=2, verification=VerificationConfig(rollouts=1), shard_size=1, stop_when_decided=False,
                        references=REPLAY_SET)
    full = collect_object(OBJ, "reference_replay", tmp_path, cfg, progress=False)
    counts = ("kept", "candidates", "candidate_failures", "verification_rejections", "verification_rollouts",
              "verification_successes")
    assert {k: full[k] for k in counts} == {k: summary[k] for k in counts}
    assert kept_seeds(tmp_path / OBJ) == kept_seeds(out / OBJ)
    for a, b in zip(shards(tmp_path / OBJ), shards(out / OBJ)):
        for ea, eb in zip(a.episodes(), b.episodes()):
            np.testing.assert_array_equal(a.load(ea["episode_id"])["actions"], b.load(eb["episode_id"])["actions"])


def test_episode_restored_through_env_states_reproduces_observations(dataset_dir):
    import gymnasium as gym

    out, _, _ = dataset_dir
    shard = shards(out / OBJ)[0]
    meta, data = shard.read_json(), shard.load(0)
    ep = meta["episodes"][0]
    assert meta["env_info"]["env_kwargs"]["control_mode"] == ep["control_mode"] == "pd_wrist_fingertip_target"
    T = ep["elapsed_steps"]
    assert data["actions"].shape == (T, 21) and data["obs"]["pcd"].shape == (T + 1, 512, 6)
    assert data["obs"]["proprio"].shape == (T + 1, 42) and data["obs"]["contact"].shape == (T + 1, 4)
    env = gym.make(meta["env_info"]["env_id"], **meta["env_info"]["env_kwargs"])
    try:
        task = env.unwrapped

        def at(tree, t):
            return {k: at(v, t) if isinstance(v, dict) else torch.as_tensor(v[t:t + 1]) for k, v in tree.items()}

        env.reset(**ep["reset_kwargs"])
        for t in (0, T // 2, T - 40, T):
            task.set_state_dict(at(data["env_states"], t))
            obs = {k: v[0].numpy() for k, v in task.demonstration_obs().items()}
            for key in ("proprio", "contact", "object_id", "object_pose"):
                np.testing.assert_allclose(obs[key], data["obs"][key][t], atol=1e-5, err_msg=f"{key} at step {t}")
            # the 4 FK fingertip points and every label exactly; the FPS camera points as a set (ties in the
            # farthest-point order may flip at float precision)
            np.testing.assert_allclose(obs["pcd"][-4:], data["obs"]["pcd"][t][-4:], atol=1e-5)
            np.testing.assert_array_equal(obs["pcd"][:, 3:], data["obs"]["pcd"][t][:, 3:])
            a, b = obs["pcd"][:-4, :3], data["obs"]["pcd"][t][:-4, :3]
            d = np.linalg.norm(a[:, None] - b[None], axis=-1)
            assert max(d.min(0).mean(), d.min(1).mean()) < 2e-3, f"camera points at step {t}"
        # the stored targets replay open loop in pd_wrist_fingertip_target to the same final state
        env.reset(**ep["reset_kwargs"])
        for t in range(T):
            env.step(torch.as_tensor(data["actions"][t:t + 1]))
        np.testing.assert_allclose(task.obj.pose.raw_pose[0].numpy(), data["env_states"]["actors"]["object-0"][T][:7],
                                   atol=1e-4)
    finally:
        env.close()


def test_a_visuotactile_evaluation_env_observes_what_the_demonstration_recorded(dataset_dir):
    """What a point-cloud generalist trains on is what it sees when deployed: the evaluator's env (the
    visuo-tactile observation, the target control mode, no renderer) reset with a demonstration's seed
    observes its recorded step 0, and after the demonstration's first action its step 1."""
    import gymnasium as gym

    out, _, _ = dataset_dir
    shard = shards(out / OBJ)[0]
    ep, data = shard.read_json()["episodes"][0], shard.load(0)
    env = gym.make("UniDexGraspLift-v1", object_ids=[OBJ], obs_mode="visuotactile", control_mode="pd_wrist_fingertip_target",
                   reconfiguration_freq=1, reward_mode="none", reference=REPLAY_SET, render_backend="none")
    try:
        obs, _ = env.reset(**ep["reset_kwargs"])
        for t in (0, 1):
            for key in ("pcd", "proprio", "contact"):
                np.testing.assert_allclose(obs[key][0].numpy(), data["obs"][key][t], atol=1e-5, err_msg=f"{key} at step {t}")
            obs, *_ = env.step(torch.as_tensor(data["actions"][:1]))
    finally:
        env.close()


def test_corrupt_shard_gives_a_clear_error(dataset_dir, tmp_path):
    import shutil

    out, _, _ = dataset_dir
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    h5 = sorted((bad / OBJ).glob("shard_*.h5"))[0]
    h5.write_bytes(b"not an hdf5 file")
    with pytest.raises(TrajectoryFileError, match=h5.name + ".*delete the shard"):
        collect_object(OBJ, "reference_replay", bad, CollectConfig(per_object=3, references=REPLAY_SET), progress=False)
    with pytest.raises(TrajectoryFileError, match=h5.name):
        DemonstrationDataset(bad)
    bad_json = tmp_path / "bad_json"
    shutil.copytree(out, bad_json)
    (sorted((bad_json / OBJ).glob("shard_*.json"))[-1]).write_text("{")
    with pytest.raises(TrajectoryFileError, match="not a ManiSkill trajectory JSON"):
        DemonstrationDataset(bad_json)


def test_dataset_chunks_split_and_normalization(dataset_dir):
    out, _, _ = dataset_dir
    full = DemonstrationDataset(out, split="all", chunk=30, normalize=False)
    assert len(full) == 2 * 200
    item = full[199]  # the last step: one real action, 29 padded
    assert item["action"].shape == (30, 21) and item["action_is_pad"].sum() == 29
    torch.testing.assert_close(item["action"][0], item["action"][-1])
    assert item["pcd"].shape == (512, 6) and item["proprio"].shape == (42,) and item["contact"].shape == (4,)
    assert not full[0]["action_is_pad"].any()
    # a validation fraction between the two trajectories' split values: one each side
    values = sorted(split_value(r.object_id, r.seed) for r in full.trajectories)
    frac = sum(values) / 2
    train_ds = DemonstrationDataset(out, split="train", val_fraction=frac)
    val_ds = DemonstrationDataset(out, split="val", val_fraction=frac, stats=train_ds.stats)
    assert len(train_ds.trajectories) == len(val_ds.trajectories) == 1
    train_seeds = {r.seed for r in train_ds.trajectories}
    val_seeds = {r.seed for r in val_ds.trajectories}
    assert not train_seeds & val_seeds and len(train_seeds | val_seeds) == 2
    a = torch.stack([train_ds[i]["action"][0] for i in range(len(train_ds))])
    assert a.mean(0).abs().max() < 1e-3  # z-scored on its own statistics
    assert val_ds[0]["action"].abs().max() < 1e3 and torch.isfinite(val_ds[0]["proprio"]).all()
    batch = next(iter(torch.utils.data.DataLoader(train_ds, batch_size=4, shuffle=True)))
    assert batch["pcd"].shape == (4, 512, 6) and batch["action"].shape == (4, 30, 21)
    with pytest.raises(ValueError, match="training split's statistics"):
        DemonstrationDataset(out, split="val", val_fraction=frac)
    with pytest.raises(ValueError, match="no trajectories"):
        DemonstrationDataset(out, split="train", val_fraction=1.0)
    with pytest.raises(ValueError, match="unknown observation keys"):
        DemonstrationDataset(out, obs_keys=("rgb",))


def test_multitask_env_draws_objects_per_episode_and_steps():
    from unidex_bench.specialists.env import GraspLiftTorchRLEnv

    objects = [OBJ, "025_mug"]
    env = GraspLiftTorchRLEnv(objects, num_envs=1, seed=3, domain_randomization=False, augment_references=False)
    try:
        seen = []
        for _ in range(4):
            td = env.reset()
            seen.append(env._env.envs[0].unwrapped.object_specs[0].object_id)
        assert set(seen) == set(objects)
        td["action"] = torch.zeros(1, 18)
        out = env.step(td)["next"]
        assert out["observation"].shape == td["observation"].shape and out["reward"].shape == (1, 1)
        assert not out["done"].any()
    finally:
        env.close()


def test_tiny_multitask_run(tmp_path):
    cfg = SpecialistConfig(object_ids=[OBJ, "025_mug"], num_envs=1, rollout_steps=8, updates=1, hidden=[16],
                           minibatches=2, epochs=1, critic_warmup_updates=0, domain_randomization=False)
    assert cfg.multi_task
    out = train(cfg, tmp_path / "mt", progress_bar=False)
    policy = load_policy(str(out))
    assert policy.name == "multitask_rl" and json.loads((out / "config.json").read_text())["training"]["object_ids"] == cfg.object_ids


def test_maniskill_replay_converts_a_collected_shard(dataset_dir, tmp_path):
    """ManiSkill's trajectory tool, through `unidex-bench replay-trajectory`, turns a collected episode into
    another observation mode; the restored first state gives back the recorded proprioception."""
    import shutil
    import subprocess
    import sys

    import h5py

    out, _, _ = dataset_dir
    shard = shards(out / OBJ)[0]
    traj = tmp_path / "shard.h5"
    shutil.copy(shard.h5_path, traj)
    shutil.copy(shard.json_path, traj.with_suffix(".json"))
    cmd = [sys.executable, "-m", "unidex_bench.cli", "replay-trajectory", "--traj-path", str(traj), "--use-env-states",
           "-o", "state_baseline_contact", "--save-traj", "--allow-failure", "--count", "1", "-b", "physx_cpu"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    # the file is named after ManiSkill's obs_mode underneath our custom one (state_dict)
    (converted,) = [p for p in tmp_path.glob("shard.*.h5") if p != traj]
    with h5py.File(traj) as src, h5py.File(converted) as dst:
        name = next(iter(dst.keys()))
        T = src[f"{name}/actions"].shape[0]
        assert dst[f"{name}/obs/proprio"].shape == (T + 1, 42) and dst[f"{name}/obs/contact"].shape == (T + 1, 4)
        np.testing.assert_allclose(dst[f"{name}/obs/proprio"][0], src[f"{name}/obs/proprio"][0], atol=1e-6)


def test_episode_seeds_are_drawn_below_the_training_limit_and_their_generator_resumes():
    import gymnasium as gym

    from unidex_bench.evaluation.protocol import TRAIN_SEED_LIMIT
    from unidex_bench.specialists.env import ObjectSampler

    class Seeds(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (1,))
        action_space = gym.spaces.Box(-1, 1, (1,))

        def reset(self, *, seed=None, options=None):
            self.last = (seed, (options or {}).get("object_id"))
            return np.zeros(1, np.float32), {}

    a = ObjectSampler(Seeds(), ["004_sugar_box", "025_mug"], seed=3)
    draws = []
    for _ in range(20):
        a.reset()
        draws.append(a.unwrapped.last)
    assert all(0 <= s < TRAIN_SEED_LIMIT for s, _ in draws) and {o for _, o in draws} == {"004_sugar_box", "025_mug"}
    saved = a.rng_state
    a.reset()
    expected = a.unwrapped.last
    b = ObjectSampler(Seeds(), ["004_sugar_box", "025_mug"], seed=99)
    b.rng_state = saved
    b.reset()
    assert b.unwrapped.last == expected


def test_gpu_partial_resets_draw_seeds_below_the_training_limit():
    from unidex_bench.evaluation.protocol import TRAIN_SEED_LIMIT
    from unidex_bench.specialists.env import first_seeds, next_seeds

    rng = np.random.default_rng(0)
    current = np.array([10, 11, 12, 13])
    mask = np.array([False, True, False, True])
    out = next_seeds(current, mask, rng)
    assert out[0] == 10 and out[2] == 12 and (out[mask] != current[mask]).all()
    assert ((0 <= out) & (out < TRAIN_SEED_LIMIT)).all()
    # a resumed GPU run starts from seed + updates x sub-scenes: still training seeds, all distinct
    first = first_seeds(3 * 1000 + 120 * 8192, 8192)
    assert ((0 <= first) & (first < TRAIN_SEED_LIMIT)).all() and len(set(first.tolist())) == 8192


def test_training_curriculum_flags_are_checked_before_training(capsys):
    from unidex_bench.cli import main

    # reference weights weigh one object's references
    assert main(["train-multitask", "--objects", "021_bleach_cleanser", "025_mug", "--reference-weights", "1,1,1,1,3",
                 "--updates", "1"]) == 2
    assert "weighs one object's references" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train-specialist", "--object", "021_bleach_cleanser", "--residual-start-sd", "0.02,5"])
    assert "three numbers" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train-specialist", "--object", "021_bleach_cleanser", "--reference-weights", "1,-1,1,1,1"])
    assert "none negative" in capsys.readouterr().err
    with pytest.raises(ValueError, match="does not train on"):
        SpecialistConfig(object_ids=["021_bleach_cleanser"], reference_weights={"025_mug": [1] * 5})


def test_exploration_before_contact_has_its_own_std_and_the_checkpoint_still_loads(tmp_path):
    from unidex_bench.specialists.networks import Actor
    from unidex_bench.tasks.grasp_lift import state_slice

    actor = Actor(10, 2, [8], init_log_std=math.log(0.05), init_log_std_no_contact=math.log(0.3), contact_slice=(4, 8))
    obs = torch.zeros(2, 10)
    obs[1, 5] = 1.0  # one fingertip touches in the second observation
    loc, scale = actor(obs)
    assert torch.allclose(scale, torch.tensor([[0.3, 0.3], [0.05, 0.05]]), atol=1e-6)
    assert state_slice("pd_wrist_fingertip_residual", "extra/contact")[1] - state_slice(
        "pd_wrist_fingertip_residual", "extra/contact")[0] == 4
    cfg = tiny_config(init_log_std_no_contact=math.log(0.3))
    out = train(cfg, tmp_path / "run", progress_bar=False)
    policy = load_policy(str(out))  # the evaluator's loader knows the second scale
    assert policy.net.log_std_no_contact.exp().mean().item() == pytest.approx(0.3, rel=0.05)
    assert policy.act(np.zeros((1, policy.obs_dim), np.float32)).shape == (1, 18)


def test_fine_tuning_starts_from_a_checkpoints_actor_with_this_runs_exploration(tmp_path):
    from safetensors.torch import load_file

    from unidex_bench.paths import file_sha256

    first = train(tiny_config(), tmp_path / "first", progress_bar=False)
    # one critic-only update: the actor's layers stay as loaded (only its normalizer sees the new batch)
    cfg = SpecialistConfig(**{**tiny_config().to_dict(), "updates": 1, "init_actor_from": str(first),
                              "init_log_std": math.log(0.1)})
    tuned = train(cfg, tmp_path / "tuned", progress_bar=False)
    before, after = load_file(str(first / "model.safetensors")), load_file(str(tuned / "model.safetensors"))
    assert before["body.0.weight"].abs().sum() > 0
    for key in before:
        if key.startswith("body."):
            assert torch.equal(before[key], after[key]), key
    assert torch.allclose(after["log_std"].exp(), torch.full((18,), 0.1))  # this run's exploration, not the checkpoint's
    training = json.loads((tuned / "config.json").read_text())["training"]
    assert training["init_actor_from"] == str(first)
    assert training["init_actor_sha256"] == file_sha256(first / "model.safetensors")
    with pytest.raises(ValueError, match="does not exist"):
        train(tiny_config(init_actor_from=str(tmp_path / "nowhere")), tmp_path / "bad", progress_bar=False)
    with pytest.raises(ValueError, match="hidden"):
        train(SpecialistConfig(**{**tiny_config().to_dict(), "init_actor_from": str(first), "hidden": [16, 16]}),
              tmp_path / "bad2", progress_bar=False)


def test_the_logged_kl_of_two_policies_is_torchs_kl_of_their_gaussians():
    from unidex_bench.specialists.ppo import explained_variance, gaussian_kl

    g = torch.Generator().manual_seed(0)
    loc_p, loc_q = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g)
    scale_p, scale_q = torch.rand(5, 3, generator=g) + 0.1, torch.rand(5, 3, generator=g) + 0.1
    expected = torch.distributions.kl_divergence(torch.distributions.Normal(loc_p, scale_p),
                                                 torch.distributions.Normal(loc_q, scale_q)).sum(-1)
    assert torch.allclose(gaussian_kl(loc_p, scale_p, loc_q, scale_q), expected, atol=1e-6)
    assert gaussian_kl(loc_p, scale_p, loc_p, scale_p).abs().max() < 1e-6
    targets = torch.randn(100, generator=g)
    assert explained_variance(targets, targets) == 1.0 and abs(explained_variance(targets * 0 + targets.mean(), targets)) < 1e-6


def test_a_checkpoint_runs_on_the_task_version_it_was_trained_on_unless_asked(capsys):
    from unidex_bench.specialists.policy import SpecialistPolicy
    from unidex_bench.tasks.grasp_lift import state_layout
    from unidex_bench.tasks.versions import TASK_VERSION, task_version_for_policy

    layout = state_layout("pd_wrist_fingertip_residual")
    size = sum(n for _, n in layout)
    v3 = SpecialistPolicy(size, 18, [8], training=dict(task_version=3), obs_layout=layout)
    assert v3.trained_task_version == 3 and task_version_for_policy(v3) == 3
    assert task_version_for_policy(v3, 4) == 4 and "trained on task version 3" in capsys.readouterr().err
    unrecorded = SpecialistPolicy(size, 18, [8], obs_layout=layout)  # trained before runs recorded it
    assert unrecorded.trained_task_version is None and task_version_for_policy(unrecorded) == TASK_VERSION
    with pytest.raises(ValueError, match="task version 2"):
        task_version_for_policy(unrecorded, 2)


def test_the_command_lines_exploration_stds_set_the_actors_starting_log_stds():
    import argparse

    from unidex_bench.cli import training as training_commands

    parser = argparse.ArgumentParser()
    training_commands.add_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train-specialist", "--object", OBJ, "--exploration-std", "0.02",
                              "--exploration-std-no-contact", "0.15"])
    cfg = training_commands._specialist_config(args, [OBJ])
    assert math.isclose(math.exp(cfg.init_log_std), 0.02) and math.isclose(math.exp(cfg.init_log_std_no_contact), 0.15)
    default = training_commands._specialist_config(parser.parse_args(["train-specialist", "--object", OBJ]), [OBJ])
    assert default.init_log_std == SpecialistConfig().init_log_std and default.init_log_std_no_contact is None


def test_the_ablation_knobs_reach_the_update_and_a_reward_scale_scales_the_critics_targets_only():
    """--gamma, --max-grad-norm and --reward-scale set the configuration; the scale multiplies the rewards GAE
    reads (so the critic's targets), the logged reward stays unscaled; a run from before the setting
    resumes under its default and one with another scale does not."""
    import argparse

    from tensordict import TensorDict
    from torchrl.data import Bounded
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from unidex_bench.cli import training as training_commands
    from unidex_bench.specialists.ppo import _fixed, _ppo_update, build_modules, make_optimizer

    parser = argparse.ArgumentParser()
    training_commands.add_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train-specialist", "--object", OBJ, "--gamma", "0.95", "--max-grad-norm", "0.5",
                              "--reward-scale", "0.1"])
    cfg = training_commands._specialist_config(args, [OBJ])
    assert (cfg.gamma, cfg.max_grad_norm, cfg.reward_scale) == (0.95, 0.5, 0.1)
    with pytest.raises(ValueError, match="reward_scale must be positive"):
        SpecialistConfig(reward_scale=0.0)

    def targets(scale: float):
        c = SpecialistConfig(hidden=[8], minibatches=2, reward_scale=scale)
        torch.manual_seed(0)
        actor_net, critic_net, actor, critic = build_modules(c, 5, 3, Bounded(-1.0, 1.0, shape=(1, 3)))
        g = torch.Generator().manual_seed(1)
        obs = torch.randn(1, 8, 5, generator=g)
        flags = torch.zeros(1, 8, 1, dtype=torch.bool)
        batch = TensorDict(observation=obs, action=torch.rand(1, 8, 3, generator=g) * 1.8 - 0.9, success_once=flags,
                           done=flags, terminated=flags.clone(), truncated=flags.clone(),
                           next=TensorDict(observation=torch.randn(1, 8, 5, generator=g),
                                           reward=torch.rand(1, 8, 1, generator=g), done=flags.clone(),
                                           terminated=flags.clone(), truncated=flags.clone(), success_once=flags.clone(),
                                           batch_size=(1, 8)), batch_size=(1, 8))
        gae = GAE(gamma=c.gamma, lmbda=c.gae_lambda, value_network=critic, average_gae=False)
        loss = ClipPPOLoss(actor, critic, normalize_advantage=True)
        row = _ppo_update(c, batch, actor_net, critic_net, actor, gae, loss, make_optimizer(c, actor_net, critic_net),
                          train_actor=False)
        return row["reward_mean"], batch["next", "reward"], batch["value_target"] - batch["state_value"]

    mean1, reward1, adv1 = targets(1.0)
    mean10, reward10, adv10 = targets(10.0)
    assert mean1 == mean10  # logged unscaled
    assert torch.allclose(reward10, 10 * reward1) and not torch.allclose(adv10, adv1)
    old = {k: v for k, v in SpecialistConfig().to_dict().items() if k != "reward_scale"}
    assert _fixed(old) == _fixed(SpecialistConfig().to_dict())
    assert _fixed(SpecialistConfig(reward_scale=0.5).to_dict()) != _fixed(SpecialistConfig().to_dict())


class _SyntheticRollouts:
    """Transitions without a simulation, drawn from a generator whose state a saved run keeps: enough for
    the training loop's schedule and resume, which do not depend on what the data mean."""

    obs_dim, action_dim, device = 5, 3, torch.device("cpu")

    def __init__(self, *args, **kwargs):
        from torchrl.data import Bounded

        self.action_spec = Bounded(-1.0, 1.0, shape=(1, self.action_dim))
        self.count = 0

    def collect(self, actor_net, steps, reference_weights=None):
        from tensordict import TensorDict

        self.reference_weights = reference_weights
        g = torch.Generator().manual_seed(self.count)
        self.count += 1
        flags = torch.zeros(1, steps, 1, dtype=torch.bool)
        done = flags.clone()
        done[:, -1] = True  # one episode per rollout, following reference (rollout number mod 2)
        return TensorDict(
            object_index=torch.zeros(1, steps, dtype=torch.long),
            reference_index=torch.full((1, steps), (self.count - 1) % 2, dtype=torch.long),
            observation=torch.randn(1, steps, self.obs_dim, generator=g),
            action=torch.rand(1, steps, self.action_dim, generator=g) * 1.8 - 0.9,
            done=flags, terminated=flags.clone(), truncated=flags.clone(),
            next=TensorDict(observation=torch.randn(1, steps, self.obs_dim, generator=g),
                            reward=torch.rand(1, steps, 1, generator=g), done=done, terminated=flags.clone(),
                            truncated=done.clone(), success_once=done & (self.count % 2 == 1),  # reference 0 lifts
                            batch_size=(1, steps)),
            batch_size=(1, steps))

    def rng_states(self):
        return [dict(count=self.count)]

    def set_rng_states(self, states):
        self.count = states[0]["count"]

    def close(self):
        pass


def test_the_adaptive_schedule_follows_each_updates_exact_kl_and_resumes_its_rate(tmp_path, monkeypatch):
    """--adaptive-lr-kl: the actor's rate is divided by 1.5 past twice the target KL, multiplied by 1.5 below
    half of it, within [lr / 100, lr x 100], from the update's exact KL on the whole batch (logged as
    update_kl beside the distance from the zero residual); a warm-up update leaves it; a resumed run goes
    on from the saved rate. --adam-eps reaches the optimizer."""
    import argparse

    from unidex_bench.cli import training as training_commands
    from unidex_bench.specialists import ppo
    from unidex_bench.specialists.ppo import _fixed, adapted_lr, make_optimizer

    cfg = SpecialistConfig(**{**tiny_config(lr=1e-4, lr_schedule="adaptive", desired_kl=0.01).to_dict(),
                              "updates": 5, "rollout_steps": 32})
    assert adapted_lr(cfg, 1e-4, 0.05) == pytest.approx(1e-4 / 1.5)
    assert adapted_lr(cfg, 1e-4, 0.001) == pytest.approx(1.5e-4)
    assert adapted_lr(cfg, 1e-4, 0.01) == 1e-4
    assert adapted_lr(cfg, 9e-3, 0.0) == pytest.approx(1e-2) and adapted_lr(cfg, 1.1e-6, 1.0) == pytest.approx(1e-6)
    with pytest.raises(ValueError, match="critic its own"):
        SpecialistConfig(lr_schedule="adaptive", critic_lr=None)

    monkeypatch.setattr(ppo, "make_rollouts", lambda cfg, seed_offset=0, loop=None: _SyntheticRollouts())
    whole = read_progress(train(cfg, tmp_path / "whole", progress_bar=False))
    lrs = [r["actor_lr"] for r in whole]
    assert lrs[:2] == [1e-4, 1e-4]  # the critic's warm-up update (KL 0) does not move the rate
    assert whole[0]["update_kl"] == 0 and whole[0]["kl_from_zero_residual"] == 0  # the zero last layer
    for previous, row in zip(whole[1:], whole[2:]):
        assert row["actor_lr"] == pytest.approx(adapted_lr(cfg, previous["actor_lr"], previous["update_kl"]))
    assert whole[-1]["kl_from_zero_residual"] > 0 and len(set(lrs)) > 1
    assert lrs[3] != cfg.lr  # (so a resume that started over from lr would show)
    train(cfg, tmp_path / "cut", progress_bar=False, until_update=3)
    assert [r["actor_lr"] for r in read_progress(train(cfg, tmp_path / "cut", progress_bar=False))] == lrs

    parser = argparse.ArgumentParser()
    training_commands.add_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train-specialist", "--object", OBJ, "--adaptive-lr-kl", "0.003", "--adam-eps", "1e-5"])
    parsed = training_commands._specialist_config(args, [OBJ])
    assert (parsed.lr_schedule, parsed.desired_kl, parsed.adam_eps) == ("adaptive", 0.003, 1e-5)
    with pytest.raises(SystemExit):
        parser.parse_args(["train-specialist", "--object", OBJ, "--adaptive-lr-kl", "0.003", "--anneal-lr"])
    import torch.nn as nn

    optim = make_optimizer(parsed, nn.Linear(2, 2), nn.Linear(2, 2))
    assert all(group["eps"] == 1e-5 for group in optim.param_groups)
    old = {k: v for k, v in SpecialistConfig().to_dict().items() if k not in ("adam_eps", "desired_kl")}
    assert _fixed(old) == _fixed(SpecialistConfig().to_dict())  # runs from before these settings resume
    assert _fixed(SpecialistConfig(adam_eps=1e-5).to_dict()) != _fixed(SpecialistConfig().to_dict())


def test_the_reference_curriculum_draws_what_training_fails_on_and_resumes(tmp_path, monkeypatch):
    """Each finished episode moves its reference's running success; references are drawn in proportion to
    floor + (1 - floor) x (1 - success), unseen ones at 1; the state resumes; a saved state over other
    sets is refused; it cannot be combined with hand-set weights or run on the collector."""
    from unidex_bench.specialists import ppo
    from unidex_bench.specialists.checkpoint import load_trainer_state
    from unidex_bench.runs.logs import read_scalar
    from unidex_bench.specialists.curriculum import ReferenceCurriculum, reference_counts
    from unidex_bench.specialists.ppo import _fixed

    sizes = reference_counts([OBJ], "synthesized-v3")
    assert sizes[OBJ] >= 2
    curriculum = ReferenceCurriculum(sizes, floor=0.25, rate=0.5)
    assert curriculum.weights() == {OBJ: [1.0] * sizes[OBJ]}
    rollouts = _SyntheticRollouts()
    for _ in range(4):  # reference 0 lifts in every episode, reference 1 in none
        curriculum.observe(rollouts.collect(None, 4))
    w = curriculum.weights()[OBJ]
    assert w[0] == pytest.approx(0.25) and w[1] == pytest.approx(1.0) and w[2:] == [1.0] * (sizes[OBJ] - 2)
    again = ReferenceCurriculum.from_state(sizes, 0.25, 0.5, json.loads(json.dumps(curriculum.state())))
    assert again.weights() == curriculum.weights()
    with pytest.raises(ValueError, match="reference set changed"):
        ReferenceCurriculum.from_state({OBJ: sizes[OBJ] + 1}, 0.25, 0.5, curriculum.state())
    with pytest.raises(ValueError, match="drop reference_weights"):
        SpecialistConfig(reference_curriculum=True, reference_weights={"005_tomato_soup_can": [1.0] * sizes[OBJ]})
    with pytest.raises(ValueError, match="CPU backend"):
        SpecialistConfig(reference_curriculum=True, sim_backend="physx_cuda")

    made = []
    monkeypatch.setattr(ppo, "make_rollouts", lambda cfg, seed_offset=0, loop=None: made.append(_SyntheticRollouts()) or made[-1])
    cfg = SpecialistConfig(**{**tiny_config(reference_curriculum=True, curriculum_rate=0.5).to_dict(), "updates": 4})
    out = train(cfg, tmp_path / "run", progress_bar=False, until_update=3)
    saved = load_trainer_state(out)["curriculum"]["success"][OBJ]
    assert saved[0] == 1.0 and saved[1] == 0.0  # updates 1 and 3 followed reference 0, update 2 reference 1
    assert made[-1].reference_weights == {OBJ: [0.25, 1.0, *[1.0] * (sizes[OBJ] - 2)]}  # sent to update 3
    train(cfg, out, progress_bar=False)
    assert made[-1].reference_weights == {OBJ: [0.25, 1.0, *[1.0] * (sizes[OBJ] - 2)]}  # the saved state, resumed
    assert [v for _, v in read_scalar(out, f"reference_success_{OBJ}_1")] == [0.0, 0.0, 0.0]  # updates 2-4
    with pytest.raises(ValueError, match="worker rollouts"):  # before any rollout starts
        train(cfg, tmp_path / "collector", progress_bar=False, loop="collector")
    assert not (tmp_path / "collector" / "trainer_state.safetensors").exists()
    old = {k: v for k, v in SpecialistConfig().to_dict().items() if "curriculum" not in k}
    assert _fixed(old) == _fixed(SpecialistConfig().to_dict())  # runs from before the curriculum resume
    assert _fixed(SpecialistConfig(reference_curriculum=True).to_dict()) != _fixed(SpecialistConfig().to_dict())


def test_worker_rollouts_report_each_episodes_reference_and_draw_the_next_by_the_weights_sent():
    from unidex_bench.specialists.ppo import build_modules
    from unidex_bench.specialists.rollouts import WorkerRollouts

    rollouts = WorkerRollouts([OBJ], 1, seed=11, domain_randomization=False, augment_references=False,
                              reference="synthesized-v3")
    try:
        cfg = SpecialistConfig(object_ids=[OBJ], num_envs=1, hidden=[8])
        actor_net, *_ = build_modules(cfg, rollouts.obs_dim, rollouts.action_dim, rollouts.action_spec)
        first = rollouts.collect(actor_net, 4)  # uniform draws: the task's own
        assert first["object_index"].eq(0).all() and first["reference_index"].unique().numel() == 1
        k = int(first["reference_index"][0, 0])
        from unidex_bench.specialists.curriculum import reference_counts

        n = reference_counts([OBJ], "synthesized-v3")[OBJ]
        other = (k + 1) % n
        weights = [0.0] * n
        weights[other] = 1.0
        batch = rollouts.collect(actor_net, 200, reference_weights={OBJ: weights})
        refs, ends = batch["reference_index"][0], batch["next", "done"][0, :, 0].nonzero().flatten().tolist()
        assert ends and ends[-1] < 199  # the first episode ended inside this rollout, another began
        assert refs[:ends[0] + 1].eq(k).all() and refs[ends[0] + 1:].eq(other).all()  # from the next reset on
    finally:
        rollouts.close()
