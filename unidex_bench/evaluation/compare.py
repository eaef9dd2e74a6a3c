"""`unidex-bench compare`: two policies on the same trials, trial by trial.

Two records files (each with its ``.identity.json``) are paired by trial key (object / evaluation seed /
trial index). Per object and over all shared trials this gives each policy's successes with Wilson
intervals, the discordant pairs (trials only A lifts, trials only B lifts) and the exact McNemar p-value
of that split: paired trials tell apart differences that two independent intervals cannot.

Where both records name each trial's reference (its index in the set), the pairs are also split by
reference: which of an object's references a policy fixes or breaks.

Records made under another task or protocol version are not the same trials and are refused. Records on
different reference sets are compared only when asked (``allow_other_references``), e.g. a specialist
trained on one set and run on another, and the result says so; likewise records of one policy under two
task versions (``allow_other_task_versions``): the same seeds, placements and references, so the pairs
measure what the version changed.

PhysX's CPU results depend on the processor: the same commit, packages and seeds gave reference replay
of the bleach cleanser 74/100 on an Intel Xeon and 76/100 on an AMD EPYC, 12 of the 100 trials
differing. Where both records' run files (``../runs/<name>.json``, as the evaluator writes them) name
different CPUs, the result carries a warning: the pairs are then not the same simulated trials.
"""

from __future__ import annotations

import json
from pathlib import Path

from unidex_bench.evaluation.stats import paired_exact_test, wilson_interval
from unidex_bench.runs.records import identity_path, load_records


def _identity(records: Path) -> dict:
    path = identity_path(records)
    if not path.is_file():
        raise FileNotFoundError(f"{records}: no identity file {path.name} beside it; compare reads records that "
                                "`unidex-bench evaluate` (or `select`) wrote")
    return json.loads(path.read_text())


def _summary(pairs: list[tuple[bool, bool]]) -> dict:
    n = len(pairs)
    a, b = sum(x for x, _ in pairs), sum(y for _, y in pairs)
    only_a = sum(x and not y for x, y in pairs)
    only_b = sum(y and not x for x, y in pairs)
    return dict(trials=n, a=a, b=b, a_ci=wilson_interval(a, n), b_ci=wilson_interval(b, n), only_a=only_a,
                only_b=only_b, p_value=paired_exact_test(only_a, only_b))


def records_device(records: Path) -> str | None:
    """The CPU (or GPU) the records were made on, from the run file beside the records folder."""
    run_file = records.parent.parent / "runs" / f"{records.stem}.json"
    try:
        return json.loads(run_file.read_text())["config"]["device"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def compare_records(a: Path, b: Path, allow_other_references: bool = False,
                    allow_other_task_versions: bool = False) -> dict:
    """The paired comparison of records files ``a`` and ``b`` on the trials both hold."""
    a, b = Path(a), Path(b)
    ida, idb = _identity(a), _identity(b)
    for part in ("task", "protocol"):
        va, vb = ida.get(part, {}).get("version"), idb.get(part, {}).get("version")
        if va != vb and part == "task" and allow_other_task_versions:
            continue
        if va != vb:
            raise ValueError(f"{a.name} ran {part} version {va}, {b.name} {part} version {vb}: not the same trials. "
                             "Evaluate both under one version (CHANGELOG.md says what each changed)")
    sets = [i.get("references", {}).get("id") for i in (ida, idb)]
    if sets[0] != sets[1] and not allow_other_references:
        raise ValueError(f"{a.name} ran on the reference set {sets[0]!r}, {b.name} on {sets[1]!r}; pass "
                         "--allow-other-references to compare them anyway")
    ra, rb = load_records(a), load_records(b)
    shared = sorted(set(ra) & set(rb))
    if not shared:
        raise ValueError(f"{a.name} and {b.name} share no trial (keys object/seed/index): evaluate both on the "
                         "same objects, seeds and trials")
    by_object: dict[str, list[tuple[bool, bool]]] = {}
    by_reference: dict[str, dict[int, list[tuple[bool, bool]]]] = {}
    for key in shared:
        pair = (bool(ra[key]["success_once"]), bool(rb[key]["success_once"]))
        by_object.setdefault(ra[key]["object_id"], []).append(pair)
        ref = ra[key].get("reference_index")
        if ref is not None and ref == rb[key].get("reference_index"):  # one set: the seed draws one reference
            by_reference.setdefault(ra[key]["object_id"], {}).setdefault(int(ref), []).append(pair)
    devices = [records_device(a), records_device(b)]
    warning = (f"made on different devices (A: {devices[0]}; B: {devices[1]}): PhysX's CPU results depend on the "
               "processor, so these pairs are not the same simulated trials; compare on records from one device"
               if None not in devices and devices[0] != devices[1] else None)
    return dict(a=str(a), b=str(b), policy_a=ida.get("policy", {}).get("name"), policy_b=idb.get("policy", {}).get("name"),
                references=sets, task_versions=[i.get("task", {}).get("version") for i in (ida, idb)],
                devices=devices, warning=warning,
                unshared=dict(a=len(ra) - len(shared), b=len(rb) - len(shared)),
                objects={o: _summary(p) for o, p in sorted(by_object.items())},
                # per object and reference index, where both records name it (older records do not)
                references_by_index={o: {str(k): _summary(p) for k, p in sorted(refs.items())}
                                     for o, refs in sorted(by_reference.items())},
                all=_summary([p for ps in by_object.values() for p in ps]))


def format_comparison(result: dict, labels: tuple[str, str]) -> str:
    la, lb = labels
    lines = [f"A = {la}: {result['a']}", f"B = {lb}: {result['b']}"]
    if result["references"][0] != result["references"][1]:
        lines.append(f"reference sets differ: A {result['references'][0]}, B {result['references'][1]}")
    versions = result.get("task_versions", [None, None])
    if versions[0] != versions[1]:
        lines.append(f"task versions differ: A {versions[0]}, B {versions[1]} (the same trial seeds under each)")
    if result.get("warning"):
        lines.append(f"warning: {result['warning']}")
    lines.append(f"{'object':<22} {'trials':>6} {'A':>16} {'B':>16} {'only A':>7} {'only B':>7} {'exact p':>8}")

    def row(name, s):
        fmt = lambda k, ci: f"{k} [{100 * ci[0]:.0f},{100 * ci[1]:.0f}]"
        return (f"{name:<22} {s['trials']:>6} {fmt(s['a'], s['a_ci']):>16} {fmt(s['b'], s['b_ci']):>16} "
                f"{s['only_a']:>7} {s['only_b']:>7} {s['p_value']:>8.2g}")

    for o, s in result["objects"].items():  # each object, then its references (where the records name them)
        lines.append(row(o, s))
        lines += [row(f"  reference {k}", r) for k, r in result.get("references_by_index", {}).get(o, {}).items()]
    if len(result["objects"]) > 1:
        lines.append(row("all", result["all"]))
    if any(result["unshared"].values()):
        lines.append(f"trials in one file only (left out): A {result['unshared']['a']}, B {result['unshared']['b']}")
    return "\n".join(lines)
