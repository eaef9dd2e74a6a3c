"""Results: pooled per-object success with Wilson 95% intervals, the unweighted macro-average, seen and
unseen groups, and the paper's table layouts (pandas: markdown, CSV, LaTeX) and Fig. 3-style bars; and an
evaluation's run file (``write_result``), which the leaderboards read."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd

from unidex_bench.evaluation.stats import wilson_interval
from unidex_bench.objects.specs import OBJECTS, SEEN_OBJECTS
from unidex_bench.paths import atomic_write_text
from unidex_bench.utils.provenance import provenance

# The rows of Table 4.1 / Fig. 3: our evaluation label, the paper's name, the paper's macro-average (%)
# (Sec. "Observation configurations" and "Contact-fusion design"; Multi-task RL's 56.0 is the paper's
# training-time endpoint, Fig. 7, not an evaluation)
TABLE_4_1_ROWS = [("specialists", "Specialist RL", 94.3), ("act_pcd_contact", "PCD+Contact", 68.3),
                  ("act_pcd_only", "PCD Only", 55.5), ("act_onehot_only", "One-hot Only", 56.8),
                  ("act_token_only", "Token Only", 56.4), ("act_state", "State", 53.4),
                  ("act_state_contact", "State+Contact", 58.4), ("diffusion_policy", "DP", 45.2),
                  ("bc_transformer", "BC-T", 20.2), ("multitask_rl", "Multi-task RL (paper: training endpoint)", 56.0),
                  ("reference_replay", "Reference replay (not in the paper)", None)]
# How a failed trial failed (records made before failure modes were recorded count in none of them)
FAILURE_MODES = ("never_touched", "touched_not_lifted", "lifted_below_0.20m", "dropped_before_3s", "error")


def per_object(records) -> pd.DataFrame:
    """One row per object: successes k, trials n, rate, Wilson CI, success_at_end, failed trials."""
    recs = list(records.values()) if isinstance(records, dict) else list(records)
    rows = []
    for object_id in [o for o in OBJECTS if any(r["object_id"] == o for r in recs)]:
        mine = [r for r in recs if r["object_id"] == object_id]
        k, n = sum(bool(r["success_once"]) for r in mine), len(mine)
        lo, hi = wilson_interval(k, n)
        rows.append(dict(object_id=object_id, seen=object_id in SEEN_OBJECTS, successes=k, trials=n, rate=k / n,
                         ci_low=lo, ci_high=hi, success_at_end=_success_at_end(mine),
                         errors=sum(r.get("error") is not None for r in mine),
                         **{f"fail_{m}": sum(r.get("failure") == m for r in mine) for m in FAILURE_MODES}))
    return pd.DataFrame(rows)


def per_reference(records) -> dict[str, dict[int, tuple[int, int]]]:
    """Per object and reference index (of its set): (successes, trials), over the records that name their
    reference (records made before they did are left out)."""
    recs = list(records.values()) if isinstance(records, dict) else list(records)
    out: dict[str, dict[int, list[int]]] = {}
    for r in recs:
        if r.get("reference_index") is None:
            continue
        cell = out.setdefault(r["object_id"], {}).setdefault(int(r["reference_index"]), [0, 0])
        cell[0] += bool(r["success_once"])
        cell[1] += 1
    return {o: {k: tuple(v) for k, v in sorted(refs.items())} for o, refs in sorted(out.items())}


def _success_at_end(records) -> float:
    """The fraction of trials that ran to the end and were successful there; NaN when none ran to the end
    (trials that end once decided record success_at_end as None)."""
    ran = [r for r in records if r.get("success_at_end") is not None]
    return sum(bool(r["success_at_end"]) for r in ran) / len(ran) if ran else float("nan")


def failure_counts(table: pd.DataFrame) -> dict[str, int]:
    """Failed trials per failure mode, summed over objects."""
    return {m: int(table[f"fail_{m}"].sum()) for m in FAILURE_MODES if f"fail_{m}" in table}


def macro_average(table: pd.DataFrame) -> float:
    """The unweighted mean of the per-object rates (the paper's headline)."""
    return float(table["rate"].mean())


def groups(table: pd.DataFrame) -> dict[str, float]:
    out = {"overall": macro_average(table)}
    for name, flag in (("seen", True), ("unseen", False)):
        part = table[table["seen"] == flag]
        if len(part):
            out[name] = macro_average(part)
    return out


def table_4_1(a: dict[str, float], b: dict[str, float], names=("Specialist RL", "Generalist Policy")) -> pd.DataFrame:
    """Table 4.1 layout: per-object success (%) of two policies and their gap (points), then the macro row.
    ``a`` and ``b`` map object id -> rate in [0, 1]."""
    objects = [o for o in a if o in b]
    df = pd.DataFrame({"Object": objects, names[0]: [100 * a[o] for o in objects],
                       names[1]: [100 * b[o] for o in objects]})
    df["Gap (pp)"] = df[names[0]] - df[names[1]]
    macro = {"Object": "Macro-average", names[0]: df[names[0]].mean(), names[1]: df[names[1]].mean()}
    macro["Gap (pp)"] = macro[names[0]] - macro[names[1]]
    return pd.concat([df, pd.DataFrame([macro])], ignore_index=True).round(1)


def table_1(a: dict[str, tuple[int, int]], b: dict[str, tuple[int, int]], names=("PCD Only", "PCD+Contact"),
            seen: set | None = None) -> pd.DataFrame:
    """Table 1 layout: k/n per object by category, pooled seen and unseen averages and the overall one.
    ``a`` and ``b`` map object name -> (successes, trials); ``seen`` names the seen objects."""
    seen = set(SEEN_OBJECTS) if seen is None else set(seen)
    rows = []

    def pooled(names_, counts):
        k = sum(counts[o][0] for o in names_)
        n = sum(counts[o][1] for o in names_)
        return f"{100 * k / n:.1f}%" if n else "n/a"  # a session in progress: no trials here yet

    for category, members in (("Seen", [o for o in a if o in seen]), ("Unseen", [o for o in a if o not in seen])):
        if not members:
            continue
        for o in members:
            rows.append({"Category": category, "Object": o, names[0]: f"{a[o][0]}/{a[o][1]}", names[1]: f"{b[o][0]}/{b[o][1]}"})
        rows.append({"Category": category, "Object": "Average", names[0]: pooled(members, a), names[1]: pooled(members, b)})
    rows.append({"Category": "Overall", "Object": "Average", names[0]: pooled(list(a), a), names[1]: pooled(list(b), b)})
    return pd.DataFrame(rows)


def write_tables(df: pd.DataFrame, stem: Path) -> list[Path]:
    """``stem``.md, .csv and .tex."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = [stem.with_suffix(".md"), stem.with_suffix(".csv"), stem.with_suffix(".tex")]
    out[0].write_text(df.to_markdown(index=False, floatfmt=".1f") + "\n")
    df.to_csv(out[1], index=False, float_format="%.1f")
    out[2].write_text(df.to_latex(index=False, float_format="%.1f"))
    return out


def row_colours(n: int) -> list:
    """``n`` distinct colours, one per row: matplotlib's tab10 up to 10 rows (its default cycle, which
    repeats from the eleventh), tab20 up to 20, evenly spaced on turbo beyond."""
    import matplotlib

    if n <= 10:
        return list(matplotlib.colormaps["tab10"].colors[:n])
    if n <= 20:
        return list(matplotlib.colormaps["tab20"].colors[:n])
    return [matplotlib.colormaps["turbo"](i / (n - 1)) for i in range(n)]


def bar_chart(tables: dict[str, pd.DataFrame], path: Path, title: str = "Success per object") -> Path:
    """Fig. 3 style: grouped bars per object, one colour per policy, Wilson 95% whiskers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objects = [o for o in OBJECTS if all(o in set(t["object_id"]) for t in tables.values())]
    width = 0.8 / max(1, len(tables))
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(objects) + 2), 4))
    x = np.arange(len(objects))
    colours = row_colours(len(tables))
    for i, (name, t) in enumerate(tables.items()):
        t = t.set_index("object_id").loc[objects]
        rate = 100 * t["rate"].to_numpy()
        err = np.clip(np.stack([rate - 100 * t["ci_low"].to_numpy(), 100 * t["ci_high"].to_numpy() - rate]), 0, None)
        ax.bar(x + (i - (len(tables) - 1) / 2) * width, rate, width, yerr=err, capsize=2, color=colours[i],
               label=f"{name} ({100 * t['rate'].mean():.1f}%)")
    ax.set_xticks(x, [o.split("_", 1)[1] if o[:3].isdigit() else o for o in objects], rotation=40, ha="right")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title)
    # the legend goes below the axes and the saved figure grows to hold it (one outside the axes, saved
    # without bbox_inches="tight", was cut off)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.32), ncol=2 if len(tables) > 3 else 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def write_result(records: dict, out_dir: Path, run_name: str, policy_meta: dict, config: dict) -> Path:
    """One result file with provenance: policy, checkpoint sha256, config, code commit, seeds, counts, date."""
    table = per_object(records)
    seeds = sorted({r["eval_seed"] for r in records.values()})
    result = dict(
        run=run_name, policy=policy_meta, config=config, **provenance(),
        date=datetime.now(timezone.utc).isoformat(timespec="seconds"), eval_seeds=seeds,
        trials=int(table["trials"].sum()), groups=groups(table), per_object=table.to_dict(orient="records"),
    )
    path = Path(out_dir) / "runs" / f"{run_name}.json"
    atomic_write_text(path, json.dumps(result, indent=1))
    return path
