"""One training loop for every baseline family (CleanRL-shaped: read it top to bottom).

AdamW with linear warm-up then cosine decay (diffusers' ``get_scheduler``), EMA weights (diffusers'
``EMAModel``), gradient clipping, optionally the forward pass under bf16 CPU autocast (``train.precision``), a validation loss on the Dataset's trajectory split, tqdm progress,
TorchRL's logger (CSV by default; TensorBoard or W&B when installed) and a PNG loss curve. The unit of
training is gradient steps x batch size. A run directory holds

    config.json + model.safetensors   the EMA weights and normalization statistics: an evaluator checkpoint
    trainer_state.safetensors         weights, EMA, AdamW moments, schedule and step, for resuming
    snapshots/step_NNNNNN/            deployable copies every ``snapshot_every`` steps (model selection)
    logs/scalars/*.csv, loss_curve.png

Running the same command on the same directory resumes; a resumed run gives the same weights as an
uninterrupted one, because every step's batch and random draws come from (seed, step) alone.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from unidex_bench.baselines.common import CONTROL_MODE, BaselineConfig, layout_of
from unidex_bench.baselines.dataset import DemonstrationDataset
from unidex_bench.baselines.registry import build_model, family, model_config
from unidex_bench.runs.logs import read_scalar, training_logger, trim_scalars
from unidex_bench.runs.run_dir import TimeBudget, check_resumable, training_segments
from unidex_bench.utils.provenance import versions
from unidex_bench.utils.torch_state import (flatten_optimizer, half_matrices, save_checkpoint_pair, save_tensors,
                                           unflatten_optimizer)

class StepBatches(torch.utils.data.Sampler):
    """Batch indices for steps ``start`` .. ``steps - 1``: step s takes positions s*B .. (s+1)*B - 1 of the
    concatenated per-epoch permutations drawn from (seed, epoch), so any step's batch is known without
    replaying the ones before it (exact resume). ``order``: how an epoch's permutation is drawn from its
    generator (default a plain permutation; a dataset larger than its cache streams, ``epoch_order``)."""

    def __init__(self, n: int, batch_size: int, seed: int, start: int, steps: int, order=None):
        self.n, self.batch_size, self.seed, self.start, self.steps = n, batch_size, seed, start, steps
        self.order = order
        self._perms: dict[int, np.ndarray] = {}

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perms:
            rng = np.random.default_rng([self.seed, epoch])
            self._perms = {epoch: rng.permutation(self.n) if self.order is None else self.order(rng)}
        return self._perms[epoch]

    def batch(self, step: int) -> list[int]:
        pos = np.arange(step * self.batch_size, (step + 1) * self.batch_size)
        return [int(self._perm(int(p // self.n))[p % self.n]) for p in pos]

    def __iter__(self):
        for s in range(self.start, self.steps):
            yield self.batch(s)

    def __len__(self):
        return max(0, self.steps - self.start)


def datasets(cfg: BaselineConfig, data: Path, model_cfg) -> tuple[DemonstrationDataset, DemonstrationDataset | None]:
    view = family(cfg.family).dataset_view(model_cfg)
    common = dict(normalize=False, per_object=cfg.train.per_object, **view)
    train = DemonstrationDataset(data, "train", cfg.train.val_fraction, **common)
    val = DemonstrationDataset(data, "val", cfg.train.val_fraction, **common)
    return train, (val if len(val) else None)


def dataset_fingerprint(ds: DemonstrationDataset) -> dict:
    """Which trajectories a run trained on (recorded in checkpoints and checked on resume)."""
    import hashlib

    ids = sorted(f"{t.object_id}/{t.seed}/{t.length}" for t in ds.trajectories)
    return dict(root=str(ds.root), trajectories=len(ids), samples=len(ds), per_object=ds.per_object,
                objects=sorted({t.object_id for t in ds.trajectories}),
                sha256=hashlib.sha256("\n".join(ids).encode()).hexdigest(),
                # the set the demonstrations were collected on (objects of different sets joined with '+')
                reference_set="+".join(sorted({t.reference_set for t in ds.trajectories})) or None,
                task_version=_one_task_version(ds))


def _one_task_version(ds: DemonstrationDataset) -> int | None:
    """The task version the demonstrations were collected on: the policy is evaluated on it by default."""
    found = sorted({t.task_version for t in ds.trajectories})
    if len(found) > 1:
        raise ValueError(f"{ds.root} holds demonstrations of task versions {found}; a generalist learns one task: "
                         "train on a folder collected on one version")
    return found[0] if found else None


def _seed_step(seed: int, step: int) -> None:
    torch.manual_seed((seed * 1_000_003 + step) % (2**63))


def plot_loss_curve(out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for name in ("train_loss", "val_loss", "val_deployed_error"):
        pts = read_scalar(out, name)
        if pts:
            ax.plot(*zip(*pts), label=name.replace("_", " "), marker="o" if name.startswith("val") else None, ms=3)
    ax.set_xlabel("gradient step")
    ax.set_ylabel("loss (log scale)")
    ax.set_yscale("log")  # the first steps' KL term is 1000x the later loss: a linear axis hides the rest
    ax.set_title(Path(out).name)
    ax.legend()
    fig.tight_layout()
    png = Path(out) / "loss_curve.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def save_deployable(folder: Path, cfg: BaselineConfig, model_cfg, net, meta: dict) -> None:
    """config.json + model.safetensors: what ``unidex-bench evaluate --policy <folder>`` loads."""
    import dataclasses

    save_checkpoint_pair(folder, net.state_dict(), dict(
        architecture="baseline", family=cfg.family, name=cfg.name, model=dataclasses.asdict(model_cfg),
        obs_mode=model_cfg.obs_mode, layout=layout_of(model_cfg.obs_mode), control_mode=CONTROL_MODE, **meta))


def _fixed(d: dict) -> dict:
    """The configuration a resume must match (the time budget may change between runs)."""
    d = json.loads(json.dumps(d))
    d["train"].pop("time_budget_min", None)
    d["train"].pop("num_workers", None)
    return d


def _evaluate_val(net, val, cfg: BaselineConfig, ema) -> tuple[float, float] | None:
    """(validation loss, deployed error) with the EMA weights: the training objective, and the error of
    the prediction deployment runs (``deployed_error``: ACT's z = 0 chunk, DP's full denoising over the
    executed steps, BC-T's sampled mode), which the loss does not measure."""
    if val is None:
        return None
    ema.store(net.parameters())
    ema.copy_to(net.parameters())
    net.eval()
    losses, deployed = [], []
    loader = torch.utils.data.DataLoader(val, batch_size=cfg.train.batch_size, shuffle=False)
    with torch.no_grad():
        torch.manual_seed(cfg.train.seed)
        for i, batch in enumerate(loader):
            if i >= cfg.train.val_batches:
                break
            losses.append(float(net.compute_loss(batch)[0]))
            deployed.append(net.deployed_error(batch))
    ema.restore(net.parameters())
    net.train()
    return float(np.mean(losses)), float(np.mean(deployed))


def train(cfg: BaselineConfig, data: Path, out: Path, progress: bool = True, logger: str = "csv",
          max_steps: int | None = None) -> Path:
    """Train (or resume) ``cfg`` on the demonstrations under ``data`` into ``out``; returns ``out``.
    ``max_steps`` stops early (as an interruption would) without changing the schedule."""
    from diffusers.optimization import get_scheduler
    from diffusers.training_utils import EMAModel
    from tqdm import tqdm

    tc = cfg.train
    if tc.precision not in ("fp32", "bf16"):
        raise ValueError(f"train.precision {tc.precision!r}: choose 'fp32' or 'bf16' (CPU autocast)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "trainer_state.safetensors"
    saved = None
    if state_path.is_file():
        try:
            with safe_open(str(state_path), "pt") as f:
                saved = f.metadata()
        except Exception as e:
            raise ValueError(f"{state_path}: not a readable trainer state ({e}); delete it to start afresh") from None
        check_resumable(out, _fixed(json.loads(saved["config"])), _fixed(cfg.to_dict()))

    train_ds, val_ds = datasets(cfg, data, model_config(cfg.family, cfg.model))
    fingerprint = dataset_fingerprint(train_ds)
    if saved is not None and json.loads(saved["dataset"])["sha256"] != fingerprint["sha256"]:
        raise ValueError(f"{out} was trained on other trajectories than {data} holds now "
                         f"({json.loads(saved['dataset'])['trajectories']} then, {fingerprint['trajectories']} now); "
                         "train into a new --out")
    stats = train_ds.compute_stats()
    torch.manual_seed(tc.seed)
    model_cfg, net = build_model(cfg.family, cfg.model, stats)
    params = [p for p in net.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    sched = get_scheduler("cosine", optim, num_warmup_steps=tc.warmup_steps, num_training_steps=tc.steps)
    ema = EMAModel(params, decay=tc.ema_decay, use_ema_warmup=True, power=tc.ema_power)
    start, wall = 0, 0.0
    if saved is not None:
        tensors = load_file(str(state_path))
        net.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        optim.load_state_dict(unflatten_optimizer(tensors, saved["optim"]))
        sched.load_state_dict(json.loads(saved["scheduler"]))
        ema_state = json.loads(saved["ema"])
        ema_state["shadow_params"] = [tensors[f"ema.{i}"] for i in range(len(params))]
        ema.load_state_dict(ema_state)
        start, wall = int(saved["step"]), float(saved["wall_s"])
        if logger == "csv":
            trim_scalars(out, start)
    log = training_logger(logger, out)
    # one entry per training session (a resumed run may span commits): which code trained which steps
    segments = training_segments(json.loads(saved.get("segments", "[]")) if saved is not None else None, start)
    meta = dict(training=dict(config=cfg.to_dict(), dataset=fingerprint, samples_per_step=tc.batch_size,
                              versions=versions(), segments=segments, torch=torch.__version__))

    def checkpoint(step: int, elapsed: float) -> None:
        tensors = {f"model.{k}": v for k, v in net.state_dict().items()}
        tensors.update({f"ema.{i}": p for i, p in enumerate(ema.shadow_params)})
        opt_tensors, opt_meta = flatten_optimizer(optim)
        tensors.update(opt_tensors)
        ema_meta = {k: v for k, v in ema.state_dict().items() if k != "shadow_params"}
        save_tensors(tensors, state_path, dict(
            config=json.dumps(cfg.to_dict()), dataset=json.dumps(fingerprint), optim=json.dumps(opt_meta),
            scheduler=json.dumps(sched.state_dict()), ema=json.dumps(ema_meta), step=str(step), wall_s=str(elapsed),
            segments=json.dumps(segments)))
        # the deployable weights are the EMA's
        ema.store(net.parameters())
        ema.copy_to(net.parameters())
        info = dict(meta["training"], step=step, samples=step * tc.batch_size, wall_s=round(elapsed, 1))
        save_deployable(out, cfg, model_cfg, net, dict(training=info))
        if tc.snapshot_every and step % tc.snapshot_every == 0:
            snap = out / "snapshots" / f"step_{step:06d}"
            shutil.rmtree(snap, ignore_errors=True)
            save_deployable(snap, cfg, model_cfg, net, dict(training=info))
        ema.restore(net.parameters())

    end = tc.steps if max_steps is None else min(tc.steps, max_steps)
    # a split that fits the cache is drawn by a plain permutation (as every published run was); a larger
    # one streams through the cache window by window
    sampler = StepBatches(len(train_ds), tc.batch_size, tc.seed, start, end,
                          order=None if train_ds.fits_cache() else train_ds.epoch_order)
    loader = torch.utils.data.DataLoader(train_ds, batch_sampler=sampler, num_workers=tc.num_workers,
                                         persistent_workers=False)
    bar = tqdm(total=tc.steps, initial=start, desc=f"train {cfg.name}", disable=not progress)
    budget = TimeBudget(tc.time_budget_min)  # this session's minutes
    step = start
    net.train()
    try:
        for step, batch in enumerate(loader, start=start + 1):
            _seed_step(tc.seed, step)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=tc.precision == "bf16"):
                loss, parts = net.compute_loss(batch)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
            optim.step()
            sched.step()
            ema.step(params)
            if step % 10 == 0 or step == end:
                log.log_scalar("train_loss", loss.item(), step=step)
                log.log_scalar("lr", sched.get_last_lr()[0], step=step)
                log.log_scalar("grad_norm", float(grad_norm), step=step)
                bar.set_postfix(loss=f"{loss.item():.4f}", **{k: f"{v:.4f}" for k, v in parts.items()})
            if step % tc.val_every == 0 or step == end:
                v = _evaluate_val(net, val_ds, cfg, ema)
                if v is not None:
                    log.log_scalar("val_loss", v[0], step=step)
                    log.log_scalar("val_deployed_error", v[1], step=step)
            bar.update(1)
            elapsed = wall + budget.elapsed_s()
            budget_over = budget.over()
            snapshot_due = bool(tc.snapshot_every) and step % tc.snapshot_every == 0  # whatever save_every says
            if step % tc.save_every == 0 or snapshot_due or step == end or budget_over:
                checkpoint(step, elapsed)
            if budget_over:
                break
    finally:
        bar.close()
    if step == start and not (out / "model.safetensors").is_file():
        checkpoint(step, wall)
    plot_loss_curve(out)
    return out


def export_deployable(src: Path, dst: Path, half: bool = True) -> Path:
    """A copy of a run's deployable checkpoint (config.json + model.safetensors), with weight matrices in
    float16 when ``half`` (half the size; normalization statistics and vectors stay float32). The
    evaluator loads either into the float32 model."""
    from safetensors.torch import load_file

    src, dst = Path(src), Path(dst)
    state = load_file(str(src / "model.safetensors"))
    if half:
        state = half_matrices(state)
    config = json.loads((src / "config.json").read_text())
    config["training"]["exported_from"] = str(src)
    config["training"]["weights_dtype"] = "float16 matrices" if half else "float32"
    save_checkpoint_pair(dst, state, config)
    return dst
