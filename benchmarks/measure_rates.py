"""Measure, on this machine, the rates `unidex-bench reproduce` projects its costs from, and write them
as JSON for ``reproduce --dry-run --rates FILE``: how long the paper scale (or the cpu scale) would take
here. This is how a lab with a GPU gets the paper scale's cost on its GPU: the shipped rates
(``unidex_bench.reproduction.scales.RATES``) were measured on 2 CPU cores, and no GPU run has replaced them.

    python benchmarks/measure_rates.py --scale paper --out rates.json     # on the GPU machine
    unidex-bench reproduce --scale paper --dry-run --rates rates.json

Each rate is measured with the scale's own configuration on small amounts of work:
- ``ppo_transitions_per_s``: the scale's specialist recipe on the soup can for ``--updates`` updates,
  between the end of the first update and the last (the learning curve's log);
- ``state_trials_per_min`` and ``visuotactile_trials_per_min``: the evaluator on the scale's evaluation
  device, reference replay and the shipped PCD+Contact checkpoint, ``--trials`` trials each, start-up
  included (an evaluation job starts its workers once, as the shipped rates counted it);
- ``kept_per_min_at_full_success``: verified collection with reference replay on the scripted references,
  whose replays lift the soup can and the sugar box (so about every candidate is kept), one object per worker;
- ``train_samples_per_s``: each zoo family at the scale's configuration on that collection's trajectories,
  from the difference between a run of ``--train-steps`` steps and one of 2 steps (start-up cancels).

It prints each measured rate against the shipped one (measured on 2 CPU cores) as a ratio.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OBJECT = "005_tomato_soup_can"
# the scripted references' replays lift these two (the default set's human-like ones rarely do)
COLLECT_OBJECTS = ("005_tomato_soup_can", "004_sugar_box")
SCRIPTED = "scripted-v1"
# the zoo baseline each training rate stands for (as the reproduction's plan looks them up)
FAMILY_BASELINES = dict(act="act_pcd_contact", act_state="act_state_contact", diffusion="diffusion_policy",
                        bct="bc_transformer")
VISUOTACTILE_CHECKPOINT = ROOT / "assets" / "checkpoints" / "act_pcd_contact_cpu"


def ppo_rate(scale, updates: int, root: Path) -> float:
    from unidex_bench.specialists.config import SpecialistConfig
    from unidex_bench.specialists.curves import read_progress
    from unidex_bench.specialists.ppo import train

    recipe = dict(scale.specialist_config(OBJECT), updates=updates, save_every=updates, snapshot_every=updates)
    cfg = SpecialistConfig(object_ids=[OBJECT], references=scale.references, **recipe)
    train(cfg, root / "ppo", progress_bar=False)
    rows = read_progress(root / "ppo")
    return (float(rows[-1]["frames"]) - float(rows[0]["frames"])) / (float(rows[-1]["wall_s"]) - float(rows[0]["wall_s"]))


def trials_per_min(policy: str, scale, trials: int, root: Path, label: str) -> float:
    from unidex_bench.evaluation.run import run_evaluation

    t0 = time.perf_counter()
    run_evaluation(policy, [OBJECT], 1, trials, scale.workers, root / f"eval_{label}", run=label, quiet=True,
                   device=scale.eval_device, references=scale.references)
    return trials / (time.perf_counter() - t0) * 60


def _collect(object_id: str, dataset: str, per_object: int) -> dict:
    from unidex_bench.specialists.collect import CollectConfig, collect_object

    cfg = CollectConfig(per_object=per_object, references=SCRIPTED)
    return collect_object(object_id, "reference_replay", Path(dataset), cfg, progress=False)


def collection_rate(per_object: int, workers: int, root: Path) -> tuple[float, Path]:
    from unidex_bench.specialists.collect import write_card

    dataset = root / "dataset"
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        summaries = list(pool.map(_collect, COLLECT_OBJECTS, [str(dataset)] * 2, [per_object] * 2))
    write_card(dataset, summaries)
    # the objects ran side by side: kept trajectories over the longer one's collection loop
    return sum(s["kept"] for s in summaries) / max(s["wall_s"] for s in summaries) * 60, dataset


def train_rate(name: str, baseline_scale: str, dataset: Path, steps: int, root: Path) -> float:
    from unidex_bench.baselines.common import BaselineConfig
    from unidex_bench.baselines.train import train
    from unidex_bench.paths import baseline_config_path

    cfg = BaselineConfig.load(baseline_config_path(name, baseline_scale))
    # no validation or checkpoint inside the timed steps: what a long run spends per step
    cfg = replace(cfg, train=replace(cfg.train, steps=10 ** 6, val_every=10 ** 6, save_every=10 ** 6, snapshot_every=0,
                                     time_budget_min=None))
    walls = []
    for n in (2, steps):
        t0 = time.perf_counter()
        train(cfg, dataset, root / f"train_{name}_{n}", progress=False, max_steps=n)
        walls.append(time.perf_counter() - t0)
    return (steps - 2) * cfg.train.batch_size / (walls[1] - walls[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", choices=["cpu", "paper"], default="paper")
    ap.add_argument("--out", type=Path, required=True, help="the rates, as JSON for `reproduce --rates`")
    ap.add_argument("--updates", type=int, default=3, help="PPO updates (the first is start-up)")
    ap.add_argument("--trials", type=int, default=20, help="evaluation trials per policy")
    ap.add_argument("--kept", type=int, default=3, help="verified trajectories per collected object")
    ap.add_argument("--train-steps", type=int, default=12, help="zoo gradient steps per family")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from unidex_bench.reproduction.scales import RATES, get_scale
    from unidex_bench.utils.provenance import provenance

    scale = get_scale(args.scale)
    import torch

    if scale.eval_device == "cuda" and not torch.cuda.is_available():
        sys.exit(f"the {args.scale} scale simulates on physx_cuda and evaluates on the GPU, and this machine has no "
                 "CUDA device: run this on the GPU machine, or measure the cpu scale with --scale cpu")
    rates: dict = {}
    with tempfile.TemporaryDirectory(prefix="unidex_rates_") as tmp:
        root = Path(tmp)
        rates["ppo_transitions_per_s"] = ppo_rate(scale, args.updates, root)
        rates["state_trials_per_min"] = trials_per_min("reference_replay", scale, args.trials, root, "state")
        rates["visuotactile_trials_per_min"] = trials_per_min(str(VISUOTACTILE_CHECKPOINT), scale, args.trials, root,
                                                              "visuotactile")
        rates["kept_per_min_at_full_success"], dataset = collection_rate(args.kept, scale.workers, root)
        rates["train_samples_per_s"] = {}
        for family, name in FAMILY_BASELINES.items():
            rates["train_samples_per_s"][family] = train_rate(name, scale.baseline_scale, dataset, args.train_steps, root)
    code = provenance()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    rates["machine"] = dict(cpu=code.get("cpu"), gpu=gpu, scale=args.scale, commit=code.get("code_commit"),
                            dirty=code.get("code_dirty"), versions=code.get("versions"))
    rates["measured"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    from unidex_bench.paths import atomic_write_text

    atomic_write_text(args.out, json.dumps(rates, indent=1, default=str))
    print(f"rates at the {args.scale} scale on {gpu or rates['machine']['cpu']} (shipped: 2 CPU cores) -> {args.out}")
    for key, value in rates.items():
        if key in ("machine", "measured"):
            continue
        for sub, v in (value.items() if isinstance(value, dict) else [(None, value)]):
            shipped = RATES[key][sub] if sub else RATES[key]
            print(f"  {key}{'.' + sub if sub else ''}: {v:.1f} (shipped {shipped:.1f}, ratio {v / shipped:.2f}x)")


if __name__ == "__main__":
    main()
