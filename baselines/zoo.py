"""Train and evaluate the whole baseline zoo at one scale; every step resumes where it stopped.

    .venv/bin/python baselines/zoo.py train --scale cpu --data outputs/datasets/replay_3x40
    .venv/bin/python baselines/zoo.py evaluate --scale cpu --objects 005_tomato_soup_can 004_sugar_box 025_mug

``train`` runs ``unidex-bench train-baseline`` for each baseline into ``<runs>/<name>_<scale>`` (a finished
run is skipped, an interrupted one resumed). ``evaluate`` scores each trained run on the published
protocol with the evaluator, the ACT runs twice (temporal ensembling on, and off as a run named
``..._no_te``), into ``<out>`` (records resume trial by trial). Development runs belong in outputs/;
publish into leaderboards/ only runs made from a clean commit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from unidex_bench.baselines.common import BaselineConfig
from unidex_bench.baselines.registry import ZOO
from unidex_bench.paths import baseline_config_path


def finished(run: Path, stop_at: int | None = None) -> bool:
    """Whether the run reached its configured steps (or ``stop_at``, when given and smaller)."""
    cfg = run / "config.json"
    if not cfg.is_file():
        return False
    training = json.loads(cfg.read_text()).get("training", {})
    steps = training.get("config", {}).get("train", {}).get("steps")
    if stop_at is not None and steps is not None:
        steps = min(steps, stop_at)
    return training.get("step") == steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("action", choices=["train", "evaluate"])
    ap.add_argument("--scale", choices=["cpu", "paper"], default="cpu")
    ap.add_argument("--only", nargs="*", default=None, help=f"baselines (default: all of {list(ZOO)})")
    ap.add_argument("--runs", type=Path, default=Path("outputs/baselines"), help="training run directories")
    ap.add_argument("--data", type=Path, default=None, help="train: the demonstration dataset")
    ap.add_argument("--stop-at", type=int, default=None, help="train: stop and save at this step (schedule unchanged; "
                    "the same command without it resumes to the configured steps)")
    ap.add_argument("--objects", nargs="*", default=None, help="evaluate: object ids (default: the 10 seen)")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("outputs/zoo_leaderboard"), help="evaluate: results folder")
    args = ap.parse_args()
    names = args.only or list(ZOO)
    for name in names:
        run = args.runs / f"{name}_{args.scale}"
        if args.action == "train":
            from unidex_bench.baselines.train import train

            if args.data is None:
                raise SystemExit("train needs --data (a folder written by `unidex-bench collect`)")
            if finished(run, args.stop_at):
                print(f"{name}: finished in {run}")
                continue
            train(BaselineConfig.load(baseline_config_path(name, args.scale)), args.data, run, max_steps=args.stop_at)
        else:
            from unidex_bench.evaluation.run import run_evaluation

            if not (run / "model.safetensors").is_file():
                print(f"{name}: no checkpoint in {run}; train it first")
                continue
            settings = [True, False] if ZOO[name][0] == "act" else [None]
            step = json.loads((run / "config.json").read_text())["training"]["step"]
            for te in settings:
                # the training step is part of the name: a later checkpoint of the run is another evaluation
                label = f"{name}_{args.scale}_step{step}_{args.seeds}x{args.trials}" + ("_no_te" if te is False else "")
                run_evaluation(str(run), args.objects, args.seeds, args.trials, args.workers, args.out, run=label,
                               temporal_ensemble=te, device="cpu")


if __name__ == "__main__":
    main()
