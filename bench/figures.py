#!/usr/bin/env python3
"""The figures of record: compute them into ``bench/results/figures.json`` and keep the docs' tables of
figures in step with that file.

    python bench/figures.py                 # every cheap figure (cartpend_bringup.figures.CHEAP)
    python bench/figures.py KEY [KEY ...]   # only these
    python bench/figures.py --render        # rewrite the docs' figure tables from the results file
    python bench/figures.py --check         # exit 1 if a docs table and the results file disagree

``make figures`` runs the first and then ``--render``. Each entry of the results file holds the value,
its unit, the command that reproduces it, when and on what it was measured (date, load average,
commit, machine); ``tests/figures`` recomputes the cheap ones and fails on drift, and
``tests/static/test_figures_docs.py`` runs ``--check``.

A docs table of figures sits between ``<!-- figures:begin -->`` and ``<!-- figures:end -->`` and has
the columns ``| figure | value | command |``; ``--render`` fills the value and the command of every row
from the results file; a row whose key is not in it yet is kept as written and listed.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import time

import benchlib

RESULTS_FILE = benchlib.RESULTS / "figures.json"
DOCS = benchlib.ROOT / "docs"
BEGIN, END = "<!-- figures:begin -->", "<!-- figures:end -->"
HEADER = "| figure | value | command |\n| --- | --- | --- |\n"


def load_results(path=RESULTS_FILE) -> dict:
    if not path.exists():
        return {}
    return json.loads(path.read_text())["figures"]


def save_results(figures: dict, path=RESULTS_FILE) -> None:
    """Write atomically (a temporary file renamed over the old one): never a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"figures": dict(sorted(figures.items()))}, indent=2) + "\n")
    os.replace(tmp, path)


def _commit() -> str:
    try:
        out = subprocess.run(["git", "-C", str(benchlib.ROOT), "describe", "--always", "--dirty"],
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def format_value(entry: dict) -> str:
    v, unit = entry["value"], entry["unit"]
    if unit.startswith("of "):
        return f"{int(v)} {unit}"
    if isinstance(v, float) and v == float("inf"):
        return "never"
    return f"{v:.4g} {unit}".strip()


def compute(keys, cheap) -> dict:
    out, commit = {}, _commit()
    for key in keys:
        fig = cheap[key]
        started = time.perf_counter()
        value = fig.compute()
        wall = time.perf_counter() - started
        out[key] = {"value": value, "unit": fig.unit, "tolerance": fig.tolerance, "command": fig.command,
                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                    "load": round(os.getloadavg()[0], 2), "commit": commit,
                    "machine": f"{platform.machine()}, {os.cpu_count()} cores", "wall_s": round(wall, 1)}
        print(f"{key}: {format_value(out[key])}  ({wall:.1f} s, load {out[key]['load']})", flush=True)
    return out


_ROW = re.compile(r"^\|\s*`?([A-Za-z0-9_.\-]+)`?\s*\|")


def render_text(text: str, figures: dict) -> tuple[str, list[str], list[str]]:
    """``text`` with every figures table's rows filled from ``figures``, the problems found (rows that
    are not rows of the table) and the keys not in the results file yet (their rows are kept as written)."""
    problems, pending, out, pos = [], [], [], 0
    while True:
        a = text.find(BEGIN, pos)
        if a < 0:
            out.append(text[pos:])
            break
        b = text.find(END, a)
        if b < 0:
            problems.append(f"{BEGIN} without {END}")
            out.append(text[pos:])
            break
        out.append(text[pos:a + len(BEGIN)] + "\n")
        rows = []
        for line in text[a + len(BEGIN):b].strip().splitlines():
            if line.startswith("| figure ") or set(line.replace("|", "").strip()) <= {"-", " "}:
                continue
            m = _ROW.match(line)
            if not m:
                problems.append(f"not a figures row: {line!r}")
                continue
            key = m.group(1)
            if key not in figures:
                pending.append(key)
                rows.append(line)
                continue
            e = figures[key]
            rows.append(f"| {key} | {format_value(e)} | `{e['command']}` |")
        out.append(HEADER + "\n".join(rows) + "\n")
        pos = b
    return "".join(out), problems, pending


def docs_pages():
    return sorted(p for p in [benchlib.ROOT / "README.md", *DOCS.rglob("*.md")] if p.exists())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("keys", nargs="*", help="figures to compute (default: every cheap one)")
    ap.add_argument("--render", action="store_true", help="rewrite the docs' figure tables")
    ap.add_argument("--check", action="store_true", help="exit 1 where a docs table and the file disagree")
    a = ap.parse_args(argv)
    figures = load_results()
    if a.render or a.check:
        bad = 0
        for page in docs_pages():
            text = page.read_text()
            new, problems, pending = render_text(text, figures)
            name = page.relative_to(benchlib.ROOT)
            for p in problems:
                print(f"{name}: {p}", file=sys.stderr)
            bad += len(problems)
            if pending:
                print(f"{name}: {len(pending)} figure(s) not in {RESULTS_FILE.name} yet: {', '.join(pending)}")
            if new != text:
                if a.check:
                    print(f"{name}: a figures table differs from {RESULTS_FILE.name} "
                          f"(python bench/figures.py --render)", file=sys.stderr)
                    bad += 1
                else:
                    page.write_text(new)
                    print(f"rendered {name}")
        return 1 if bad else 0
    from cartpend_bringup.figures import CHEAP

    unknown = [k for k in a.keys if k not in CHEAP]
    if unknown:
        print(f"figures: unknown {unknown}; cheap figures: {sorted(CHEAP)}", file=sys.stderr)
        return 2
    figures.update(compute(a.keys or list(CHEAP), CHEAP))
    save_results(figures)
    print(f"wrote {RESULTS_FILE.relative_to(benchlib.ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
