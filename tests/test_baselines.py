"""The baseline zoo: models on the real observation shapes, PointNet++, masked loss, temporal
ensembling, exact resume, checkpoints through the evaluator, and a closed-loop overfit check."""

import json

import numpy as np
import pytest
import torch

from unidex_bench.baselines.act.configuration_act import ACTConfig, SetAbstractionConfig
from unidex_bench.baselines.act.modeling_act import ACTModel
from unidex_bench.baselines.act.pointnet2 import PointNet2Encoder, farthest_point_sample
from unidex_bench.baselines.common import BaselineConfig, LayoutError, TrainConfig
from unidex_bench.baselines.dataset import DemonstrationDataset
from unidex_bench.baselines.act.modeling_act import temporal_ensemble
from unidex_bench.baselines.registry import ZOO, build_model, family
from unidex_bench.baselines.train import train
from unidex_bench.evaluation.runner import failure_mode
from unidex_bench.evaluation.submission import load_policy
from unidex_bench.paths import baseline_config_path
from unidex_bench.baselines.dataset import split_value
from unidex_bench.specialists.collect import CollectConfig, VerificationConfig, collect_object, kept_seeds

OBJ = "005_tomato_soup_can"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two verified reference-replay demonstrations of the soup can, in the real format (scripted-v1's
    references, whose replays succeed, keep the collection short)."""
    out = tmp_path_factory.mktemp("demos")
    collect_object(OBJ, "reference_replay", out, CollectConfig(per_object=2, verification=VerificationConfig(rollouts=1),
                                                                references="scripted-v1"), progress=False)
    global VAL_FRACTION  # one trajectory each side of the train/validation split
    VAL_FRACTION = float(np.mean([split_value(OBJ, s) for s in kept_seeds(out / OBJ)]))
    return out


VAL_FRACTION = 0.5


def tiny(name: str, steps: int = 6, **model) -> BaselineConfig:
    """A zoo baseline's cpu configuration shrunk to test size."""
    cfg = BaselineConfig.load(baseline_config_path(name, "cpu"))
    fam = cfg.family
    small = dict(act=dict(d_model=32, nhead=2, dim_feedforward=64, enc_layers=1, vae_enc_layers=1,
                          pointnet=[dict(npoint=16, radius=0.05, nsample=8, mlp=[16]), dict(npoint=None, radius=0.0,
                                                                                           nsample=0, mlp=[32])]),
                 diffusion=dict(down_dims=[16, 32], diffusion_step_embed_dim=16, n_groups=4, num_inference_steps=4,
                                inference_scheduler="ddim"),
                 bct=dict(embed_dim=32, num_layers=1, num_heads=2))[fam]
    if not cfg.model.get("use_pcd", True) or fam != "act":
        small.pop("pointnet", None)
    cfg.model.update(small, **model)
    cfg.train = TrainConfig(steps=steps, batch_size=8, warmup_steps=2, val_every=3, save_every=3, val_batches=1,
                            val_fraction=VAL_FRACTION)
    return cfg


def test_zoo_configs_load_at_both_scales():
    for name in ZOO:
        for scale in ("cpu", "paper"):
            cfg = BaselineConfig.load(baseline_config_path(name, scale))
            assert cfg.name == name and cfg.scale == scale and "epoch" in cfg.epoch_note
            model_cfg, net = build_model(cfg.family, cfg.model)
            assert sum(p.numel() for p in net.parameters()) > 0
    # the paper's epochs, counted one sample per trajectory over 10,000 trajectories
    vt = BaselineConfig.load(baseline_config_path("act_pcd_contact", "paper"))
    assert vt.train.steps == 1500 * 10_000 // vt.train.batch_size
    assert BaselineConfig.load(baseline_config_path("act_state", "paper")).train.steps == 5000 * 10_000 // 64
    with pytest.raises(FileNotFoundError, match="baselines: .*act_pcd_contact"):
        baseline_config_path("act_pcd_contakt", "cpu")


@pytest.mark.parametrize("name", list(ZOO))
def test_every_baseline_trains_on_the_real_observation_shapes(name, demos):
    cfg = tiny(name)
    model_cfg, net = build_model(cfg.family, cfg.model)
    view = family(cfg.family).dataset_view(model_cfg)
    ds = DemonstrationDataset(demos, "all", normalize=False, **view)
    net.normalizer = type(net.normalizer)(ds.compute_stats())
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3, shuffle=True)))
    loss, parts = net.compute_loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and parts
    grads = [p.grad for p in net.parameters() if p.requires_grad]
    assert sum(g is not None and bool(g.abs().sum() > 0) for g in grads) > 0.8 * len(grads)
    # validation also measures the prediction deployment runs, which the loss does not
    net.eval()
    deployed = net.deployed_error(batch)
    assert np.isfinite(deployed) and deployed > 0
    if cfg.family == "act":  # z at the prior mean: exactly the chunk the policy executes
        chunk = net.normalizer.zscore("action", net.predict_chunk(batch))
        target = net.normalizer.zscore("action", batch["action"])
        valid = (~batch["action_is_pad"]).unsqueeze(-1).float()
        expected = float(((chunk - target).abs() * valid).sum() / (valid.sum() * chunk.shape[-1]))
        assert deployed == pytest.approx(expected, rel=1e-5)


def test_act_variants_see_what_the_paper_defines():
    pcd = torch.rand(2, 512, 6)
    pcd[:, 508:, 3:] = torch.tensor([0.0, 0.0, 1.0])  # every fingertip in contact
    variants = {n: ACTModel(ACTConfig(**{**f, "d_model": 16, "nhead": 2})) for n, (fam, f) in ZOO.items()
                if fam == "act" and f.get("use_pcd", True)}
    assert variants["act_pcd_only"].point_cloud(pcd).shape == (2, 508, 6)
    assert torch.equal(variants["act_pcd_contact"].point_cloud(pcd), pcd)
    assert torch.equal(variants["act_onehot_only"].point_cloud(pcd), pcd)
    token_only = variants["act_token_only"].point_cloud(pcd)
    assert token_only.shape == (2, 512, 6) and (token_only[:, 508:, 3:] == torch.tensor([0.0, 1.0, 0.0])).all()
    assert hasattr(variants["act_pcd_contact"], "contact_mlp") and hasattr(variants["act_token_only"], "contact_mlp")
    assert not hasattr(variants["act_onehot_only"], "contact_mlp") and not hasattr(variants["act_pcd_only"], "contact_mlp")
    assert ACTConfig(**ZOO["act_state_contact"][1]).obs_mode == "state_baseline_contact"
    with pytest.raises(ValueError, match="pcd_contact_labels needs pcd_fingertips"):
        ACTConfig(pcd_fingertips=False)


def test_proprio_dropout_replaces_the_token_in_training_only_and_leaves_the_default_model_unchanged():
    small = dict(d_model=16, nhead=2, dim_feedforward=32)
    torch.manual_seed(0)
    default = ACTModel(ACTConfig(**small))
    assert not any("proprio_absent" in k for k in default.state_dict())  # earlier checkpoints load as before
    torch.manual_seed(0)
    net = ACTModel(ACTConfig(**small, proprio_dropout=0.5))
    obs = dict(pcd=torch.rand(64, 512, 6), proprio=torch.rand(64, 42), contact=torch.zeros(64, 4))
    net.train()
    tokens = net.observation_tokens(obs)[0]
    absent = (tokens == net.proprio_absent).all(-1)
    assert 10 < int(absent.sum()) < 54  # about half the samples, each one whole token
    other = dict(obs, proprio=torch.rand(64, 42))
    torch.manual_seed(1)
    a = net.observation_tokens(obs)[0]
    torch.manual_seed(1)
    b = net.observation_tokens(other)[0]
    dropped = (a == net.proprio_absent).all(-1)
    assert torch.equal(a[dropped], b[dropped]) and not torch.equal(a[~dropped], b[~dropped])
    net.eval()
    assert not (net.observation_tokens(obs)[0] == net.proprio_absent).all(-1).any()  # deployment sees every token
    with pytest.raises(ValueError, match="proprio_dropout 1.0"):
        ACTConfig(proprio_dropout=1.0)


def test_pointnet_is_invariant_to_point_order():
    torch.manual_seed(0)
    levels = [SetAbstractionConfig(64, 0.05, 16, [32, 32, 64]), SetAbstractionConfig(16, 0.1, 16, [64, 128]),
              SetAbstractionConfig(None, 0.0, 0, [128])]
    enc = PointNet2Encoder(levels, in_features=3, out_dim=32).eval()
    pts = torch.cat([torch.rand(2, 512, 3) * 0.3, torch.rand(2, 512, 3)], -1)
    perm = torch.randperm(512)
    with torch.no_grad():
        a, b = enc(pts), enc(pts[:, perm])
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    # the first centroid is the point farthest from the centroid, whatever the order
    i, j = farthest_point_sample(pts[..., :3], 4), farthest_point_sample(pts[:, perm, :3], 4)
    torch.testing.assert_close(pts[0, i[0], :3], pts[0, perm][j[0], :3])


def test_masked_l1_ignores_padded_steps():
    cfg = ACTConfig(use_pcd=False, pcd_fingertips=False, pcd_contact_labels=False, contact_token=False,
                    state_object=True, d_model=16, nhead=2, dim_feedforward=32, enc_layers=1, vae_enc_layers=1,
                    dropout=0.0, kl_weight=0.0)
    net = ACTModel(cfg).eval()
    batch = dict(proprio=torch.rand(2, 42), object_id=torch.eye(15)[:2], object_pose=torch.rand(2, 7),
                 action=torch.rand(2, 30, 21), action_is_pad=torch.zeros(2, 30, dtype=torch.bool))
    batch["action_is_pad"][:, 20:] = True
    other = dict(batch, action=batch["action"].clone())
    other["action"][:, 20:] += 100.0  # only padded steps change
    torch.manual_seed(0)
    la = net.compute_loss(batch)[1]["l1"]
    torch.manual_seed(0)
    lb = net.compute_loss(other)[1]["l1"]
    assert la == pytest.approx(lb, abs=1e-6)
    other["action"][:, 19] += 1.0  # a real step changes the loss
    torch.manual_seed(0)
    assert net.compute_loss(other)[1]["l1"] > la + 1e-3


def test_temporal_ensembling_matches_a_hand_worked_example():
    k = 0.5
    # chunks of 3 steps, predicted at steps 0, 1, 2 (one env, 1-D actions): value = 10 * made_at + index
    preds = [torch.tensor([[[10.0 * s + i] for i in range(3)]]) for s in range(3)]
    # at step 2: step-0 chunk gives its element 2 (2.0), step-1 gives element 1 (11.0), step-2 element 0 (20.0)
    w = np.exp(-k * np.arange(3))
    expected = (w * np.array([2.0, 11.0, 20.0])).sum() / w.sum()
    assert float(temporal_ensemble(preds, k)[0, 0]) == pytest.approx(expected)
    assert float(temporal_ensemble(preds[:1], k)[0, 0]) == 0.0  # one prediction: its first step


def test_failure_modes():
    assert failure_mode(True, None, True, 0.3) is None
    assert failure_mode(False, "policy act failed", True, 0.3) == "error"
    assert failure_mode(False, None, False, 0.0) == "never_touched"
    assert failure_mode(False, None, True, 0.01) == "touched_not_lifted"
    assert failure_mode(False, None, True, 0.1) == "lifted_below_0.20m"
    assert failure_mode(False, None, True, 0.25) == "dropped_before_3s"


def _weights(path):
    from safetensors.torch import load_file

    return load_file(str(path / "model.safetensors"))


@pytest.mark.parametrize("name", ["act_state", "diffusion_policy"])
def test_training_resumes_to_the_same_result(name, demos, tmp_path):
    cfg = tiny(name, steps=6)
    whole = train(cfg, demos, tmp_path / "whole", progress=False)
    part = tmp_path / "part"
    train(cfg, demos, part, progress=False, max_steps=3)  # as if killed after the step-3 checkpoint
    assert json.loads((part / "config.json").read_text())["training"]["step"] == 3
    train(cfg, demos, part, progress=False)
    a, b = _weights(whole), _weights(part)
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0, msg=key)
    rows = (part / "logs" / "scalars" / "train_loss.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == [3, 6]  # every 10th step and at each stop, once each
    assert (part / "loss_curve.png").is_file()
    from unidex_bench.runs.logs import read_scalar

    deployed = read_scalar(part, "val_deployed_error")  # what deployment runs, beside the loss
    assert [s for s, _ in deployed] == [s for s, _ in read_scalar(part, "val_loss")] != []
    assert all(np.isfinite(v) and v > 0 for _, v in deployed)
    other = tiny(name, steps=7)
    with pytest.raises(ValueError, match="another configuration.*steps"):
        train(other, demos, part, progress=False)


def test_time_budget_counts_the_minutes_of_each_run(demos, tmp_path):
    """A resumed run gets its own budget: an earlier run's hour must not stop it after one step."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    cfg = tiny("act_state", steps=4)
    out = train(cfg, demos, tmp_path / "run", progress=False, max_steps=2)
    state = out / "trainer_state.safetensors"
    with safe_open(str(state), "pt") as f:  # as if the first run had trained for an hour
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, str(state), dict(meta, wall_s="3600.0"))
    cfg.train.time_budget_min = 5.0
    train(cfg, demos, out, progress=False)
    info = json.loads((out / "config.json").read_text())["training"]
    with safe_open(str(state), "pt") as f:  # unrounded: two tiny steps may add under the card's 0.1 s
        wall = float(f.metadata()["wall_s"])
    assert info["step"] == 4 and wall > 3600 and info["wall_s"] >= 3600


def test_train_baseline_takes_a_training_seed_into_its_own_run(demos, tmp_path, monkeypatch):
    from unidex_bench.cli import main

    cfg = tiny("act_state", steps=2)
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(cfg.to_dict()))
    monkeypatch.chdir(tmp_path)
    for seed in ([], ["--seed", "3"]):
        assert main(["train-baseline", "--config", str(path), "--data", str(demos), *seed]) in (0, None)
    first, second = tmp_path / "outputs/baselines/act_state_cpu", tmp_path / "outputs/baselines/act_state_cpu_seed3"
    assert json.loads((first / "config.json").read_text())["training"]["config"]["train"]["seed"] == 0
    assert json.loads((second / "config.json").read_text())["training"]["config"]["train"]["seed"] == 3
    a, b = _weights(first), _weights(second)
    assert any(not torch.equal(a[k], b[k]) for k in a)  # another initialization and batch order


def test_checkpoints_keep_their_statistics_and_refuse_other_layouts(demos, tmp_path):
    out = train(tiny("act_pcd_contact", steps=2), demos, tmp_path / "ckpt", progress=False)
    policy = load_policy(str(out))
    config = json.loads((out / "config.json").read_text())
    assert config["layout"] == {"pcd": [512, 6], "proprio": [42], "contact": [4]}
    ds = DemonstrationDataset(demos, "train", VAL_FRACTION, normalize=False)
    torch.testing.assert_close(policy.net.normalizer.action_mean, torch.as_tensor(ds.compute_stats()["action_mean"]))
    policy.reset(2, [1, 2])
    obs = dict(pcd=np.zeros((2, 512, 6), np.float32), proprio=np.zeros((2, 42), np.float32),
               contact=np.zeros((2, 4), np.float32))
    assert policy.act(obs).shape == (2, 21)
    with pytest.raises(LayoutError, match="pcd.*\\(508, 6\\).*visuotactile"):
        policy.act(dict(obs, pcd=np.zeros((2, 508, 6), np.float32)))
    with pytest.raises(LayoutError, match="no key 'pcd'.*obs_mode='visuotactile'"):
        policy.act(dict(proprio=obs["proprio"], object_id=np.zeros((2, 15)), object_pose=np.zeros((2, 7))))
    assert policy.metadata()["temporal_ensemble"] is True


def test_act_chunks_are_executed_open_loop_without_ensembling(demos, tmp_path):
    out = train(tiny("act_state", steps=2), demos, tmp_path / "ckpt", progress=False)
    policy = load_policy(str(out))
    policy.temporal_ensemble = False
    calls = []
    predict = policy.net.predict_chunk
    policy.net.predict_chunk = lambda x: calls.append(1) or predict(x)
    obs = dict(proprio=np.zeros((1, 42), np.float32), object_id=np.eye(15, dtype=np.float32)[:1],
               object_pose=np.zeros((1, 7), np.float32))
    policy.reset(1, [0])
    for _ in range(31):
        policy.act(obs)
    assert len(calls) == 2  # steps 0 and 30
    policy.temporal_ensemble = True
    policy.reset(1, [0])
    calls.clear()
    for _ in range(5):
        policy.act(obs)
    assert len(calls) == 5


def test_diffusion_and_bct_rollouts_are_per_trial(demos, tmp_path):
    for name in ("diffusion_policy", "bc_transformer"):
        policy = load_policy(str(train(tiny(name, steps=2), demos, tmp_path / name, progress=False)))
        obs = dict(proprio=np.random.default_rng(0).normal(size=(2, 42)).astype(np.float32),
                   object_id=np.eye(15, dtype=np.float32)[[2, 2]], object_pose=np.zeros((2, 7), np.float32))
        policy.reset(2, [11, 12])
        both = [policy.act(obs) for _ in range(3)]
        policy.reset(1, [12])  # the second trial alone gives its actions from the batch of two
        alone = [policy.act({k: v[1:] for k, v in obs.items()}) for _ in range(3)]
        for a, b in zip(both, alone):
            np.testing.assert_allclose(a[1:], b, atol=1e-4)


def test_a_tiny_checkpoint_runs_through_the_evaluator(demos, tmp_path):
    from unidex_bench.evaluation.run import run_evaluation

    out = train(tiny("act_pcd_contact", steps=2), demos, tmp_path / "ckpt", progress=False)
    table = run_evaluation(str(out), [OBJ], 1, 2, 1, tmp_path / "lb", quiet=True, device="cpu")
    assert int(table["trials"].sum()) == 2
    (run_file,) = (tmp_path / "lb" / "runs").glob("act_pcd_contact_1x2_*.json")  # ends in the identity hash
    result = json.loads(run_file.read_text())
    assert result["policy"]["temporal_ensemble"] is True and result["policy"]["obs_mode"] == "visuotactile"
    records = [json.loads(l) for l in (tmp_path / "lb" / "records" / f"{run_file.stem}.jsonl").read_text().splitlines()]
    assert all(r["error"] is None for r in records)
    assert all((r["failure"] is None) == r["success_once"] for r in records)
    run_evaluation(str(out), [OBJ], 1, 1, 1, tmp_path / "lb", quiet=True, device="cpu", temporal_ensemble=False)
    (no_te,) = (tmp_path / "lb" / "runs").glob("act_pcd_contact_1x1_no_te_*.json")
    assert json.loads(no_te.read_text())["policy"]["temporal_ensemble"] is False


def test_a_small_act_overfit_on_demonstrations_reproduces_one_closed_loop(demos, tmp_path):
    """State ACT trained on two demonstrations, then rolled out in simulation on one episode's seed."""
    import gymnasium as gym

    cfg = tiny("act_state", steps=400, d_model=64, nhead=4, dim_feedforward=128, dropout=0.0)
    cfg.train = TrainConfig(steps=400, batch_size=32, lr=1e-3, warmup_steps=20, val_every=400, save_every=400,
                            val_fraction=0.0, ema_power=0.5)
    policy = load_policy(str(train(cfg, demos, tmp_path / "overfit", progress=False)))
    # the checkpoint records the reference set its demonstrations were collected on: the evaluator's default
    recorded = json.loads((tmp_path / "overfit" / "config.json").read_text())["training"]["dataset"]["reference_set"]
    assert recorded == policy.trained_reference_set == "scripted-v1"
    seed = json.loads(next((demos / OBJ).glob("shard_*.json")).read_text())["episodes"][0]["episode_seed"]
    env = gym.make("UniDexGraspLift-v1", object_ids=[OBJ], obs_mode="state_baseline",
                   control_mode="pd_wrist_fingertip_target", reconfiguration_freq=1, reward_mode="none",
                   reference="scripted-v1")
    try:
        obs, _ = env.reset(seed=seed)
        policy.reset(1, [seed])
        success = False
        for _ in range(200):
            action = policy.act({k: v.numpy() for k, v in obs.items()})
            obs, _, _, _, info = env.step(torch.as_tensor(action))
            success |= bool(info["success"][0])
        assert success, f"lift {float(info['lift_height'][0]):.3f} m"
    finally:
        env.close()


def test_deployment_fps_equals_the_batched_torch_fps():
    from unidex_bench.baselines.act.pointnet2 import _fps_torch

    xyz = torch.rand(3, 512, 3)
    start = ((xyz - xyz.mean(1, keepdim=True)) ** 2).sum(-1).argmax(-1)
    torch.testing.assert_close(farthest_point_sample(xyz, 64), _fps_torch(xyz, 64, start))
    big = torch.rand(9, 512, 3)  # the batched path
    assert farthest_point_sample(big, 64)[:, 0].tolist() == ((big - big.mean(1, keepdim=True)) ** 2).sum(-1).argmax(-1).tolist()


def test_videos_of_the_first_trials_are_recorded(demos, tmp_path):
    from unidex_bench.evaluation.protocol import trials
    from unidex_bench.evaluation.videos import record_videos

    policy = load_policy(str(train(tiny("act_state", steps=2), demos, tmp_path / "ckpt", progress=False)))
    written = record_videos(policy, trials([OBJ], 1, 3), tmp_path / "videos", per_object=1)
    assert len(written) == 1 and written[0].is_file() and written[0].stat().st_size > 1000
    assert written[0].name.startswith(f"{OBJ}_") and written[0].suffix == ".mp4"


def test_act_inference_in_bf16_and_compiled_stays_close_and_is_recorded(demos, tmp_path):
    out = train(tiny("act_pcd_contact", steps=2), demos, tmp_path / "ckpt", progress=False)
    rng = np.random.default_rng(3)
    pcd = np.zeros((2, 512, 6), np.float32)
    pcd[..., :3] = rng.uniform(-0.2, 0.2, size=(2, 512, 3))
    pcd[:, :508, 3], pcd[:, 508:, 4] = 1.0, 1.0
    obs = dict(pcd=pcd, proprio=rng.normal(size=(2, 42)).astype(np.float32), contact=np.eye(4, dtype=np.float32)[:2])

    def first_actions(policy):
        policy.reset(2, [1, 2])
        return np.stack([policy.act(obs) for _ in range(3)])

    reference = load_policy(str(out))
    expected = first_actions(reference)
    fast = load_policy(str(out))
    fast.configure_inference("bf16")
    assert fast.net.queries.dtype == torch.bfloat16
    assert fast.net.normalizer.action_mean.dtype == torch.float32  # statistics keep fp32
    got = first_actions(fast)
    assert got.dtype == np.float32
    # bf16 keeps 8 mantissa bits: a few mm on targets of order 0.1-1 m, far below the demos' spread
    np.testing.assert_allclose(got, expected, atol=0.02)
    assert fast.metadata()["inference_precision"] == "bf16" and "inference_precision" not in reference.metadata()
    with pytest.raises(ValueError, match="load the checkpoint again"):
        fast.configure_inference("fp32")
    compiled = load_policy(str(out))
    compiled.configure_inference("fp32", compile=True)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    np.testing.assert_allclose(first_actions(compiled), expected, atol=1e-4)
    # dynamo really captured the blocks (each PointNet++ level's MLP + pool, encoder, decoder): a
    # compile that silently captures nothing must not pass for a compiled run
    blocks = len(compiled.net.pointnet.levels) + 2
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] - graphs >= blocks
    assert compiled.metadata()["compiled"] is True
    dp = load_policy(str(train(tiny("diffusion_policy", steps=2), demos, tmp_path / "dp", progress=False)))
    with pytest.raises(ValueError, match="ACT settings.*diffusion"):
        dp.configure_inference("bf16")


def test_selection_chooses_an_act_checkpoints_ensembling_on_training_seeds_and_deploys_it(demos, tmp_path):
    from unidex_bench.evaluation.select import select_checkpoint

    out = train(tiny("act_state", steps=2), demos, tmp_path / "run", progress=False)
    summary = select_checkpoint(out, ["005_tomato_soup_can"], trials=1, workers=1, progress=False)
    rows = {r["checkpoint"]: r for r in summary["checkpoints"]}
    assert set(rows) == {"last_not_ensembled", "last_ensembled"} and summary["last_settings"] == list(rows)
    assert [rows[k]["temporal_ensemble"] for k in ("last_not_ensembled", "last_ensembled")] == [False, True]
    assert all(r["trials"] == 1 for r in rows.values())
    chosen = load_policy(summary["selected"])  # what deploys is what was chosen, with the same weights
    assert chosen.temporal_ensemble is summary["temporal_ensemble"] == rows[summary["chosen"]]["temporal_ensemble"]
    assert chosen.checkpoint_sha256 == load_policy(str(out)).checkpoint_sha256
    assert chosen.trained_task_version == json.loads((demos / OBJ / "shard_000.json").read_text())[
        "env_info"]["env_kwargs"]["task_version"]  # evaluated on the task its demonstrations came from
    assert json.loads((tmp_path / "run" / "selected" / "config.json").read_text())["selection"]["chosen"] == summary["chosen"]


def test_a_dataset_larger_than_its_cache_streams_window_by_window(demos):
    """Below the dataset's size the cache thrashes under a global shuffle (a whole trajectory read per
    item); the windowed epoch order reads each trajectory once per epoch and still serves every item once."""
    from unidex_bench.baselines.dataset import windowed_order

    rng = np.random.default_rng(0)
    lengths, sizes = rng.integers(5, 40, size=30), rng.integers(10, 100, size=30)
    order = windowed_order(lengths, sizes, 250, np.random.default_rng(1))
    assert sorted(order) == list(range(int(lengths.sum())))  # every item once
    owner = np.repeat(np.arange(30), lengths)[order]
    blocks, seen = [], set()
    for t in owner:  # each trajectory's items form part of one window, and windows fit the budget
        if not blocks or t not in blocks[-1] and sum(sizes[list(blocks[-1] | {t})]) > 250:
            assert t not in seen
            blocks.append(set())
        blocks[-1].add(t)
        seen.add(t)
    assert all(sum(sizes[list(b)]) <= 250 for b in blocks) and len(blocks) > 1

    whole = DemonstrationDataset(demos, "all", normalize=False)
    one = whole.trajectory_bytes(0)
    ds = DemonstrationDataset(demos, "all", normalize=False, cache_bytes=max(one, whole.trajectory_bytes(1)))
    assert whole.fits_cache() and not ds.fits_cache()
    reads = []
    load = ds._load
    ds._load = lambda i, keys=("actions",): reads.append(i) or load(i, keys)
    items = [ds[int(k)] for k in ds.epoch_order(np.random.default_rng(0))]
    assert len(items) == len(ds) and sorted(reads) == [0, 1]  # one read per trajectory per epoch
    reads.clear()
    for k in np.random.default_rng(0).permutation(len(ds))[:40]:  # what a global shuffle does to this cache
        ds[int(k)]
    assert len(reads) > 10


def test_per_object_takes_each_objects_first_kept_demonstrations_and_refuses_more_than_it_holds(demos):
    """A data-scaling curve's points are nested: N per object is the first N that collection kept."""
    first = DemonstrationDataset(demos, "all", normalize=False, per_object=1)
    assert [t.seed for t in first.trajectories] == kept_seeds(demos / OBJ)[:1]
    both = DemonstrationDataset(demos, "all", normalize=False, per_object=2)
    assert [t.seed for t in both.trajectories] == kept_seeds(demos / OBJ)
    with pytest.raises(ValueError, match=r"per_object=3 .*'005_tomato_soup_can': 2.*--per-object 3"):
        DemonstrationDataset(demos, "all", normalize=False, per_object=3)
    cfg = tiny("act_state", steps=1)
    cfg.train.per_object = 1
    cfg.train.val_fraction = 0.0
    from unidex_bench.baselines.train import dataset_fingerprint, datasets

    train_ds, val_ds = datasets(cfg, demos, build_model(cfg.family, cfg.model)[0])
    assert val_ds is None and dataset_fingerprint(train_ds)["per_object"] == 1
    assert dataset_fingerprint(train_ds)["trajectories"] == 1
    # the task version the demonstrations were collected on travels with the checkpoint
    import dataclasses

    from unidex_bench.tasks.versions import TASK_VERSION

    assert dataset_fingerprint(train_ds)["task_version"] == TASK_VERSION
    train_ds.trajectories = train_ds.trajectories + [dataclasses.replace(train_ds.trajectories[0], task_version=3)]
    with pytest.raises(ValueError, match=r"task versions \[3, 4\].*one version"):
        dataset_fingerprint(train_ds)


def test_grasp_families_count_what_the_demonstrations_teach_and_what_the_deployed_prediction_commands(demos, tmp_path):
    """A policy that commands the demonstration's own targets follows its family at the closing step with
    no error; one that commands them mirrored through the object follows another side; a trained
    checkpoint's real deployment runs through the same measurement."""
    import importlib.util

    from unidex_bench.baselines.grasp_modes import demonstration_families, deployed_families
    from unidex_bench.references.families import set_families
    from unidex_bench.references.sets import resolve_reference_set

    ds = DemonstrationDataset(demos, "all", normalize=False, obs_keys=("proprio", "object_pose"))
    pools = {OBJ: resolve_reference_set("scripted-v1").pool(OBJ)}
    taught = demonstration_families(ds, pools)
    refs = [t.reference_index for t in ds.trajectories]
    assert taught == {OBJ: {set_families(pools)[OBJ][refs[0]]: 2}}

    class Replays:  # the demonstrations' own targets, optionally mirrored through the object
        layout = {"proprio": [42]}

        def __init__(self, mirrored):
            self.arrays = [ds._load(i, ("actions", "object_pose")) for i in range(len(ds.trajectories))]
            self.mirrored = mirrored

        def reset(self, n, keys=None):
            self.t = 0

        def act(self, obs):
            out = np.stack([a["actions"][min(self.t, len(a["actions"]) - 1)] for a in self.arrays]).astype(np.float64)
            if self.mirrored:
                centre = np.stack([a["object_pose"][min(self.t, len(a["actions"]) - 1), :3] for a in self.arrays])
                out[:, 0:2] = 2 * centre[:, 0:2] - out[:, 0:2]
            self.t += 1
            return out

    (row,) = deployed_families(Replays(False), ds, pools)
    assert json.loads(json.dumps(row)) == row  # plain JSON, as a scaling point writes it
    assert (row["same"], row["other"] + row["neither"], row["demonstration_follows_reference"]) == (2, 0, 2)
    assert row["median_wrist_error_m"] == 0.0
    (row,) = deployed_families(Replays(True), ds, pools)
    assert row["same"] == 0 and row["other"] + row["neither"] == 2 and row["median_wrist_error_m"] > 0.05
    with pytest.raises(ValueError, match="object_pose"):
        deployed_families(Replays(False), DemonstrationDataset(demos, "all", normalize=False, obs_keys=("proprio",)),
                          pools)

    out = train(tiny("act_pcd_contact", steps=2), demos, tmp_path / "run", progress=False)
    spec = importlib.util.spec_from_file_location("deployed", "scripts/deployed_grasp_families.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    result = script.measure(out, demos, split="val")
    assert result["reference_set"] == "scripted-v1" and sum(result["taught"][OBJ].values()) == 1
    (row,) = result["deployed"]
    assert row["trajectories"] == 1 and row["same"] + row["other"] + row["neither"] == 1
    assert "| 005_tomato_soup_can |" in script.table(result)


def test_training_under_bf16_autocast_keeps_fp32_weights_and_records_its_precision(demos, tmp_path):
    from safetensors.torch import load_file

    cfg = tiny("act_pcd_contact", steps=2)
    cfg.train.precision = "bf16"
    out = train(cfg, demos, tmp_path / "bf16", progress=False)
    assert json.loads((out / "config.json").read_text())["training"]["config"]["train"]["precision"] == "bf16"
    assert {v.dtype for v in load_file(str(out / "model.safetensors")).values() if v.is_floating_point()} == {torch.float32}
    cfg.train.precision = "fp16"
    with pytest.raises(ValueError, match="train.precision 'fp16'"):
        train(cfg, demos, tmp_path / "fp16", progress=False)


def test_scene_sensitivity_tells_a_policy_that_follows_the_scene_from_one_that_follows_proprioception():
    """The scene swap of scripts/teacher_forced_errors.py: slope 1 for a policy whose wrist target is the
    object's place seen in the cloud, 0 for one that copies the wrist from proprioception; and the cloud
    probe's ridge regression recovers a linear target."""
    import importlib.util
    from types import SimpleNamespace

    spec = importlib.util.spec_from_file_location("teacher_forced", "scripts/teacher_forced_errors.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    rng = np.random.default_rng(0)
    arrays, trajectories = [], []
    for i in range(12):
        place = np.r_[rng.uniform(-0.15, 0.15, 2), 0.05, 1.0, 0.0, 0.0, 0.0].astype(np.float32)
        pcd = np.zeros((3, 512, 6), np.float32)
        pcd[:, :, :2] = place[:2] + rng.normal(0, 0.01, (3, 512, 2))
        arrays.append(dict(actions=np.zeros((3, 21), np.float32), pcd=pcd, object_pose=np.tile(place, (3, 1)),
                           proprio=rng.normal(0, 0.1, (3, 42)).astype(np.float32)))
        trajectories.append(SimpleNamespace(object_id=f"obj{i % 2}"))

    class Follows:
        layout = ("pcd", "proprio")

        def __init__(self, scene: bool):
            self.scene = scene

        def reset(self, n, keys=None):
            pass

        def act(self, obs):
            action = np.zeros((len(obs["proprio"]), 21), np.float32)
            action[:, :2] = obs["pcd"][:, :, :2].mean(1) if self.scene else obs["proprio"][:, 23:25]
            return action

    ds = SimpleNamespace(trajectories=trajectories)
    scene = script.scene_sensitivity(Follows(True), ds, arrays, steps=(0, 2), batch=5)
    copycat = script.scene_sensitivity(Follows(False), ds, arrays, steps=(0, 2), batch=5)
    assert all(abs(s - 1.0) < 0.02 for s in scene.values()) and all(s == 0.0 for s in copycat.values())

    spec = importlib.util.spec_from_file_location("cloud_probe", "scripts/cloud_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    x = rng.normal(size=(300, 8))
    y = x[:, :2] * 0.05 + 0.01
    fit = probe.ridge_probe(x[:150], y[:150], x[150:200], y[150:200], x[200:], y[200:])
    assert fit["median_cm"] < 0.05 and fit["ridge"] == min(probe.RIDGE_STRENGTHS)
