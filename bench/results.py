"""Bench results: every bench script saves its tables as JSON, and this collector turns them
into docs/results.md and the README's results block.

In a bench script, one call per table:

    from results import write          # bench/ is on sys.path when a bench script runs
    write("surface", rows, columns, title="Surface map", text=[...], summary=[...])

`rows` are dicts keyed by `columns` (or sequences in their order); `summary` rows are dicts keyed
by SUMMARY_COLUMNS and go to the README. `make bench` ends with

    .venv/bin/python bench/results.py  # rewrite docs/results.md and the README block
"""
import datetime
import glob
import json
import os
import platform
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT_DIR = os.path.join(ROOT, "bench", "out")
RESULTS_MD = os.path.join(ROOT, "docs", "results.md")
README = os.path.join(ROOT, "README.md")
BEGIN, END = "<!-- results: written by make bench -->", "<!-- /results -->"
# the tables' order in docs/results.md; tables of other names follow in name order
ORDER = ["surface", "sculpt", "domain", "domain_knobs", "tetmesh", "overlay", "atlas", "parts"]
SUMMARY_COLUMNS = ["map", "input", "size", "seconds", "folds", "coverage", "distortion", "targets"]
SUMMARY_ROWS = 10


def _cell(x):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.3g}"
    return str(x).replace("|", "/")


def _commit():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _machine():
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def write(name, rows, columns, *, title=None, text=(), summary=(), commit=None, out_dir=OUT_DIR):
    """Save one bench table as bench/out/<name>.json.

    Parameters
    ----------
    name : str
        File name and sort key of the table (see ORDER).
    rows : list of dict or sequence
        One per table row, keyed by (or ordered as) `columns`; values are printed as given,
        floats with 3 significant digits.
    columns : list of str
        The table's header.
    title, text : str, list of str
        The section heading and the paragraphs under the table (column notes, targets).
    summary : list of dict
        Rows for the README's summary, keyed by SUMMARY_COLUMNS.
    commit : str, optional
        The commit the figures come from (default: the checkout's HEAD).
    out_dir : str
        Where the JSON goes (bench/out).

    Returns
    -------
    str
        The path written.
    """
    cells = [[_cell(r.get(c)) for c in columns] if isinstance(r, dict) else [_cell(x) for x in r]
             for r in rows]
    payload = {"name": name, "title": title or name, "columns": list(columns), "rows": cells,
               "text": list(text), "commit": commit or _commit(), "machine": _machine(),
               "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
               "summary": [{c: _cell(s.get(c)) for c in SUMMARY_COLUMNS} for s in summary]}
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, name + ".json")
    with open(path, "w") as f:
        json.dump(payload, f, indent=1, ensure_ascii=False)
    return path


def _number(cell):
    try:
        float(cell.rstrip("×%"))
        return True
    except ValueError:
        return cell in ("-", "")


def markdown_table(columns, rows):
    """A markdown table; columns of numbers are right-aligned."""
    align = ["--:" if rows and all(_number(r[k]) for r in rows) else ":--" for k in range(len(columns))]
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join(align) + "|"]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def load(out_dir=OUT_DIR):
    """Every saved table, in ORDER."""
    tables = []
    for p in glob.glob(os.path.join(out_dir, "*.json")):
        with open(p) as f:
            tables.append(json.load(f))
    rank = {n: i for i, n in enumerate(ORDER)}
    return sorted(tables, key=lambda t: (rank.get(t["name"], len(ORDER)), t["name"]))


def results_md(tables):
    """The text of docs/results.md."""
    out = ["# Bench results", "",
           "Written by `make bench` (each bench script, then `bench/results.py`); do not edit by hand.",
           "Timings depend on the machine and its load; the maps themselves do not.", ""]
    for t in tables:
        out += [f"## {t['title']}", "", f"Commit {t['commit']}, {t['date']}; {t['machine']}.", ""]
        out += markdown_table(t["columns"], t["rows"]) + [""]
        for para in t["text"]:
            out += [para, ""]
    return "\n".join(out).rstrip() + "\n"


def summary_block(tables):
    """The README's results block: at most SUMMARY_ROWS rows of SUMMARY_COLUMNS."""
    rows = [[s[c] for c in SUMMARY_COLUMNS] for t in tables for s in t["summary"]][:SUMMARY_ROWS]
    commits = sorted({t["commit"] for t in tables if t["summary"]})
    lines = [BEGIN] + markdown_table(SUMMARY_COLUMNS, rows)
    lines += ["", f"Figures of commit {', '.join(commits) or '-'}; every table in "
              "[docs/results.md](docs/results.md).", END]
    return "\n".join(lines)


def replace_block(text, block):
    """`text` with the part between BEGIN and END (markers included) replaced by `block`."""
    i, j = text.find(BEGIN), text.find(END)
    if i < 0 or j < i:
        raise ValueError(f"README.md has no results block ({BEGIN} ... {END})")
    return text[:i] + block + text[j + len(END):]


def collect(out_dir=OUT_DIR, results_path=RESULTS_MD, readme_path=README):
    """Rewrite docs/results.md and the README's results block from bench/out/*.json.

    Returns
    -------
    int
        The number of tables found.
    """
    tables = load(out_dir)
    if not tables:
        return 0
    with open(readme_path) as f:
        readme = replace_block(f.read(), summary_block(tables))
    with open(results_path, "w") as f:
        f.write(results_md(tables))
    with open(readme_path, "w") as f:
        f.write(readme)
    return len(tables)


if __name__ == "__main__":
    n = collect()
    print(f"[bench] {n} tables -> docs/results.md and the README's results block" if n
          else "[bench] no tables in bench/out: run the bench scripts first", file=sys.stderr)
    sys.exit(0 if n else 1)
