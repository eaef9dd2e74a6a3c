"""The data-scaling curve's report, from its archived records alone: ``report/scaling.json``, ``scaling.md``
and ``scaling.png``.

Per point (a baseline at N demonstrations per object and S steps): the chosen checkpoint's macro success
on the seen objects (the mean of per-object rates, as Table 4.1) with the pooled successes' Wilson
interval, the paired exact test against reference replay on the same trials, the ratio to the teachers'
macro on the same trials, the unseen objects, the last checkpoint beside the chosen one, success by
placement offset, the grasp modes of its deployment, and what the point cost.

The report is written once the first point's results are in and again as each later point lands, so the
curve so far is readable (and publishable) while the rest still runs; it names the points still to run
and calls a goal "not measured" until its point is in.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from unidex_bench.evaluation.compare import compare_records
from unidex_bench.evaluation.placements import BINS_CM, format_bin, placement_bins
from unidex_bench.evaluation.results import macro_average, per_object
from unidex_bench.evaluation.stats import wilson_interval
from unidex_bench.paths import atomic_write_text
from unidex_bench.reproduction.costs import hours
from unidex_bench.runs.records import load_records

GOAL_RATIO = 0.70  # of the teachers' macro (the paper: 68.3 / 94.3 = 72%)
GOAL_P = 0.05


def _records(out: Path, name: str) -> dict:
    return load_records(Path(out) / "evaluation" / "records" / f"{name}.jsonl")


def summarize(records: dict) -> dict:
    """Per-object successes (``results.per_object``), their macro (``results.macro_average``), and the
    pooled successes with a Wilson interval."""
    table = per_object(records)
    if table.empty:
        return dict(per_object={}, macro=math.nan, successes=0, trials=0, ci_low=0.0, ci_high=1.0)
    k, n = int(table["successes"].sum()), int(table["trials"].sum())
    lo, hi = wilson_interval(k, n)
    per = {r.object_id: [int(r.successes), int(r.trials)] for r in table.itertuples()}
    return dict(per_object=per, macro=macro_average(table), successes=k, trials=n, ci_low=lo, ci_high=hi)


def _manifest(curve, point, stage: str, name: str) -> dict:
    job = next(j for j in curve.point_jobs(point) if (j.stage, j.name) == (stage, name))
    m = curve.current(job)
    if m is None:
        raise ValueError(f"{stage}/{name} has not finished under its current inputs: run the point first")
    return m


def point_rows(curve) -> list[dict]:
    out, s = curve.out, curve.scale
    replay = out / "evaluation" / "records" / "reference_replay.jsonl"
    teachers = {}
    for o in s.seen:
        teachers.update(_records(out, f"teacher_{o}"))
    teacher = summarize(teachers)
    rows = []
    for p in (p for p in curve.points() if curve.results_done(p)):
        label = curve.label(p)
        selection = _manifest(curve, p, "selection", label)["outputs"]
        training = _manifest(curve, p, "training", label)["outputs"]
        chosen_path = out / "evaluation" / "records" / f"{label}_selected.jsonl"
        chosen = summarize(load_records(chosen_path))
        last = chosen if selection["last_is_chosen"] else summarize(_records(out, f"{label}_last"))
        paired = compare_records(chosen_path, replay)
        unseen = summarize(_records(out, f"{label}_selected_unseen")) if s.unseen and s.eval_trials_unseen else None
        modes = json.loads((out / "modes" / f"{label}.json").read_text())
        totals = {k: sum(r[k] for r in modes["deployed"]) for k in ("trajectories", "same", "other", "neither",
                                                                     "within_lateral_of_middle")}
        evaluations = [j.name for j in curve.point_jobs(p) if j.stage == "evaluation"]
        rows.append(dict(
            point=label, baseline=p.baseline, per_object=p.per_object, steps=p.steps,
            chosen=selection["chosen"], temporal_ensemble=selection["temporal_ensemble"], last=selection["last"],
            selection_rate=selection["chosen_rate"], selection_last_rate=selection["last_rate"],
            seen=chosen, last_checkpoint=last, unseen=unseen,
            vs_replay=dict(only_point=paired["all"]["only_a"], only_replay=paired["all"]["only_b"],
                           p_value=paired["all"]["p_value"], warning=paired["warning"]),
            ratio_to_teachers=chosen["macro"] / teacher["macro"] if teacher["macro"] else None,
            placement_bins=placement_bins(load_records(chosen_path)), modes=totals,
            training=dict(trajectories=training["dataset"]["trajectories"], samples=training["samples"],
                          train_wall_s=training["train_wall_s"]),
            compute_s=dict(training=_manifest(curve, p, "training", label)["wall_s"],
                           selection=_manifest(curve, p, "selection", label)["wall_s"],
                           evaluation=sum(_manifest(curve, p, "evaluation", n)["wall_s"] for n in evaluations),
                           modes=_manifest(curve, p, "modes", label)["wall_s"])))
    return rows


def published_prefixes(curve) -> list[dict]:
    """Per object: whether the first K demonstrations here are those of the teachers' published dataset of
    K per object (its card's content sha256), for the K among the curve's counts."""
    from unidex_bench.paths import REPO_ROOT

    if isinstance(curve.scale.teachers, dict):
        return []
    folder = Path(curve.scale.teachers)
    card = (folder if folder.is_absolute() else REPO_ROOT / folder) / "dataset" / "dataset_card.json"
    if not card.is_file():
        return []
    rows = []
    for o in json.loads(card.read_text())["objects"]:
        job = next((j for j in curve.jobs("demonstrations") if j.name == o["object_id"]), None)
        m = curve.current(job) if job is not None else None
        here = ((m or {}).get("outputs") or {}).get("prefix_sha256", {}).get(str(o["kept"]))
        if here is not None:
            rows.append(dict(object_id=o["object_id"], kept=o["kept"], same=here == o["content_sha256"]))
    return rows


def goals(curve, rows: list[dict]) -> list[dict]:
    """The curve's goal at its largest count for the visuo-tactile ACT at the common step count: above
    replay with a paired p < 0.05, and at least 70% of the teachers' macro. A goal point the plan holds
    but whose results are not in yet is listed with ``measured`` False."""
    s, found = curve.scale, []
    by_label = {r["point"]: r for r in rows}
    for p in curve.points():
        if p.baseline != "act_pcd_contact" or p.per_object != max(s.per_object) or p.steps != curve.default_steps(p.baseline):
            continue
        r = by_label.get(curve.label(p))
        if r is None:
            found.append(dict(point=curve.label(p), measured=False))
            continue
        above = r["vs_replay"]["only_point"] > r["vs_replay"]["only_replay"] and r["vs_replay"]["p_value"] < GOAL_P
        found.append(dict(point=r["point"], measured=True, above_replay=above, p_value=r["vs_replay"]["p_value"],
                          ratio_to_teachers=r["ratio_to_teachers"],
                          ratio_met=r["ratio_to_teachers"] is not None and r["ratio_to_teachers"] >= GOAL_RATIO))
    return found


def _pct(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}%"


def _interval(summary: dict) -> str:
    return (f"{_pct(summary['macro'])} ({summary['successes']}/{summary['trials']}, "
            f"[{100 * summary['ci_low']:.1f}, {100 * summary['ci_high']:.1f}])")


def format_markdown(curve, result: dict) -> str:
    s = curve.scale
    replay, teacher = result["reference_replay"], result["teachers"]
    lines = [f"# Data-scaling curve, scale {s.name} (task version {s.task_version}, {s.references})", "",
             *[f"- {n}" for n in s.notes], ""]
    todo = result.get("points_to_run") or []
    if todo:
        done = len(result["points"])
        lines += [f"**The curve so far: {done} of {done + len(todo)} points.** Still to run: "
                  + ", ".join(f"`{t}`" for t in todo) + ". This report is written again as each one lands.", ""]
    lines += [f"Reference replay on the same trials: {_interval(replay)}; the teachers: {_interval(teacher)}. "
              "Macro = the mean of the seen objects' success rates; in brackets the pooled successes' Wilson 95% "
              "interval. Chosen = the checkpoint (and ensembling) chosen on training seeds; last = the last "
              "checkpoint, its ensembling chosen the same way.", "",
              "| point | demos/object | steps | chosen | seen: chosen | seen: last | vs replay (point only / replay only, p) "
              "| / teachers | unseen: chosen | training | compute |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["points"]:
        c = r["compute_s"]
        lines.append(  # (an ACT checkpoint's label names its ensembling setting)
            f"| {r['point']} | {r['per_object']} | {r['steps']:,} | {r['chosen']} | {_interval(r['seen'])} | "
            f"{_interval(r['last_checkpoint'])} | {r['vs_replay']['only_point']} / {r['vs_replay']['only_replay']}, "
            f"p = {r['vs_replay']['p_value']:.3g} | {_pct(r['ratio_to_teachers'])} | "
            f"{_interval(r['unseen']) if r['unseen'] else '—'} | {r['training']['trajectories']} trajectories, "
            f"{hours(r['training']['train_wall_s'])} | {hours(sum(c.values()))} |")
    head = [f"{a:g}-{b:g} cm" for a, b in zip(BINS_CM[:-1], BINS_CM[1:])]
    lines += ["", "## Success by placement offset (chosen checkpoints, seen objects)", "",
              "| point | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    lines.append("| reference replay | " + " | ".join(format_bin(b) for b in result["reference_replay_bins"]) + " |")
    for r in result["points"]:
        lines.append(f"| {r['point']} | " + " | ".join(format_bin(b) for b in r["placement_bins"]) + " |")
    lines += ["", "## Grasp modes of the chosen checkpoints (validation demonstrations, teacher-forced)", "",
              "Which family the commanded wrist follows at the reference's closing step "
              "(`unidex_bench.baselines.grasp_modes`).", "",
              "| point | trajectories | same family | other family | neither | within 3 cm of the middle |",
              "|---|---|---|---|---|---|"]
    for r in result["points"]:
        m = r["modes"]
        lines.append(f"| {r['point']} | {m['trajectories']} | {m['same']} | {m['other']} | {m['neither']} | "
                     f"{m['within_lateral_of_middle']} |")
    prefixes = result.get("published_prefixes") or []
    if prefixes:
        same = [p["object_id"] for p in prefixes if p["same"]]
        lines += ["", f"The first {prefixes[0]['kept']} demonstrations per object are the teachers' published dataset's, "
                  f"bit for bit, for {len(same)} of {len(prefixes)} objects"
                  + ("." if len(same) == len(prefixes) else
                     f" (not: {', '.join(p['object_id'] for p in prefixes if not p['same'])}).")]
    lines += ["", "## Goals", ""]
    if not result["goals"]:
        lines.append("- This scale has no PCD+Contact point at its largest count and common step count: no goal applies.")
    for g in result["goals"]:
        if not g.get("measured", True):
            lines.append(f"- {g['point']}: above replay with p < {GOAL_P}, and >= {GOAL_RATIO:.0%} of the teachers' "
                         "macro: **not measured yet** (the point is still to run).")
            continue
        lines.append(f"- {g['point']}: above replay with p < {GOAL_P}: **{'met' if g['above_replay'] else 'not met'}** "
                     f"(p = {g['p_value']:.3g}); >= {GOAL_RATIO:.0%} of the teachers' macro: "
                     f"**{'met' if g['ratio_met'] else 'not met'}** ({_pct(g['ratio_to_teachers'])}).")
    warnings = sorted({r["vs_replay"]["warning"] for r in result["points"] if r["vs_replay"]["warning"]})
    lines += [f"- Warning: {w}" for w in warnings]
    return "\n".join(lines) + "\n"


def plot(curve, result: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for baseline in curve.scale.baselines:
        mine = [r for r in result["points"] if r["baseline"] == baseline]
        common = [r for r in mine if r["steps"] == curve.default_steps(baseline)]
        xs = [r["per_object"] for r in common]
        ys = [100 * r["seen"]["macro"] for r in common]
        err = [[100 * (r["seen"]["successes"] / r["seen"]["trials"] - r["seen"]["ci_low"]) for r in common],
               [100 * (r["seen"]["ci_high"] - r["seen"]["successes"] / r["seen"]["trials"]) for r in common]]
        line = ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=baseline)
        for r in mine:
            if r not in common:  # the same data at more steps: hollow
                ax.plot([r["per_object"]], [100 * r["seen"]["macro"]], marker="o", mfc="none", ms=9,
                        color=line[0].get_color(), label=f"{baseline}, {r['steps']:,} steps")
    ax.axhline(100 * result["reference_replay"]["macro"], color="grey", ls="--", label="reference replay")
    ax.axhline(100 * result["teachers"]["macro"], color="black", ls=":", label="teachers")
    ax.set_xscale("log")
    ax.set_xticks(list(curve.scale.per_object), [str(n) for n in curve.scale.per_object])
    ax.set_xlabel("verified demonstrations per object")
    ax.set_ylabel("macro success, seen objects (%)")
    ax.set_title(f"Data scaling ({curve.scale.name} scale, task v{curve.scale.task_version})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def write_report(curve) -> dict:
    from unidex_bench.utils.provenance import provenance

    out = curve.out
    teachers = {}
    for o in curve.scale.seen:
        teachers.update(_records(out, f"teacher_{o}"))
    rows = point_rows(curve)
    from unidex_bench.paths import command_line

    result = dict(command=command_line(), scale=curve.scale.to_dict(),
                  reference_replay=summarize(_records(out, "reference_replay")),
                  reference_replay_bins=placement_bins(_records(out, "reference_replay")),
                  teachers=summarize(teachers), points=rows, points_to_run=curve.points_to_run(), **provenance())
    result["goals"] = goals(curve, rows)
    result["published_prefixes"] = published_prefixes(curve)
    folder = out / "report"
    atomic_write_text(folder / "scaling.json", json.dumps(result, indent=1, default=str))
    atomic_write_text(folder / "scaling.md", format_markdown(curve, result))
    plot(curve, result, folder / "scaling.png")
    return dict(goals=result["goals"], record_files=["report/scaling.json", "report/scaling.md", "report/scaling.png"])
