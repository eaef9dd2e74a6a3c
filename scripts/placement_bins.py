"""Success by how far each trial placed its object from the nominal place, from published records
(``unidex_bench.evaluation.placements``: the binning, with Wilson intervals and failure modes), for each
run file given. Writes ``<out>/placement_bins.json`` and ``.md``:

    .venv/bin/python scripts/placement_bins.py leaderboards/reproduction/cpu/evaluation/runs/*.json \\
        --out outputs/placement_bins
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    from unidex_bench.evaluation.placements import BINS_CM, format_bin, placement_bins as bins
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
        cells = [format_bin(b) for b in r["bins"]]
        lines.append(f"| {r['run']} | " + " | ".join(cells) + " |")
    atomic_write_text(args.out / "placement_bins.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
