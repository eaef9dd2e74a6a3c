"""Reference replay: the policy that sends a zero residual, so the robot follows the mapped reference
alone (the first row of every table). Trials run in parallel worker processes, one seeded episode
each in a fresh scene (`reconfiguration_freq=1`), so the same seeds give the same outcomes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from datetime import date
from pathlib import Path

import numpy as np

from unidex_bench.evaluation.stats import wilson_interval
from unidex_bench.paths import atomic_write_text

REPLAY_SEED_BASE = 1_000_000  # replay trial seeds: base + trial index


def _run_trials(args) -> list[dict]:
    object_id, seeds = args
    import gymnasium as gym
    import torch

    import unidex_bench  # noqa: F401
    from unidex_bench.tasks.grasp_lift import EPISODE_STEPS

    torch.set_num_threads(1)
    env = gym.make(f"UniDexGraspLift-{object_id}-v1", obs_mode="state", control_mode="pd_wrist_fingertip_residual",
                   reconfiguration_freq=1)
    zero = torch.zeros(18)
    out = []
    for seed in seeds:
        env.reset(seed=seed)
        success_once = False
        for _ in range(EPISODE_STEPS):
            _, _, _, _, info = env.step(zero)
            success_once |= bool(info["success"][0])
        out.append(dict(object_id=object_id, seed=seed, success_once=success_once,
                        success_at_end=bool(info["success"][0]), lift=float(info["lift_height"][0]),
                        reference=int(env.unwrapped.ref_index[0])))
    env.close()
    return out


def replay(object_ids: list[str], trials: int, workers: int = 2, chunk: int = 10) -> list[dict]:
    """Per object ``trials`` seeded episodes; returns one record per trial."""
    from tqdm import tqdm

    jobs = [(o, list(range(REPLAY_SEED_BASE + s, REPLAY_SEED_BASE + min(s + chunk, trials))))
            for o in object_ids for s in range(0, trials, chunk)]
    records = []
    with mp.get_context("spawn").Pool(workers) as pool, tqdm(total=len(object_ids) * trials, desc="reference replay") as bar:
        for result in pool.imap_unordered(_run_trials, jobs):
            records.extend(result)
            bar.update(len(result))
    return sorted(records, key=lambda r: (r["object_id"], r["seed"]))


def summarize(records: list[dict]) -> list[dict]:
    rows = []
    for object_id in sorted({r["object_id"] for r in records}):
        mine = [r for r in records if r["object_id"] == object_id]
        k, n = sum(r["success_once"] for r in mine), len(mine)
        lo, hi = wilson_interval(k, n)
        rows.append(dict(object_id=object_id, successes=k, trials=n, rate=k / n, ci_low=lo, ci_high=hi,
                         success_at_end=sum(r["success_at_end"] for r in mine) / n))
    return rows


def write_results(records: list[dict], out_dir: Path, name: str = "reference_replay") -> tuple[Path, Path]:
    rows = summarize(records)
    macro = float(np.mean([r["rate"] for r in rows]))
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = [f"# Reference replay (zero residual), {date.today().isoformat()}", "",
             "Lift >= 0.20 m and hold >= 3 s (success once in a 200-step episode), synthesized default "
             "references, one fresh seeded scene per trial.", "",
             "| object | success | rate (%) | Wilson 95% CI (%) | success at end (%) |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['object_id']}` | {r['successes']}/{r['trials']} | {100 * r['rate']:.1f} | "
                     f"{100 * r['ci_low']:.1f}-{100 * r['ci_high']:.1f} | {100 * r['success_at_end']:.1f} |")
    lines += [f"| **macro-average** | | **{100 * macro:.1f}** | | |", ""]
    md = out_dir / f"{name}.md"
    atomic_write_text(md, "\n".join(lines))
    js = out_dir / f"{name}.json"
    atomic_write_text(js, json.dumps(dict(policy="reference_replay", macro_average=macro, per_object=rows,
                                          trials=records, seed_base=REPLAY_SEED_BASE,
                                          commit=os.environ.get("GIT_COMMIT", "")), indent=1))
    return md, js
