"""Which grasp family do the teachers' successes come from? Per object, the default references' grasp
families and how a specialist's (and reference replay's) successes split between them, from published
records.

A reference's family is the side its wrist closes on (``unidex_bench.references.families``: the wrist's
offset from the object at the start of its ``close`` phase, ``+y`` / ``-y`` from 3 cm to the side, else
``+x`` / ``-x``). Records name each trial's reference
(``reference_index``), so each trial is assigned its reference's family. The specialists' successes are the
pool their demonstrations are drawn from (collection keeps verified successes), so their split is the mix
a generalist is taught. Writes ``<out>/grasp_families.json`` and ``.md``:

    .venv/bin/python scripts/grasp_families.py --records leaderboards/reproduction/cpu/evaluation/records \\
        --references assets/references/synthesized-v3 --out outputs/grasp_families
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path


def families(folder: Path) -> dict[str, dict[int, str]]:
    """object id -> reference index -> family, from a folder of references (npz + json)."""
    from unidex_bench.references.families import reference_family
    from unidex_bench.references.reference import HOIReference

    out: dict[str, dict[int, str]] = defaultdict(dict)
    for meta_path in sorted(Path(folder).glob("*.json")):
        if not meta_path.with_suffix(".npz").is_file():
            continue  # the set's card
        ref = HOIReference.load(meta_path)
        out[ref.object_id][int(meta_path.stem.rsplit("_", 1)[1])] = reference_family(ref)
    return dict(out)


def split(records: dict, fam: dict[int, str]) -> dict[str, list[int]]:
    """family -> [successes, trials] over ``records``."""
    counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for r in records.values():
        f = fam.get(int(r["reference_index"]), "?") if r.get("reference_index") is not None else "?"
        counts[f][0] += bool(r["success_once"])
        counts[f][1] += 1
    return dict(sorted(counts.items()))


def main(argv=None) -> int:
    from unidex_bench.paths import atomic_write_text
    from unidex_bench.references.families import LATERAL_M
    from unidex_bench.runs.records import load_records
    from unidex_bench.utils.provenance import provenance

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--records", type=Path, required=True, help="a board's records/ folder")
    parser.add_argument("--references", type=Path, required=True, help="the reference set's folder")
    parser.add_argument("--out", type=Path, default=Path("outputs/grasp_families"))
    args = parser.parse_args(argv)
    fam = families(args.references)
    replay = load_records(args.records / "reference_replay.jsonl")
    rows = []
    for object_id in sorted(fam):
        path = args.records / f"specialist_{object_id}.jsonl"
        if not path.is_file():
            continue
        specialist = load_records(path)
        mine = {k: r for k, r in replay.items() if r["object_id"] == object_id}
        refs = defaultdict(list)
        for i, f in sorted(fam[object_id].items()):
            refs[f].append(i)
        rows.append(dict(object_id=object_id, references=dict(refs), specialist=split(specialist, fam[object_id]),
                         reference_replay=split(mine, fam[object_id])))
    atomic_write_text(args.out / "grasp_families.json", json.dumps(
        dict(command=" ".join(sys.argv), **provenance(), lateral_m=LATERAL_M, objects=rows), indent=1))
    lines = ["| object | family: references | specialist successes (share of its successes) | replay successes |",
             "|---|---|---|---|"]
    for r in rows:
        total = sum(k for k, _ in r["specialist"].values()) or 1
        lines.append(f"| {r['object_id']} | " + ", ".join(f"{f}: {len(i)}" for f, i in r["references"].items())
                     + " | " + ", ".join(f"{f}: {k}/{n} ({100 * k / total:.0f}%)" for f, (k, n) in r["specialist"].items())
                     + " | " + ", ".join(f"{f}: {k}/{n}" for f, (k, n) in r["reference_replay"].items()) + " |")
    atomic_write_text(args.out / "grasp_families.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
