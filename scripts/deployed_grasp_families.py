"""Which grasp family a generalist's deployed prediction follows on its validation demonstrations, beside
the families its demonstrations teach (``unidex_bench.baselines.grasp_modes``). Seconds to minutes: no
simulation, the checkpoint's own deployment teacher-forced on the stored observations.

    .venv/bin/python scripts/deployed_grasp_families.py --policy outputs/baselines/act_pcd_contact_cpu \\
        --data outputs/datasets/scaling_v3 --out outputs/deployed_grasp_families/act_pcd_contact_cpu

Writes ``<out>/deployed_grasp_families.json`` and ``.md``. The split and the subset (``per_object``) are
the checkpoint's own, as its training recorded them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def measure(policy_dir: Path, data: Path, split: str = "val", temporal_ensemble: bool | None = None) -> dict:
    from unidex_bench.baselines.grasp_modes import measure_families
    from unidex_bench.evaluation.submission import load_policy

    policy = load_policy(str(policy_dir))
    if temporal_ensemble is not None:
        policy.temporal_ensemble = temporal_ensemble
    from unidex_bench.paths import repository_relative

    return dict(policy=repository_relative(str(Path(policy_dir).resolve())),
                data=repository_relative(str(Path(data).resolve())), **measure_families(policy, data, split))


def table(result: dict) -> str:
    lines = [f"Deployed on the {result['split']} split, teacher-forced (temporal ensembling: "
             f"{result['temporal_ensemble']}).", "",
             "| object | taught (training split) | trajectories | same family | other family | neither | "
             "within 3 cm of the middle | median wrist error at closing (cm) |", "|---|---|---|---|---|---|---|---|"]
    for row in result["deployed"]:
        taught = ", ".join(f"{f}: {n}" for f, n in result["taught"].get(row["object_id"], {}).items())
        lines.append(f"| {row['object_id']} | {taught} | {row['trajectories']} | {row['same']} | {row['other']} | "
                     f"{row['neither']} | {row['within_lateral_of_middle']} | {100 * row['median_wrist_error_m']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from unidex_bench.paths import atomic_write_text, command_line
    from unidex_bench.utils.provenance import provenance

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", type=Path, required=True, help="a baseline checkpoint directory")
    ap.add_argument("--data", type=Path, required=True, help="the dataset it was trained on")
    ap.add_argument("--split", choices=["val", "train"], default="val")
    ap.add_argument("--temporal-ensemble", choices=["on", "off"], default=None,
                    help="ACT: override the checkpoint's setting")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    te = None if args.temporal_ensemble is None else args.temporal_ensemble == "on"
    result = measure(args.policy, args.data, args.split, te)
    atomic_write_text(args.out / "deployed_grasp_families.json",
                      json.dumps(dict(command=command_line(), **provenance(), **result), indent=1))
    atomic_write_text(args.out / "deployed_grasp_families.md", table(result))
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
