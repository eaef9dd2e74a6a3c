"""Table 4.1, Fig. 3 and Fig. 7 of the paper from a reproduction's evaluation records, the paired
comparisons behind its orderings, and the publish step.

Every number is read from the records the evaluation stage wrote (one line per trial); nothing is typed
in but the paper's own numbers, which stand beside ours and are labelled as the paper's.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from unidex_bench.evaluation.compare import compare_records, records_device
from unidex_bench.evaluation.results import TABLE_4_1_ROWS as ROWS  # (label, the paper's name, its macro)
from unidex_bench.evaluation.stats import (discordant_split, holm_adjusted, paired_difference_interval,
                                           paired_exact_power, paired_exact_test, pairs_for_power, wilson_interval)
from unidex_bench.paths import atomic_write_text
from unidex_bench.reproduction.jobs import UNFINISHED_MANIFESTS, copy_path
from unidex_bench.reproduction.scales import baseline_label
from unidex_bench.runs.records import load_records

# Table 4.1 of the paper (500 trials per object, 5 seeds x 100): specialists and the PCD+Contact generalist
PAPER_SPECIALIST = {"002_master_chef_can": 98.2, "004_sugar_box": 89.8, "005_tomato_soup_can": 98.0,
                    "006_mustard_bottle": 99.8, "008_pudding_box": 76.0, "010_potted_meat_can": 95.8,
                    "021_bleach_cleanser": 97.6, "025_mug": 94.8, "035_power_drill": 99.4, "036_wood_block": 93.2}
PAPER_GENERALIST = {"002_master_chef_can": 68.0, "004_sugar_box": 56.0, "005_tomato_soup_can": 65.8,
                    "006_mustard_bottle": 88.0, "008_pudding_box": 48.0, "010_potted_meat_can": 55.0,
                    "021_bleach_cleanser": 94.0, "025_mug": 48.0, "035_power_drill": 94.0, "036_wood_block": 66.0}
# The paper's orderings that paired trials can test: (better, worse, where the paper says it)
ORDERINGS = [("act_pcd_contact", "act_pcd_only", "PCD+Contact 68.3 > PCD Only 55.5 (RQ2)"),
             ("act_state_contact", "act_state", "State+Contact 58.4 > State 53.4 (RQ2)"),
             ("specialists", "act_pcd_contact", "specialists 94.3 > generalist 68.3 (Table 4.1)"),
             ("act_pcd_contact", "act_onehot_only", "PCD+Contact 68.3 > One-hot Only 56.8 (RQ3)"),
             ("act_pcd_contact", "act_token_only", "PCD+Contact 68.3 > Token Only 56.4 (RQ3)")]


def _records_files(out: Path, label: str, objects) -> dict[str, Path]:
    """Per object the records file holding ``label``'s trials on it (the specialists: one file each)."""
    ev = out / "evaluation" / "records"
    if label == "specialists":
        return {o: ev / f"specialist_{o}.jsonl" for o in objects if (ev / f"specialist_{o}.jsonl").is_file()}
    path = ev / f"{label}.jsonl"
    return {o: path for o in objects} if path.is_file() else {}


def _table(out: Path, label: str, objects):
    """The evaluator's per-object table (``results.per_object``) of ``label``'s records on ``objects``."""
    import pandas as pd

    from unidex_bench.evaluation.results import per_object

    by_file: dict[Path, list[str]] = {}
    for o, path in _records_files(out, label, objects).items():
        by_file.setdefault(path, []).append(o)
    parts = [t[t["object_id"].isin(objs)] for path, objs in by_file.items()
             if len(t := per_object(load_records(path)))]
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=["object_id"])


def _cells(table) -> dict[str, tuple[int, int]]:
    return {r["object_id"]: (int(r["successes"]), int(r["trials"])) for _, r in table.iterrows()}


def _fmt(cell) -> str:
    if cell is None:
        return "-"
    k, n = cell
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.1f} [{100 * lo:.0f}, {100 * hi:.0f}] ({k}/{n})"


def _macro(cells: dict, objects) -> dict | None:
    if not cells or any(o not in cells for o in objects):
        return None
    rates = [cells[o][0] / cells[o][1] for o in objects]
    k, n = sum(cells[o][0] for o in objects), sum(cells[o][1] for o in objects)
    lo, hi = wilson_interval(k, n)
    return dict(macro=sum(rates) / len(rates), pooled_successes=k, pooled_trials=n, ci_low=lo, ci_high=hi)


def _verdict(a_successes: int, b_successes: int, p: float) -> str:
    """The paper's ordering A > B, read at the 5% level from a paired test's p."""
    if p < 0.05:
        return "reproduced" if a_successes > b_successes else "reversed"
    return "not decided by these trials"


def paired(out: Path, a: str, b: str, objects) -> dict | None:
    """A against B on their shared trials, summed over objects: successes, discordant pairs, exact p."""
    fa, fb = _records_files(out, a, objects), _records_files(out, b, objects)
    only_a = only_b = ka = kb = n = 0
    per, warnings = {}, set()
    for o in objects:
        if o not in fa or o not in fb:
            return None
        result = compare_records(fa[o], fb[o])
        c = result["objects"].get(o)
        if c is None:
            return None
        if result.get("warning"):
            warnings.add(result["warning"])
        per[o] = c
        only_a, only_b, ka, kb, n = only_a + c["only_a"], only_b + c["only_b"], ka + c["a"], kb + c["b"], n + c["trials"]
    p = paired_exact_test(only_a, only_b)
    verdict = _verdict(ka, kb, p)
    if warnings:  # records from different CPUs: not the same simulated trials, so no paired verdict
        verdict = "not paired: " + "; ".join(sorted(warnings))
    return dict(a=a, b=b, trials=n, a_successes=ka, b_successes=kb, only_a=only_a, only_b=only_b, p_value=p,
                verdict=verdict, per_object=per)


def pooled_over_seeds(parts: list[dict | None], a: str, b: str) -> dict | None:
    """A against B summed over ``parts``, the ``paired`` results of training seed i of each for every seed i:
    the recipes' ordering read from all their checkpoints (the seeds are fixed, so the test's p covers the
    trials, not a draw of new seeds). None until every seed's pair is evaluated."""
    if not parts or any(p is None for p in parts):
        return None
    total = {k: sum(p[k] for p in parts) for k in ("trials", "a_successes", "b_successes", "only_a", "only_b")}
    p = paired_exact_test(total["only_a"], total["only_b"])
    verdict = _verdict(total["a_successes"], total["b_successes"], p)
    unpaired = sorted({v for q in parts if (v := q["verdict"]).startswith("not paired")})
    if unpaired:
        verdict = "; ".join(unpaired)
    seeds = len(parts)
    return dict(a=f"{a} (seeds 0-{seeds - 1})", b=f"{b} (seeds 0-{seeds - 1})", **total, p_value=p, verdict=verdict,
                per_seed=[{k: q[k] for k in ("a", "b", "a_successes", "b_successes", "only_a", "only_b", "p_value")}
                          for q in parts])


def write_tables(out: Path, scale: dict) -> dict:
    objects, unseen = list(scale["objects"]), list(scale["unseen_objects"])
    folder = out / "tables"
    folder.mkdir(parents=True, exist_ok=True)
    tables = {label: _table(out, label, objects) for label, _, _ in ROWS}
    cells = {label: _cells(t) for label, t in tables.items()}
    macros = {label: _macro(cells[label], objects) for label, _, _ in ROWS}
    spec, gen = cells["specialists"], cells["act_pcd_contact"]
    lines = [f"# Table 4.1 at the {scale['name']} scale", "",
             f"Success % [Wilson 95%] (successes/trials) per object: {scale['eval_seeds']} published seed(s); "
             f"{scale['eval_trials']} trials per object for the specialists, {scale['eval_trials_generalist']} for "
             "the generalists (training seed 0; other seeds under *Training seeds*). The paper's numbers (500 trials per "
             "object) stand beside ours.", "",
             "| object | Specialist RL (ours) | paper | Generalist PCD+Contact (ours) | paper | gap (ours, pp) | gap (paper) |",
             "|---|---|---|---|---|---|---|"]
    for o in objects:
        gap = (f"{100 * (spec[o][0] / spec[o][1] - gen[o][0] / gen[o][1]):.1f}" if o in spec and o in gen else "-")
        lines.append(f"| `{o}` | {_fmt(spec.get(o))} | {PAPER_SPECIALIST[o]} | {_fmt(gen.get(o))} | "
                     f"{PAPER_GENERALIST[o]} | {gap} | {PAPER_SPECIALIST[o] - PAPER_GENERALIST[o]:.1f} |")
    ms, mg = macros["specialists"], macros["act_pcd_contact"]
    macro_gap = f"{100 * (ms['macro'] - mg['macro']):.1f}" if ms and mg else "-"
    lines.append(f"| **macro** | {_macro_fmt(ms)} | 94.3 | {_macro_fmt(mg)} | 68.3 | {macro_gap} | 26.0 |")
    lines += ["", "## Every row (Fig. 3)", "", "| row | macro % (ours) [pooled Wilson 95%] | paper | " +
              " | ".join(f"`{o}`" for o in objects) + " |", "|---|---|---|" + "---|" * len(objects)]
    for label, name, paper_macro in ROWS:
        lines.append(f"| {name} | {_macro_fmt(macros[label])} | {paper_macro if paper_macro is not None else '-'} | " +
                     " | ".join(_fmt(cells[label].get(o)) for o in objects) + " |")
    unseen_cells = {label: _cells(_table(out, f"{label}_unseen", unseen)) for label, _, _ in ROWS[1:9]}
    if unseen and any(unseen_cells.values()):
        lines += ["", "## The generalists on the unseen objects", "",
                  "| row | macro % [pooled Wilson 95%] | " + " | ".join(f"`{o}`" for o in unseen) + " |",
                  "|---|---|" + "---|" * len(unseen)]
        for label, name, _ in ROWS[1:9]:
            lines.append(f"| {name} | {_macro_fmt(_macro(unseen_cells[label], unseen))} | " +
                         " | ".join(_fmt(unseen_cells[label].get(o)) for o in unseen) + " |")
    seeds = scale.get("baseline_seeds") or {}
    spreads = {label: _seed_spread(out, label, seeds[label], objects) for label, _, _ in ROWS if seeds.get(label, 1) > 1}
    if spreads:
        lines += ["", "## Training seeds", "",
                  "The rows above are training seed 0. The same configuration retrained from other seeds, on the "
                  "same evaluation seeds: the spread between seeds is a second source of variation beside the "
                  "trials' Wilson interval. Where a row's seeds were scored on different processors (last column), "
                  "their trials are not the same simulated ones (PhysX's CPU results depend on the processor, and "
                  "so does a dataset regenerated on it), and the spread holds the processor's part too.", "",
                  "| row | " + " | ".join(f"seed {i} macro % [pooled Wilson 95%]" for i in range(max(seeds.values()))) +
                  " | spread (max - min, pp) | scored on |", "|---|" + "---|" * (max(seeds.values()) + 2)]
        for label, name, _ in ROWS:
            if label in spreads:
                sp = spreads[label]
                spread = "-" if sp["spread"] is None else f"{100 * sp['spread']:.1f}"
                where = sorted({d for d in sp["devices"] if d})
                devices = ("-" if not where else where[0] if len(where) == 1 else
                           "; ".join(f"seed {i}: {d or 'not recorded'}" for i, d in enumerate(sp["devices"])))
                lines.append(f"| {name} | " + " | ".join(_macro_fmt(m) for m in sp["macros"]) + f" | {spread} | {devices} |")
    orderings = list(ORDERINGS) + [
        (baseline_label(a, i), baseline_label(b, i), f"{claim}, training seed {i}")
        for a, b, claim in ORDERINGS for i in range(1, min(seeds.get(a, 1), seeds.get(b, 1)))]
    comparisons = [c for c in (paired(out, a, b, objects) for a, b, _ in orderings) if c is not None]
    claims = {(a, b): claim for a, b, claim in orderings}
    by_pair = {(c["a"], c["b"]): c for c in comparisons}
    for a, b, claim in ORDERINGS:  # the recipes, not one checkpoint each: every seed's pair at once
        n = min(seeds.get(a, 1), seeds.get(b, 1))
        parts = [by_pair.get((baseline_label(a, i), baseline_label(b, i))) for i in range(n)]
        pooled = pooled_over_seeds(parts, a, b) if n > 1 else None
        if pooled is not None:
            comparisons.append(pooled)
            claims[(pooled["a"], pooled["b"])] = f"{claim}, training seeds 0-{n - 1} pooled"
    headline = _headline_tests(comparisons, seeds)
    lines += ["", "## The paper's orderings on paired trials", "",
              "Exact McNemar test over the trials both policies ran, summed over the seen objects. Each ordering's "
              "headline row (its training seeds pooled where there are several, else seed 0) is one test of a family "
              "of the paper's orderings, Holm-corrected over that family; its verdict reads the corrected p. The other "
              "rows (single seeds) are uncorrected. A - B is the paired difference in success rate with Bonett and "
              "Price's 95% interval; the last number is how many paired trials the exact test needs for 80% power "
              "at the paper's gap, taking the two policies as independent given the trial (conservative).", "",
              "| the paper's claim | A successes | B successes | only A | only B | A - B, pp [95%] | p | p, Holm | "
              "pairs for 80% power | here |", "|---|---|---|---|---|---|---|---|---|---|"]
    for c in comparisons:
        lo, hi = paired_difference_interval(c["only_a"], c["only_b"], c["trials"])
        test = headline.get((c["a"], c["b"]))
        holm, verdict, needed = "-", c["verdict"] + ("" if c["verdict"].startswith("not paired") else " (uncorrected)"), "-"
        if test is not None:
            holm, needed = f"{test['p_holm']:.3g}", test["pairs_for_power"] or "-"
            c.update(p_holm=test["p_holm"], pairs_for_power=test["pairs_for_power"])
            if not c["verdict"].startswith("not paired"):
                verdict = c["verdict"] = _verdict(c["a_successes"], c["b_successes"], test["p_holm"])
        lines.append(f"| {claims[(c['a'], c['b'])]} | {c['a_successes']}/{c['trials']} | {c['b_successes']}/{c['trials']} | "
                     f"{c['only_a']} | {c['only_b']} | {100 * (c['only_a'] - c['only_b']) / c['trials']:+.1f} "
                     f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {c['p_value']:.3g} | {holm} | {needed} | {verdict} |")
    lines += ["", "## Where every number comes from", "",
              "Each row's per-trial records and run file (commit, configuration, reference set, backend, versions, "
              "CPU), relative to this folder.", "", "| row | records | run file |", "|---|---|---|"]
    for label, name, _ in ROWS:
        for i in range(seeds.get(label, 1)):
            shown = baseline_label(label, i)
            lines.append(f"| {name}{f' (training seed {i})' if i else ''} | {_links(out, shown, objects, 'records')} | "
                         f"{_links(out, shown, objects, 'runs')} |")
            if unseen and _records_files(out, f"{shown}_unseen", unseen):
                lines.append(f"| {name}{f' (training seed {i})' if i else ''}, unseen objects | "
                             f"{_links(out, f'{shown}_unseen', unseen, 'records')} | "
                             f"{_links(out, f'{shown}_unseen', unseen, 'runs')} |")
    lines += ["", "Figures: [Fig. 3](figure_3.png) (every row evaluated on every object), [Fig. 7a](figure_7.png) "
              "(the specialists' training curves), [Fig. 7b](figure_7b.png) (multi-task RL's), where made."]
    atomic_write_text(folder / "table_4_1.md", "\n".join(lines) + "\n")
    if len(spec) == len(gen) == len(objects):  # the paper's own layout (rates only), as markdown, CSV and LaTeX
        from unidex_bench.evaluation.results import table_4_1, write_tables as write_layout

        write_layout(table_4_1({o: spec[o][0] / spec[o][1] for o in objects}, {o: gen[o][0] / gen[o][1] for o in objects}),
                     folder / "table_4_1_layout")
    data = dict(scale=scale["name"], objects=objects, cells={k: {o: list(v) for o, v in c.items()} for k, c in cells.items()},
                macros=macros, training_seeds=spreads, unseen={k: {o: list(v) for o, v in c.items()} for k, c in unseen_cells.items()},
                comparisons=comparisons, paper=dict(specialist=PAPER_SPECIALIST, generalist=PAPER_GENERALIST,
                                                     macros={label: m for label, _, m in ROWS}))
    atomic_write_text(folder / "table_4_1.json", json.dumps(data, indent=1))
    complete = {name.split(" (")[0]: tables[label] for label, name, _ in ROWS
                if set(objects) <= set(tables[label]["object_id"])}
    _figure_3(complete, folder / "figure_3.png")
    _figure_7(out, objects, mg, folder / "figure_7.png")
    return dict(macros={k: v and v["macro"] for k, v in macros.items()},
                comparisons=[{k: c[k] for k in ("a", "b", "only_a", "only_b", "p_value", "verdict")} for c in comparisons],
                portable=["tables"])


def _headline_tests(comparisons: list[dict], seeds: dict) -> dict:
    """Per ordering of ``ORDERINGS`` its headline comparison (its seeds pooled where several were trained,
    else seed 0), with the family's Holm-corrected p and the paired trials 80% power needs at the paper's
    gap: {(a, b) of the comparison: dict(p_holm, pairs_for_power)}."""
    paper = {label: m for label, _, m in ROWS}
    by_pair = {(c["a"], c["b"]): c for c in comparisons}
    chosen = []
    for a, b, _ in ORDERINGS:
        n = min(seeds.get(a, 1), seeds.get(b, 1))
        c = by_pair.get((f"{a} (seeds 0-{n - 1})", f"{b} (seeds 0-{n - 1})")) if n > 1 else by_pair.get((a, b))
        if c is not None:
            chosen.append((c, paper[a] / 100, paper[b] / 100))
    adjusted = holm_adjusted([c["p_value"] for c, _, _ in chosen])
    return {(c["a"], c["b"]): dict(p_holm=p, pairs_for_power=pairs_for_power(ra, rb))
            for (c, ra, rb), p in zip(chosen, adjusted)}


def preregistration(scale) -> list[str]:
    """The tests a scale will run, written into its plan.md before any job runs: every ordering of
    ``ORDERINGS``, its seeds and paired trials, the family's correction, and the power those trials have
    at the paper's gap (``scale``: a ReproductionScale)."""
    paper = {label: m for label, _, m in ROWS}
    family = len(ORDERINGS)
    lines = ["## Pre-registered tests", "",
             f"Written before any evaluation. Each ordering below is tested with the two-sided exact McNemar test on the "
             f"trials both rows ran, summed over the seen objects: per training seed (descriptive, uncorrected) and, "
             f"where a row has several seeds, with every seed's pair pooled (stratified by seed: the pairs of seed i "
             f"with seed i). The headline test of each ordering (pooled, else seed 0) is one of a family of {family}, "
             f"Holm-corrected at 5%; an ordering is reproduced or reversed only on its corrected p. Power is exact "
             f"for that test at the paper's gap, taking the two rows as independent given the trial (conservative "
             f"when they fail on the same hard trials); at 5% / {family} it bounds the power of Holm's first step.", "",
             f"| ordering | seeds | paired trials (pooled) | power at 5% | power at 5% / {family} | pairs for 80% power |",
             "|---|---|---|---|---|---|"]
    seeds = scale.baseline_seeds or {}
    for a, b, claim in ORDERINGS:
        n_seeds = min(seeds.get(a, 1), seeds.get(b, 1))
        per_object = min(scale.eval_trials if a == "specialists" else scale.eval_trials_generalist,
                         scale.eval_trials_generalist) * scale.eval_seeds
        pairs = n_seeds * per_object * len(scale.objects)
        ra, rb = paper[a] / 100, paper[b] / 100
        split = discordant_split(ra, rb)
        lines.append(f"| {claim} | {n_seeds} | {pairs} | {paired_exact_power(*split, pairs):.2f} | "
                     f"{paired_exact_power(*split, pairs, 0.05 / family):.2f} | {pairs_for_power(ra, rb)} |")
    return lines + [""]


def _links(out: Path, label: str, objects, kind: str) -> str:
    """Markdown links from tables/ to ``label``'s records (``kind`` "records") or run files ("runs")."""
    files = sorted(set(_records_files(out, label, objects).values()))
    if kind == "runs":
        files = [out / "evaluation" / "runs" / f"{p.stem}.json" for p in files]
        files = [p for p in files if p.is_file()]
    if not files:
        return "-"
    return ", ".join(f"[{p.stem}](../evaluation/{kind}/{p.name})" for p in files)


def _seed_spread(out: Path, label: str, seeds: int, objects) -> dict:
    """The macro-average of each training seed of ``label`` and their range (None until all are evaluated)."""
    macros = [_macro(_cells(_table(out, baseline_label(label, i), objects)), objects) for i in range(seeds)]
    rates = [m["macro"] for m in macros if m]
    # where each seed was scored: seeds scored on different CPUs are not the same simulated trials
    files = [_records_files(out, baseline_label(label, i), objects) for i in range(seeds)]
    devices = [records_device(next(iter(f.values()))) if f else None for f in files]
    return dict(macros=macros, spread=max(rates) - min(rates) if len(rates) == seeds else None, devices=devices)


def _macro_fmt(m) -> str:
    return "-" if m is None else f"{100 * m['macro']:.1f} [{100 * m['ci_low']:.0f}, {100 * m['ci_high']:.0f}]"


def _figure_3(tables: dict, png: Path) -> None:
    """Grouped bars per object with Wilson whiskers (the paper's Fig. 3 panels), by the evaluator's chart;
    ``tables``: a row's name -> its per-object table, for the rows evaluated on every object."""
    from unidex_bench.evaluation.results import bar_chart

    if tables:
        bar_chart(tables, png, title="Success per object (Wilson 95%)")


def _figure_7(out: Path, objects, generalist_macro, png: Path) -> None:
    """Learning curves of the specialists and of multi-task RL (the paper's Fig. 7 a and b)."""
    from unidex_bench.specialists.curves import has_progress, plot_learning_curve

    line = None if generalist_macro is None else 100 * generalist_macro["macro"]
    # the curves are training-episode success; the dashed line is the generalist's evaluation (the paper's
    # Fig. 7 dashes its final generalist's 68.3%), labelled so that the two are not read as one measure
    label = "PCD+Contact, evaluated (macro):"
    curves = {o.split("_", 1)[1]: out / "specialists" / o for o in objects if has_progress(out / "specialists" / o)}
    if curves:
        plot_learning_curve(curves, png, title="(a) specialists", reference_line=line, reference_label=label)
    multitask = out / "multitask"
    if has_progress(multitask):
        plot_learning_curve({"multi-task RL": multitask}, png.with_name("figure_7b.png"), title="(b) multi-task RL",
                            reference_line=line, reference_label=label)


def publish(out: Path, dest: Path, archived_manifests=()) -> dict:
    """Copy the tables, figures, plan, costs, manifests (with ``archived_manifests``: those of jobs that
    finished on another machine), every evaluation's records and run file, the reference card and the
    dataset card into ``dest`` (the chosen checkpoints stay in the archive). Refused for runs
    made from a working tree that differed from its commit: a published number names a commit that made it."""
    runs = sorted((out / "evaluation" / "runs").glob("*.json"))
    dirty = [p.stem for p in runs if json.loads(p.read_text()).get("code_dirty") is not False]
    if dirty:
        raise ValueError(f"evaluations {dirty[:3]} were made from a working tree that differed from its commit; "
                         "commit, move their records aside (the evaluation stage reruns them), run again, then publish")
    dest.mkdir(parents=True, exist_ok=True)
    copied = []
    for rel in ("tables", "plan.md", "costs.md", "manifests", "evaluation/records", "evaluation/runs", "references",
                "dataset/dataset_card.json", "dataset/README.md"):
        src = out / rel
        if not src.exists():
            continue
        copy_path(src, dest / rel, ignore=("*.npz", UNFINISHED_MANIFESTS))
        copied.append(rel)
    for path in map(Path, archived_manifests):  # jobs finished on another machine, not restored here
        target = dest / "manifests" / path.parent.name / path.name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, target)
    return dict(dest=str(dest), copied=copied, archived_manifests=len(list(archived_manifests)))
