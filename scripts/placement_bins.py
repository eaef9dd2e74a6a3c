"""Success by how far each trial placed its object from the nominal place, from published records.

A record of a public-seed trial carries its placement (``placement``: dx, dy in m, yaw in rad); records
written before it did are given the placement their seed draws (``placement_from_seed``, the same draws
as the task's). Private-seed records carry none and are refused. For each run file given, trials are
binned by the offset's distance, sqrt(dx^2 + dy^2), and each bin reports successes with a Wilson 95%
interval and how the failures failed. Writes ``<out>/placement_bins.json`` and ``.md``:

    .venv/bin/python scripts/placement_bins.py leaderboards/reproduction/cpu/evaluation/runs/*.json \\
        --out outputs/placement_bins
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

BINS_CM = (0.0, 5.0, 10.0, 15.0, 22.0)  # the placement box is +-15 cm per axis: corners reach 21.2 cm


def placement(record: dict) -> tuple[float, float, float]:
    from unidex_bench.tasks.grasp_lift import placement_from_seed

    if "placement" in record:
        p = record["placement"]
        return p["dx_m"], p["dy_m"], p["yaw_rad"]
    if "seed" not in record:
        raise ValueError(f"record {record.get('key')} names no seed (a private set): its placement is not published")
    return placement_from_seed(int(record["seed"]))


def bins(records: dict) -> list[dict]:
    from unidex_bench.evaluation.stats import wilson_interval

    rows = []
    for low, high in zip(BINS_CM[:-1], BINS_CM[1:]):
        mine = [r for r in records.values() if low <= 100 * math.hypot(*placement(r)[:2]) < high]
        k, n = sum(bool(r["success_once"]) for r in mine), len(mine)
        lo, hi = wilson_interval(k, n)
        fails = Counter(r.get("failure") or "unrecorded" for r in mine if not r["success_once"])
        rows.append(dict(bin_cm=[low, high], successes=k, trials=n, rate=k / n if n else None,
                         ci_low=lo, ci_high=hi, failures=dict(fails.most_common())))
    return rows


def main(argv=None) -> int:
    from unidex_bench.paths import atomic_write_text
    from unidex_bench.runs.records import load_records
    from unidex_bench.utils.provenance import provenance

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_files", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("outputs/placement_bins"))
    args = parser.parse_args(argv)
    runs = []
    for f in args.run_files:
        result = json.loads(f.read_text())
        records = load_records(f.parent.parent / "records" / f"{result['run']}.jsonl")
        runs.append(dict(run=result["run"], file=str(f), policy=result["policy"].get("name"), bins=bins(records)))
    atomic_write_text(args.out / "placement_bins.json",
                      json.dumps(dict(command=" ".join(sys.argv), **provenance(), bins_cm=BINS_CM, runs=runs), indent=1))
    head = [f"{a:g}-{b:g} cm" for a, b in zip(BINS_CM[:-1], BINS_CM[1:])]
    lines = ["| run | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for r in runs:
        cells = [f"{100 * b['rate']:.0f}% [{100 * b['ci_low']:.0f}, {100 * b['ci_high']:.0f}] ({b['successes']}/{b['trials']})"
                 if b["trials"] else "—" for b in r["bins"]]
        lines.append(f"| {r['run']} | " + " | ".join(cells) + " |")
    atomic_write_text(args.out / "placement_bins.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
