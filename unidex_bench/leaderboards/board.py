"""Result files (one JSON per run in leaderboards/runs/) and the pages rebuilt from them:
leaderboards/README.md (markdown) and leaderboards/index.html (a static page with a sortable
per-object table and the bar chart)."""

from __future__ import annotations

import html
import json
from pathlib import Path

import pandas as pd

from unidex_bench.evaluation.results import bar_chart
from unidex_bench.paths import REPO_ROOT, atomic_write_bytes, atomic_write_text
from unidex_bench.references.sets import UNRECORDED_REFERENCE_SET, canonical_name


def load_results(out_dir: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((Path(out_dir) / "runs").glob("*.json"))]


def _wide(results: list[dict]) -> pd.DataFrame:
    rows = []
    for r in results:
        row = {"run": r["run"], "policy": r["policy"].get("name", "?"), "protocol": protocol_label(r),
               "task": task_label(r), "references": reference_label(r), "trials": r["trials"],
               "macro %": 100 * r["groups"]["overall"]}
        for o in r["per_object"]:
            row[o["object_id"]] = 100 * o["rate"]
        rows.append(row)
    df = pd.DataFrame(rows)
    return df.sort_values("macro %", ascending=False) if len(df) else df


def protocol_label(result: dict) -> str:
    """e.g. "5x100 v2": evaluation seeds x trials per seed and the protocol version (runs written before
    versions were recorded are version 1); "private 5x100 v3" on a private seed set."""
    c = result["config"]
    version = c.get("protocol", {}).get("version", 1)
    private = "private " if is_private(result) else ""
    return f"{private}{c.get('seeds', len(result.get('eval_seeds', [])))}x{c.get('trials_per_seed', '?')} v{version}"


def is_private(result: dict) -> bool:
    """Scored on a private seed set: trials no submitter could have simulated beforehand."""
    return str(result["config"].get("protocol", {}).get("seed_set", "public")).startswith("private")


def task_label(result: dict) -> str:
    """e.g. "v4": the task version a run was scored on (runs written before versions were recorded are
    version 1); runs of different task versions are never pooled."""
    return f"v{result['config'].get('task', {}).get('version', 1)}"


def reference_label(result: dict) -> str:
    """The reference set a run drew from, by its canonical name (legacy aliases name the same set; runs
    written before it was recorded used UNRECORDED_REFERENCE_SET)."""
    return canonical_name(result["config"].get("references", {}).get("id", UNRECORDED_REFERENCE_SET))


def is_full_protocol(result: dict) -> bool:
    from unidex_bench.evaluation.protocol import TRIALS_PER_SEED, EVAL_SEEDS

    c = result["config"]
    return c.get("seeds") == len(EVAL_SEEDS) and c.get("trials_per_seed") == TRIALS_PER_SEED


def _failures(results: list[dict]) -> pd.DataFrame:
    from unidex_bench.evaluation.results import FAILURE_MODES

    rows = []
    for r in results:
        objs = r["per_object"]
        if not objs or f"fail_{FAILURE_MODES[0]}" not in objs[0]:
            continue
        row = {"run": r["run"], "trials": r["trials"], "successes": sum(o["successes"] for o in objs)}
        row.update({m: sum(o.get(f"fail_{m}", 0) for o in objs) for m in FAILURE_MODES})
        rows.append(row)
    return pd.DataFrame(rows)


def rebuild(out_dir: Path) -> tuple[Path, Path]:
    """Rebuild README.md, index.html and the bar chart from every result file."""
    out_dir = Path(out_dir)
    results = load_results(out_dir)
    wide = _wide(results)
    plot = None
    if results:
        tables = {r["run"]: pd.DataFrame(r["per_object"]) for r in results}
        plot = bar_chart(tables, out_dir / "success.png")
    md = ["# Leaderboards", "",
          "Per-object lift-and-hold success (%) on the seeded protocol; macro = unweighted mean over objects. "
          "Each run's file in `runs/` holds its provenance (policy, checkpoint sha256, config, code commit, "
          "seeds, trial counts, date). Rebuilt by `unidex-bench leaderboard`.", ""]
    if len(wide):
        full = {r["run"] for r in results if is_full_protocol(r) and not is_private(r)}
        private = {r["run"] for r in results if is_private(r)}
        for title, part in (("Private seed sets (trials no submission could have seen: the trusted scores)",
                             wide[wide.run.isin(private)]),
                            ("Full protocol (5 evaluation seeds x 100 trials per object)", wide[wide.run.isin(full)]),
                            ("Smaller runs (fewer seeds or trials: wider intervals, not the published protocol)",
                             wide[~wide.run.isin(full | private)])):
            if len(part):
                md += [f"## {title}", "", part.to_markdown(index=False, floatfmt=".1f"), ""]
        md += ["![success per object](success.png)", ""]
        fails = _failures(results)
        if len(fails):
            md += ["Failed trials by how they failed (summed over objects; runs recorded before failure modes were "
                   "kept are left out):", "", fails.to_markdown(index=False), ""]
    else:
        md.append("No results yet.")
    from unidex_bench.leaderboards.front_page import is_front, write_front_page

    readme, page = out_dir / "README.md", out_dir / "index.html"
    if is_front(out_dir):  # the repository's leaderboards/: its pages are the front page, this board a part
        write_front_page(Path(out_dir).resolve().parent)
    else:
        atomic_write_text(readme, "\n".join(md) + "\n")
        atomic_write_text(page, _html(results, plot is not None))
    return readme, page


def short_name(object_id: str) -> str:
    """'004_sugar_box' -> 'sugar box': the page's column headers."""
    name = object_id.split("_", 1)[1] if object_id[:3].isdigit() else object_id
    return name.replace("_", " ")


def _html(results: list[dict], has_plot: bool) -> str:
    """A page that fits a laptop screen (1280 px): short object names under seen/unseen headers, each
    rate with its Wilson 95% interval, macro columns, and each run's name linking to its run file."""
    from unidex_bench.objects.specs import SEEN_OBJECTS, UNSEEN_OBJECTS

    present = {o["object_id"] for r in results for o in r["per_object"]}
    seen = [o for o in SEEN_OBJECTS if o in present]
    unseen = [o for o in UNSEEN_OBJECTS if o in present]
    macros = ["overall"] + [g for g in ("seen", "unseen") if any(g in r["groups"] for r in results)]
    fixed = ["run", "protocol", "trials"]
    head1 = "".join(f'<th rowspan="2" data-col="{i}">{c}</th>' for i, c in enumerate(fixed))
    head1 += f'<th colspan="{len(macros)}">macro %</th>'
    head1 += f'<th colspan="{len(seen)}">seen objects</th>' if seen else ""
    head1 += f'<th colspan="{len(unseen)}">unseen objects</th>' if unseen else ""
    head2 = "".join(f'<th data-col="{len(fixed) + i}">{html.escape(c)}</th>'
                    for i, c in enumerate(macros + [short_name(o) for o in seen + unseen]))
    body = []
    order = sorted(results, key=lambda r: -r["groups"]["overall"])
    for r in order:
        objs = {o["object_id"]: o for o in r["per_object"]}
        cells = [f'<td class="run" data-v="{html.escape(r["run"])}"><a href="runs/{html.escape(r["run"])}.json">'
                 f'{html.escape(r["run"])}</a></td>',
                 f'<td data-v="{html.escape(protocol_label(r))}">{html.escape(protocol_label(r))}<br><small>'
                 f'{html.escape(reference_label(r))}, task {task_label(r)}</small></td>',
                 f'<td data-v="{r["trials"]}">{r["trials"]}</td>']
        for m in macros:
            v = r["groups"].get(m)
            cells.append(f'<td data-v="{-1 if v is None else 100 * v}">{"" if v is None else f"{100 * v:.1f}"}</td>')
        for o in seen + unseen:
            if o not in objs:
                cells.append('<td data-v="-1"></td>')
                continue
            x = objs[o]
            cells.append(f'<td data-v="{100 * x["rate"]}">{100 * x["rate"]:.1f}<br><small>'
                         f'{100 * x["ci_low"]:.0f}-{100 * x["ci_high"]:.0f}</small></td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    plot = '<img id="plot" src="success.png" alt="success per object">' if has_plot else ""
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><meta name="viewport" content="width=device-width">
<title>unidex-bench leaderboard</title>
<style>body{{font-family:sans-serif;margin:1em;max-width:1260px}}table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:3px 5px;text-align:right}}th{{background:#eee}}th[data-col]{{cursor:pointer}}
td.run{{text-align:left;max-width:190px;word-break:break-all}}small{{color:#666}}
#plot{{max-width:100%;height:auto;display:block;margin-top:1em}}</style></head>
<body><h1>unidex-bench leaderboard</h1>
<p>Lift-and-hold success (%) per object with its Wilson 95% interval below; macro = unweighted mean over
objects; protocol = evaluation seeds x trials per seed and the protocol version (the full protocol is
5x100), with the reference set below it. Each run links to its run file (policy, checkpoint hash, commit, configuration). Click a column
to sort.</p>
<table id="board"><thead><tr>{head1}</tr><tr>{head2}</tr></thead><tbody>{''.join(body)}</tbody></table>
{plot}
<script>
document.querySelectorAll('#board th[data-col]').forEach(th => th.onclick = () => sortBy(+th.dataset.col));
function sortBy(col) {{
  const tb = document.querySelector('#board tbody');
  const rows = Array.from(tb.rows);
  const asc = tb.dataset.col == col && tb.dataset.dir != 'asc';
  rows.sort((a, b) => {{
    const x = a.cells[col].dataset.v, y = b.cells[col].dataset.v;
    const nx = parseFloat(x), ny = parseFloat(y);
    const c = (isNaN(nx) || isNaN(ny)) ? x.localeCompare(y) : nx - ny;
    return asc ? c : -c;
  }});
  rows.forEach(r => tb.appendChild(r));
  tb.dataset.col = col; tb.dataset.dir = asc ? 'asc' : 'desc';
}}
</script></body></html>
"""


def publish(source: Path, run: str, dest: Path) -> tuple[Path, Path]:
    """Copy one evaluated run (its run file, records and records identity) from ``source`` into the published
    leaderboard ``dest`` and rebuild its pages (and, for a board of the repository's leaderboards/, the index
    and the front page). Refused for a run made from a tree that differed from its
    commit, for a name ``dest`` already holds with other contents, and for a run on another reference set
    than the runs ``dest`` holds (records of different reference sets are never pooled)."""
    source, dest = Path(source), Path(dest)
    run_file = source / "runs" / f"{run}.json"
    if not run_file.is_file():
        have = sorted(p.stem for p in (source / "runs").glob("*.json"))
        raise FileNotFoundError(f"{run_file}: no such run; runs under {source}: {have or 'none'}")
    result = json.loads(run_file.read_text())
    if result.get("code_dirty") is not False:
        raise ValueError(f"{run}: made from a working tree that differed from commit {result.get('code_commit')} "
                         "(or outside a checkout); commit, evaluate again, then publish")
    spec = str(result.get("policy", {}).get("spec", ""))
    if Path(spec).is_absolute():
        raise ValueError(f"{run}: its policy is recorded by an absolute path ({spec}), which names one machine; "
                         "evaluate a checkpoint inside the repository (recorded relative to it) or by a relative path")
    others = [r for r in load_results(dest) if r["run"] != run and reference_label(r) != reference_label(result)]
    if others:
        raise ValueError(f"{run} drew from the reference set {reference_label(result)!r}, but {dest} holds runs on "
                         f"{reference_label(others[0])!r} ({', '.join(r['run'] for r in others[:3])}); records of "
                         "different reference sets are never pooled: publish it into another leaderboard (--to)")
    files = [(run_file, dest / "runs" / run_file.name)]
    for name in (f"{run}.jsonl", f"{run}.identity.json", f"{run}.trial_keys"):  # the keys: for `verify`
        if (source / "records" / name).is_file():
            files.append((source / "records" / name, dest / "records" / name))
    for src, dst in files:
        if dst.is_file() and dst.read_bytes() != src.read_bytes():
            raise ValueError(f"{dst} exists with other contents; publish under another run name")
    for src, dst in files:
        atomic_write_bytes(dst, src.read_bytes())
    pages = rebuild(dest)
    from unidex_bench.leaderboards.front_page import in_front, write_front_page

    if in_front(dest):  # a board of the repository's leaderboards/: the index and the front page list the run
        write_front_page(REPO_ROOT)
    return pages
