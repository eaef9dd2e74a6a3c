"""The front page, ``leaderboards/README.md``: what the published results are, on one page.

It is written from what the boards hold: the cpu reproduction's Table 4.1 (``tables/table_4_1.json``) and
every published run file (``leaderboards/**/runs/*.json``; the reproduction archive's copies are left
out), one row per run with its macro success rate, pooled 95% Wilson interval, task and protocol
versions, seed set and whether its artifact can be re-run (the inventory of ``artifacts.py``). Private
runs, the only scores no submission could have trained on, come first; then the current task version's
boards; runs on earlier task versions under a history heading. The root board's own runs
(``leaderboards/runs``) are one board among the others.

What the page shows is first collected into ``leaderboards/index.json``, the index of published results
(one entry per run: its board, run file, records, identity, score and artifact; Table 4.1's rows; the
folders of measurements): the page is rendered from the index alone, and tools that want the results
without scraping markdown read the index. ``index.html`` is the same page in HTML.
"""

from __future__ import annotations

import json
from pathlib import Path

from unidex_bench.evaluation.results import TABLE_4_1_ROWS
from unidex_bench.evaluation.stats import wilson_interval
from unidex_bench.leaderboards.artifacts import inventory
from unidex_bench.leaderboards.board import is_private, protocol_label, reference_label, task_label
from unidex_bench.paths import REPO_ROOT, atomic_write_text
from unidex_bench.tasks.versions import TASK_VERSION

TABLE_4_1 = Path("leaderboards/reproduction/cpu/tables/table_4_1.json")
INDEX = Path("leaderboards/index.json")
INDEX_VERSION = 1


def is_front(folder: Path, root: Path = REPO_ROOT) -> bool:
    """Whether ``folder`` is the repository's leaderboards/ (whose README.md is the front page)."""
    return Path(folder).resolve() == (Path(root) / "leaderboards").resolve()


def in_front(folder: Path, root: Path = REPO_ROOT) -> bool:
    """Whether ``folder`` is a board under the repository's leaderboards/ (so the front page lists its runs)."""
    front = (Path(root) / "leaderboards").resolve()
    return front in Path(folder).resolve().parents


def _boards(root: Path) -> list[Path]:
    boards = root / "leaderboards"
    return sorted({p.parent.parent for p in boards.rglob("runs/*.json") if "archive" not in p.relative_to(boards).parts})


BOARD_ORDER = ("reproduction", "zoo_v4", "task_versions", "references", "specialists", "baselines", ".")  # most read first
FRONT_TITLE = "unidex-bench results"


def _analyses(root: Path) -> list[Path]:
    """Published folders with a HOW.md but no runs of their own (measurements read from records)."""
    boards = root / "leaderboards"
    with_runs = set(_boards(root))
    return sorted(p.parent for p in boards.rglob("HOW.md")
                  if "archive" not in p.relative_to(boards).parts and p.parent not in with_runs)


def _title(board: Path, root: Path) -> str:
    """The first heading of the board's HOW.md or README.md (or, failing those, its parent folder's)."""
    for folder in (board, board.parent):
        if folder == root / "leaderboards":
            break
        for name in ("HOW.md", "README.md", "SPECIALIST.md"):
            page = folder / name
            if page.is_file():
                for line in page.read_text().splitlines():
                    if line.startswith("# ") and line[2:].strip() not in ("Leaderboards", FRONT_TITLE):
                        return line[2:].strip()
    return ""


def _order(board: str) -> tuple:
    first = board.split("/")[0]
    return (BOARD_ORDER.index(first) if first in BOARD_ORDER else len(BOARD_ORDER), board)


def _pooled(result: dict) -> tuple[int, int]:
    rows = result.get("per_object", [])
    return sum(int(r.get("successes", 0)) for r in rows), sum(int(r.get("trials", 0)) for r in rows)


def run_rows(root: Path = REPO_ROOT) -> list[dict]:
    """One row per published run: where it is, what it scored and whether it can be re-run."""
    status = {r["file"]: r["status"] for r in inventory(root)}
    rows = []
    for board in _boards(root):
        for path in sorted((board / "runs").glob("*.json")):
            result = json.loads(path.read_text())
            successes, trials = _pooled(result)
            low, high = wilson_interval(successes, trials)
            macro = result.get("groups", {}).get("overall")
            rel = str(path.relative_to(root))
            records = board / "records" / f"{path.stem}.jsonl"
            identity = board / "records" / f"{path.stem}.identity.json"
            rows.append(dict(board=str(board.relative_to(root / "leaderboards")) if board != root / "leaderboards" else ".",
                             run=result.get("run", path.stem), policy=result.get("policy", {}).get("name", "?"),
                             task=task_label(result), protocol=protocol_label(result), references=reference_label(result),
                             private=is_private(result), objects=len(result.get("per_object", [])),
                             successes=successes, trials=trials,
                             macro=None if macro is None else round(100 * macro, 1),
                             interval=f"[{100 * low:.1f}, {100 * high:.1f}]" if trials else "",
                             artifact=status.get(rel, "?"), file=rel,
                             records=str(records.relative_to(root)) if records.is_file() else None,
                             # runs published before identities were recorded (protocol 1) have none
                             identity=str(identity.relative_to(root)) if identity.is_file() else None))
    return rows


def _table_4_1_rows(root: Path) -> list[dict] | None:
    """Table 4.1's rows as the index keeps them (None where the reproduction has not been published)."""
    path = root / TABLE_4_1
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    paper = data.get("paper", {}).get("macros", {})
    names = {label: name for label, name, _ in TABLE_4_1_ROWS}
    return [dict(key=key, row=names.get(key, key), macro=round(100 * m["macro"], 1),
                 interval=[round(100 * m["ci_low"], 1), round(100 * m["ci_high"], 1)],
                 paper=paper[key] if isinstance(paper.get(key), (int, float)) else None)
            for key, m in data.get("macros", {}).items()]


def _table_4_1(rows: list[dict] | None) -> list[str]:
    if rows is None:
        return []
    lines = ["## Table 4.1 at the cpu scale (task version 3, one published seed)", "",
             "From `leaderboards/reproduction/cpu/` (per-object cells, unseen objects, training seeds and the "
             "paired tests are in `tables/table_4_1.md`; the budget and where it went in `plan.md` and "
             "`costs.md`). Specialists: 100 trials per object; generalists: 50. **This is the cpu scale**: "
             "specialists trained for minutes, 30 demonstrations per object against the paper's 1,000, so no "
             "generalist reaches reference replay; it is not the paper's scale.", "",
             "| row | macro % (ours) | pooled 95% interval | paper |", "|---|---|---|---|"]
    for r in rows:
        theirs = "—" if r["paper"] is None else f"{r['paper']:.1f}"
        lines.append(f"| {r['row']} | {r['macro']:.1f} | [{r['interval'][0]:.1f}, {r['interval'][1]:.1f}] | {theirs} |")
    return lines + [""]


def build_index(root: Path = REPO_ROOT) -> dict:
    """The index of published results, from the run files, Table 4.1's table and the boards' pages: all
    that the front page shows. Paths are relative to the repository."""
    rows = run_rows(root)
    boards = {r["board"] for r in rows}
    table = _table_4_1_rows(root)
    return dict(index_version=INDEX_VERSION, written_by="unidex-bench leaderboard", task_version=TASK_VERSION,
                table_4_1=None if table is None else dict(file=str(TABLE_4_1), rows=table),
                boards={b: _title(root / "leaderboards" / b, root) for b in sorted(boards, key=_order)},
                runs=rows,
                analyses=[dict(folder=str(a.relative_to(root)), title=_title(a, root)) for a in _analyses(root)],
                experiments="experiments/README.md" if (root / "experiments" / "README.md").is_file() else None)


def write_index(root: Path = REPO_ROOT) -> dict:
    """Write ``leaderboards/index.json`` and return it."""
    index = build_index(root)
    atomic_write_text(root / INDEX, json.dumps(index, indent=1) + "\n")
    return index


def write_front_page(root: Path = REPO_ROOT) -> Path:
    """Write ``leaderboards/index.json``, then ``leaderboards/README.md`` and ``index.html`` from it."""
    text = render_front_page(write_index(root))
    out = root / "leaderboards" / "README.md"
    atomic_write_text(out, text)
    atomic_write_text(out.with_name("index.html"), front_page_html(text))
    return out


def render_front_page(index: dict) -> str:
    """The front page's markdown, from the index alone."""
    import pandas as pd

    rows = index["runs"]
    lines = [f"# {FRONT_TITLE}", "",
             "Everything published here, on one page. Each row links to its run file (provenance: clean commit, "
             "configuration, reference set, backend, versions, the command) and to its per-trial records; each "
             "board's `HOW.md` says how it was made. Every number is from a 2-core CPU at the **cpu scale** unless "
             "its board says otherwise. Re-check any row with `unidex-bench verify <run file> --trials 10`; "
             "`ARTIFACTS.md` says which rows can be re-run and from what. Rebuilt by `unidex-bench leaderboard` "
             "from `index.json`, the index of every published run (for tools: read it instead of this page).", ""]
    lines += _table_4_1((index.get("table_4_1") or {}).get("rows"))
    private = [r for r in rows if r["private"]]
    lines += ["## Trusted scores: private seed sets", ""]
    lines += [_runs_table(pd, private), ""] if private else [
        "None yet. A private run's trials come from the organizer's secret (`evaluate --seed-set private:FILE`), "
        "so no submission can have seen them; every row below is on the published seeds, which a submission "
        "could in principle have trained on.", ""]
    current = f"v{index['task_version']}"
    public = [r for r in rows if not r["private"]]
    lines += [f"## Every published run on the current task ({current}, public seeds)", "",
              "Macro = unweighted mean over the run's objects; the interval is the pooled Wilson 95% interval over "
              "its trials. Rows of different task versions, protocol versions or reference sets are never pooled. "
              "`artifact`: whether the policy can be re-run (`ARTIFACTS.md`).", ""]
    lines += _board_sections(pd, [r for r in public if r["task"] == current], index["boards"])
    older = [r for r in public if r["task"] != current]
    if older:
        lines += ["## History: runs on earlier task versions", "",
                  f"Scored on task versions before {current} (`CHANGELOG.md` says what each changed), kept with "
                  "their records; never pooled with the rows above.", ""]
        lines += _board_sections(pd, older, index["boards"])
    if index["analyses"]:
        lines += ["## Measurements from the records", "",
                  "Folders that analyse published records or runs (each `HOW.md` gives its command, commit and data):", ""]
        lines += [f"- `{Path(a['folder']).relative_to('leaderboards')}`: {a['title'] or 'see its HOW.md'}"
                  for a in index["analyses"]]
        lines.append("")
    if index.get("experiments"):
        lines += ["## Experiments", "",
                  "Tuning and development runs that the documentation cites (recipe searches, diagnostics) are kept, "
                  "with their records, in `experiments/` (see its `README.md`), apart from these boards: none of them "
                  "is a published result.", ""]
    return "\n".join(lines).rstrip() + "\n"


# wide tables scroll inside their own box, so the page itself never scrolls sideways at 1280 px
FRONT_PAGE_STYLE = (
    "body{font-family:sans-serif;margin:1em auto;max-width:1260px;padding:0 10px}"
    "table{border-collapse:collapse;font-size:13px;display:block;overflow-x:auto;max-width:100%}"
    "th,td{border:1px solid #ccc;padding:3px 6px;white-space:nowrap}th{background:#f0f0f0}"
    "code{background:#f4f4f4;padding:0 2px}p,li{max-width:1000px;line-height:1.4}"
)


def front_page_html(markdown_text: str) -> str:
    """``leaderboards/index.html``: the front page's markdown as one HTML page (Python-Markdown, tables
    extension), its links to run files and records relative to leaderboards/ as in the markdown."""
    import html

    import markdown

    body = markdown.markdown(markdown_text, extensions=["tables"])
    return (f"<!doctype html><html><head><meta charset=\"utf-8\"><title>{html.escape(FRONT_TITLE)}</title>"
            f"<style>{FRONT_PAGE_STYLE}</style></head><body>\n{body}\n</body></html>\n")


def _board_sections(pd, rows: list[dict], titles: dict[str, str]) -> list[str]:
    """One table per board (most read first), each under its board's title."""
    lines = []
    for board in sorted({r["board"] for r in rows}, key=_order):
        title = titles.get(board, "")
        name = "the root board, `runs/`" if board == "." else f"`{board}`"
        lines += [f"### {name}" + (f": {title}" if title else ""), "",
                  _runs_table(pd, [r for r in rows if r["board"] == board]), ""]
    return lines


def _runs_table(pd, rows: list[dict]) -> str:
    table = pd.DataFrame(rows)
    table["file"] = [_links(r) for r in rows]
    table = table[["run", "policy", "task", "protocol", "references", "objects", "trials", "macro", "interval",
                   "artifact", "file"]]
    return table.rename(columns={"macro": "macro %", "interval": "95% interval"}).to_markdown(index=False)


def _links(row: dict) -> str:
    """A row's links, relative to leaderboards/: its run file and the per-trial records beside it."""
    def rel(path: str) -> Path:
        return Path(path).relative_to("leaderboards")

    links = f"[run file]({rel(row['file'])})"
    return links + (f" · [records]({rel(row['records'])})" if row.get("records") else "")
