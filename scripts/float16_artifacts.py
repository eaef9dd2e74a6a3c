"""Would float16 weight matrices leave a published row's outcomes within its interval? Measured on the rows
whose checkpoint is in the repository.

For each run file given: write a copy of its checkpoint with every weight matrix in float16 (vectors and
normalization statistics stay float32; the evaluator loads it into the float32 model), evaluate it on the
run's own trials (same protocol version's trials, task version, reference set), and compare trial by trial
with the published records: how many trials flip, the float16 rate, and whether it lies inside the published
row's 95% Wilson interval. Writes ``<out>/float16_artifacts.json`` and ``.md`` and keeps each evaluation's
run file and records under ``<out>/evaluations``.

    .venv/bin/python scripts/float16_artifacts.py leaderboards/task_versions/specialists/runs/*.json \\
        --out outputs/float16_artifacts
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from unidex_bench.evaluation.stats import paired_exact_test, wilson_interval
from unidex_bench.paths import REPO_ROOT, atomic_write_text
from unidex_bench.runs.records import load_records
from unidex_bench.utils.torch_state import half_matrices, save_checkpoint_pair


def half_copy(src: Path, dst: Path) -> Path:
    from safetensors.torch import load_file

    from unidex_bench.paths import file_sha256

    state = half_matrices(load_file(str(src / "model.safetensors")))
    config = {k: v for k, v in json.loads((src / "config.json").read_text()).items() if k != "weights_sha256"}
    config["float16_of"] = file_sha256(src / "model.safetensors")  # the artifact store serves the float32 row's sha256 from it
    save_checkpoint_pair(dst, state, config)
    return dst


def measure(run_file: Path, out: Path) -> dict:
    from unidex_bench.evaluation.run import run_evaluation

    result = json.loads(run_file.read_text())
    published = load_records(run_file.parent.parent / "records" / f"{result['run']}.jsonl")
    cfg = result["config"]
    src = REPO_ROOT / result["policy"]["spec"]
    half = half_copy(src, out / "checkpoints" / result["run"])
    run = f"{result['run']}_fp16"
    run_evaluation(str(half), cfg["objects"], cfg["seeds"], cfg["trials_per_seed"], 2, out / "evaluations", run,
                   quiet=True, references=cfg["references"]["id"], task_version=cfg["task"]["version"])
    now = load_records(out / "evaluations" / "records" / f"{run}.jsonl")
    keys = sorted(published)
    a = sum(bool(published[k]["success_once"]) for k in keys)
    b = sum(bool(now[k]["success_once"]) for k in keys)
    only_fp32 = sum(bool(published[k]["success_once"]) and not now[k]["success_once"] for k in keys)
    only_fp16 = sum(bool(now[k]["success_once"]) and not published[k]["success_once"] for k in keys)
    low, high = wilson_interval(a, len(keys))
    mb32 = (src / "model.safetensors").stat().st_size / 2**20
    mb16 = (half / "model.safetensors").stat().st_size / 2**20
    return dict(run=result["run"], trials=len(keys), published=a, float16=b, flips=only_fp32 + only_fp16,
                only_float32=only_fp32, only_float16=only_fp16, p_paired=paired_exact_test(only_fp32, only_fp16),
                published_interval=[round(low, 4), round(high, 4)], within=low <= b / len(keys) <= high,
                mb_float32=round(mb32, 2), mb_float16=round(mb16, 2))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_files", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("outputs/float16_artifacts"))
    args = parser.parse_args(argv)
    rows = []
    for f in args.run_files:
        rows.append(measure(f, args.out))
        print(json.dumps(rows[-1]), flush=True)
    atomic_write_text(args.out / "float16_artifacts.json", json.dumps(dict(command=" ".join(sys.argv), rows=rows), indent=1))
    lines = ["| run | trials | float32 (published) | float16 | trials that flip | paired p | inside the interval | MB 32 -> 16 |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['trials']} | {r['published']} | {r['float16']} | {r['flips']} "
                     f"({r['only_float32']} / {r['only_float16']}) | {r['p_paired']:.3f} | {'yes' if r['within'] else 'NO'} "
                     f"| {r['mb_float32']} -> {r['mb_float16']} |")
    atomic_write_text(args.out / "float16_artifacts.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
