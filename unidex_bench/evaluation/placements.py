"""Success by how far each trial placed its object from the nominal place.

A record of a public-seed trial carries its placement (``placement``: dx, dy in m, yaw in rad); records
written before it did are given the placement their seed draws (``placement_from_seed``, the same draws
as the task's). Private-seed records carry none and are refused. Trials are binned by the offset's
distance, sqrt(dx^2 + dy^2); each bin reports successes with a Wilson 95% interval and how the failures
failed.
"""

from __future__ import annotations

import math
from collections import Counter

from unidex_bench.evaluation.stats import wilson_interval

BINS_CM = (0.0, 5.0, 10.0, 15.0, 22.0)  # the placement box is +-15 cm per axis: corners reach 21.2 cm


def placement(record: dict) -> tuple[float, float, float]:
    from unidex_bench.tasks.grasp_lift import placement_from_seed

    if "placement" in record:
        p = record["placement"]
        return p["dx_m"], p["dy_m"], p["yaw_rad"]
    if "seed" not in record:
        raise ValueError(f"record {record.get('key')} names no seed (a private set): its placement is not published")
    return placement_from_seed(int(record["seed"]))


def placement_bins(records: dict) -> list[dict]:
    """One row per bin of ``BINS_CM``: successes, trials, rate, Wilson interval, failure modes."""
    rows = []
    for low, high in zip(BINS_CM[:-1], BINS_CM[1:]):
        mine = [r for r in records.values() if low <= 100 * math.hypot(*placement(r)[:2]) < high]
        k, n = sum(bool(r["success_once"]) for r in mine), len(mine)
        lo, hi = wilson_interval(k, n)
        fails = Counter(r.get("failure") or "unrecorded" for r in mine if not r["success_once"])
        rows.append(dict(bin_cm=[low, high], successes=k, trials=n, rate=k / n if n else None,
                         ci_low=lo, ci_high=hi, failures=dict(fails.most_common())))
    return rows


def format_bin(row: dict) -> str:
    if not row["trials"]:
        return "—"
    return (f"{100 * row['rate']:.0f}% [{100 * row['ci_low']:.0f}, {100 * row['ci_high']:.0f}] "
            f"({row['successes']}/{row['trials']})")
