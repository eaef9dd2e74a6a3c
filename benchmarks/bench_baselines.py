"""Baseline zoo throughput: training samples/s and inference ms per control step, per family, at the
``cpu`` and ``paper`` scales, batch 1 and batch = evaluator workers (2).

Inference is timed as the evaluator calls it: ``BaselinePolicy.act`` on one observation per env per
control step, ACT with temporal ensembling on (one chunk prediction per step). The reference, measured
in the same run, is the eager path: the plain fp32 model's prediction in ``torch.no_grad`` (for ACT its
``predict_chunk``; for DP one plan sampled every ``action_horizon`` steps, averaged per step; for BC-T
one forward), on one core. Three paths are timed against it: ``fp32`` (the evaluator's default:
``BaselinePolicy.act`` in inference mode), and for the ACT baselines named by ``--fast`` ``bf16``
(weights cast to bf16, ``evaluate --precision bf16``) and ``bf16+compile`` (also the dense blocks
compiled, ``evaluate --precision bf16 --compile``; its compile time is printed, not timed). Ratios are
eager ms / path ms. Training of the baselines named by ``--fast-train`` is also timed in fp32 (today's
path, the reference) and under bf16 autocast (``train.precision: bf16``), alternating. Goal: the fast path of PCD+Contact at paper size >= 1.5x the eager reference and
<= 25 ms per step on one core, batch 1. bf16 is fast only where the CPU has bf16 matrix units (AMX or
AVX512-BF16); the first line says which features this CPU has.

    .venv/bin/python benchmarks/bench_baselines.py [--scales cpu paper] [--only act_pcd_contact ...] [--fast ...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from unidex_bench.baselines.common import BaselineConfig, layout_of
from unidex_bench.baselines.policy import BaselinePolicy, inference_features
from unidex_bench.baselines.registry import ZOO, build_model, family, model_config
from unidex_bench.paths import baseline_config_path


def fake_obs(layout: dict, n: int, rng) -> dict:
    obs = {}
    for k, shape in layout.items():
        x = rng.uniform(-0.3, 0.3, size=(n, *shape)).astype(np.float32)
        if k == "pcd":
            x[..., 3:] = 0.0
            x[..., :508, 3] = 1.0
            x[..., 508:, 4] = 1.0
        if k in ("contact", "object_id"):
            x = (x > 0).astype(np.float32)
        obs[k] = x
    return obs


def fake_batch(cfg: BaselineConfig, batch_size: int, rng) -> dict:
    model_cfg = model_config(cfg.family, cfg.model)
    view = family(cfg.family).dataset_view(model_cfg)
    layout = layout_of(model_cfg.obs_mode)
    b = {}
    for k in view["obs_keys"]:
        x = fake_obs({k: layout[k]}, batch_size * view["obs_horizon"], rng)[k]
        shape = (batch_size, *layout[k]) if view["obs_horizon"] == 1 else (batch_size, view["obs_horizon"], *layout[k])
        b[k] = torch.as_tensor(x.reshape(shape))
    b["action"] = torch.as_tensor(rng.normal(size=(batch_size, view["chunk"], 21)).astype(np.float32))
    b["action_is_pad"] = torch.zeros(batch_size, view["chunk"], dtype=torch.bool)
    return b


def train_rate(cfg: BaselineConfig, rng, steps: int = 3, precision: str = "fp32") -> float:
    """Training samples/s of one AdamW step as ``baselines.train`` takes it (``precision`` "bf16": the
    forward pass under CPU autocast, ``train.precision``)."""
    torch.manual_seed(0)
    _, net = build_model(cfg.family, cfg.model)
    batch = fake_batch(cfg, cfg.train.batch_size, rng)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    net.train()

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            loss = net.compute_loss(batch)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * cfg.train.batch_size / (time.perf_counter() - t0)


def _ms(fn, reps: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return 1000 * (time.perf_counter() - t0) / reps


def eager_ms(cfg: BaselineConfig, n: int, rng, reps: int) -> float:
    """The reference: the plain fp32 model in torch.no_grad, per control step."""
    model_cfg, net = build_model(cfg.family, cfg.model)
    net.eval()
    obs = {k: torch.as_tensor(v) for k, v in fake_obs(layout_of(model_cfg.obs_mode), n, rng).items()}
    with torch.no_grad():
        if cfg.family == "act":
            return _ms(lambda: net.predict_chunk(obs), reps)
        frames = model_cfg.obs_horizon if cfg.family == "diffusion" else model_cfg.context
        hist = {k: v[:, None].expand(-1, frames, *v.shape[1:]) for k, v in obs.items()}
        if cfg.family == "diffusion":
            return _ms(lambda: net.sample_actions(hist), max(1, reps // 4)) / model_cfg.action_horizon
        return _ms(lambda: net.act(hist), reps)


def shipped_ms(cfg: BaselineConfig, n: int, rng, reps: int, precision: str = "fp32",
               compile: bool = False) -> tuple[float, float]:
    """(ms per control step, seconds of the first call, which compiles when ``compile``)."""
    model_cfg = model_config(cfg.family, cfg.model)
    policy = BaselinePolicy(cfg.family, cfg.name, dict(cfg.model), model_cfg.obs_mode)
    policy.configure_inference(precision, compile)
    obs = fake_obs(layout_of(model_cfg.obs_mode), n, rng)
    policy.reset(n, list(range(n)))
    t0 = time.perf_counter()
    policy.act(obs)
    first = time.perf_counter() - t0
    steps = reps * (model_cfg.action_horizon if cfg.family == "diffusion" else 1)
    return _ms(lambda: policy.act(obs), steps), first


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scales", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--fast", nargs="*", default=["act_pcd_contact"],
                    help="ACT baselines whose bf16 and bf16+compile paths are timed too")
    ap.add_argument("--fast-train", nargs="*", default=["act_pcd_contact"],
                    help="baselines whose training is timed in fp32 and under bf16 autocast, alternating")
    ap.add_argument("--rounds", type=int, default=3, help="--fast-train: alternations (median reported)")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2, help="the evaluator's batch")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}; CPU features: {inference_features()}")
    print(f"{'baseline':<18} {'scale':<6} {'train samples/s':>15} {'batch':>5} {'eager ms':>9}  "
          f"{'path':<13} {'ms':>7} {'ratio':>6}")
    goal = None
    for name in args.only or list(ZOO):
        for scale in args.scales:
            cfg = BaselineConfig.load(baseline_config_path(name, scale))
            torch.set_num_threads(2)
            rate = train_rate(cfg, rng)
            if name in args.fast_train:  # the reference (fp32, today's) and bf16 autocast, alternated
                rates = {p: [] for p in ("fp32", "bf16")}
                for _ in range(args.rounds):
                    for p in rates:
                        rates[p].append(train_rate(cfg, rng, precision=p))
                fp32, bf16 = (float(np.median(rates[p])) for p in ("fp32", "bf16"))
                print(f"{name:<18} {scale:<6} training samples/s over {args.rounds} rounds: fp32 {fp32:.1f} (reference), "
                      f"bf16 autocast {bf16:.1f} -> {bf16 / fp32:.2f}x", flush=True)
            torch.set_num_threads(1)  # inference: one core (the simulation needs the other)
            paths = [("fp32", "fp32", False)]
            if name in args.fast and cfg.family == "act":
                paths += [("bf16", "bf16", False), ("bf16+compile", "bf16", True)]
            for n in (1, args.workers):
                e = eager_ms(cfg, n, rng, args.reps)
                for label, precision, compile in paths:
                    ms, first = shipped_ms(cfg, n, rng, args.reps, precision, compile)
                    note = f"  (first call {first:.0f} s: compiles)" if compile else ""
                    print(f"{name:<18} {scale:<6} {rate:>15.1f} {n:>5} {e:>9.2f}  {label:<13} {ms:>7.2f} "
                          f"{e / ms:>5.2f}x{note}", flush=True)
                    if (name, scale, n, label) == ("act_pcd_contact", "paper", 1, "bf16+compile"):
                        goal = (e / ms, ms)
    if goal is not None:
        ratio, ms = goal
        met = ratio >= 1.5 and ms <= 25.0
        print(f"goal (PCD+Contact, paper size, batch 1, bf16+compile: >= 1.5x eager and <= 25 ms): "
              f"{ratio:.2f}x, {ms:.1f} ms -> {'met' if met else 'NOT met'}")


if __name__ == "__main__":
    main()
