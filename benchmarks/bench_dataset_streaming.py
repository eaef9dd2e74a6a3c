"""Does a demonstration set larger than the loader's cache still feed training fast enough?

Writes a synthetic set in the collectors' format (shards of 200-step trajectories with the visuo-tactile
observation: a 512 x 6 cloud, 42-D proprio, 4 contact bits; 21-D actions), then times
``DemonstrationDataset`` items, drawn in 64-item batches as training draws them, three ways:
- **reference**: the cache holds the whole set (warmed first), a plain global shuffle;
- **streamed**: the cache holds a quarter of the set, the windowed epoch order (``epoch_order``);
- **thrashing**: the same quarter-size cache under a global shuffle (what training did before).
Prints items/s for each, streamed / reference and streamed / thrashing, and streamed against what
training consumes: the point-cloud ACT's cpu-scale training rate, about 108 samples/s on 2 cores
(``bench_baselines.py``), named here as TRAINING_SAMPLES_PER_S.

    .venv/bin/python benchmarks/bench_dataset_streaming.py [--trajectories 48] [--batches 40]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

TRAINING_SAMPLES_PER_S = 108.0
STEPS = 200


def write_set(root: Path, trajectories: int, seed: int = 0) -> None:
    from unidex_bench.specialists.trajectory_io import Episode, Shard

    rng = np.random.default_rng(seed)
    shard = Shard(root / "005_tomato_soup_can" / "shard_000.h5")
    shard.h5_path.parent.mkdir(parents=True, exist_ok=True)
    env_info = dict(env_id="UniDexGraspLift-v1", env_kwargs=dict(reference="synthesized-v3", task_version=4))
    for i in range(trajectories):
        obs = dict(pcd=rng.standard_normal((STEPS + 1, 512, 6)).astype(np.float32),
                   proprio=rng.standard_normal((STEPS + 1, 42)).astype(np.float32),
                   contact=(rng.random((STEPS + 1, 4)) > 0.5).astype(np.float32))
        ep = Episode(seed=i, actions=rng.standard_normal((STEPS, 21)).astype(np.float32), obs=obs, env_states={},
                     success=np.zeros(STEPS, bool), fail=np.zeros(STEPS, bool))
        shard.append(ep, env_info, "synthetic", "bench_dataset_streaming", "pd_wrist_fingertip_target")
    shard.seal()


def items_per_s(ds, order: np.ndarray, batches: int, batch: int = 64) -> float:
    t0 = time.perf_counter()
    for b in range(batches):
        for k in order[b * batch:(b + 1) * batch]:
            ds[int(k)]
    return batches * batch / (time.perf_counter() - t0)


def main(argv=None) -> int:
    from unidex_bench.baselines.dataset import DemonstrationDataset

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectories", type=int, default=48)
    parser.add_argument("--batches", type=int, default=40)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="unidex_stream_") as tmp:
        root = Path(tmp)
        write_set(root, args.trajectories)
        full = DemonstrationDataset(root, "all", normalize=False)
        total = sum(full.trajectory_bytes(i) for i in range(len(full.trajectories)))
        full.cache_bytes = total
        for i in range(len(full.trajectories)):  # warm: every trajectory in the cache
            full[int(sum(r.length for r in full.trajectories[:i]))]
        rng = np.random.default_rng(0)
        reference = items_per_s(full, rng.permutation(len(full)), args.batches)
        quarter = DemonstrationDataset(root, "all", normalize=False, cache_bytes=total // 4)
        streamed = items_per_s(quarter, quarter.epoch_order(np.random.default_rng(0)), args.batches)
        thrash = DemonstrationDataset(root, "all", normalize=False, cache_bytes=total // 4)
        thrashing = items_per_s(thrash, np.random.default_rng(0).permutation(len(thrash)), args.batches)
    print(f"set: {args.trajectories} trajectories x {STEPS} steps, {total / 2**20:.0f} MiB; cache for 'streamed' and "
          f"'thrashing': {total / 4 / 2**20:.0f} MiB; {args.batches} batches of 64 items")
    print(f"reference (whole set cached, global shuffle): {reference:8.0f} items/s")
    print(f"streamed  (quarter cache, windowed order):    {streamed:8.0f} items/s")
    print(f"thrashing (quarter cache, global shuffle):    {thrashing:8.0f} items/s")
    print(f"streamed / reference = {streamed / reference:.2f}x; streamed / thrashing = {streamed / thrashing:.1f}x; "
          f"streamed / training's consumption ({TRAINING_SAMPLES_PER_S:g} samples/s) = "
          f"{streamed / TRAINING_SAMPLES_PER_S:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
