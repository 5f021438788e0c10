"""docs/ as a user reads it: every link between pages (and from the README) lands on a page and a heading
that exist, the pages stay within their size, carry no lab-notebook residue (commit hashes, issue numbers,
clock times, superseded sections), and every figures table has the one format the results file regenerates."""
from __future__ import annotations

import re

import pytest

MAX_LINES = 2500
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FIGURES = re.compile(r"<!-- figures:begin -->\n(.*?)<!-- figures:end -->", re.S)
KEY = re.compile(r"^[a-z0-9_]+(\.[a-z0-9_]+)+$")


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(text: str) -> set[str]:
    out = set()
    in_code = False
    for line in text.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and re.match(r"#{1,6} ", line):
            out.add(_slug(line.lstrip("#")))
    return out


@pytest.fixture(scope="module")
def pages(repo_root):
    return {p.name: p.read_text() for p in sorted((repo_root / "docs").glob("*.md"))}


def test_docs_fit_their_budget(pages):
    total = sum(len(t.splitlines()) for t in pages.values())
    assert total <= MAX_LINES, f"docs/*.md has {total} lines, the budget is {MAX_LINES}"


def test_every_link_lands_on_a_page_and_a_heading(repo_root, pages):
    sources = dict(pages)
    sources["../README.md"] = (repo_root / "README.md").read_text()
    bad = []
    for name, text in sources.items():
        base = (repo_root / "docs" / name).parent
        for target in LINK.findall(text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            file = (base / path).resolve() if path else (repo_root / "docs" / name).resolve()
            if not file.exists():
                bad.append(f"{name}: {target} (no such file)")
            elif anchor and file.suffix == ".md" and anchor not in _anchors(file.read_text()):
                bad.append(f"{name}: {target} (no such heading)")
    assert not bad, "broken links:\n" + "\n".join(bad)


@pytest.mark.parametrize("pattern, what", [
    (r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", "a commit hash"),
    (r"\bissues? \d+|(?<![\w&])#\d+\b", "an issue number"),
    (r"\b\d{1,2}:\d{2}(-\d{1,2}:\d{2})? UTC|\b20\d\d-\d\d-\d\d\b|\b\d{1,2} Dec\b", "a clock time or date"),
    (r"(?i)superseded", "a superseded section"),
])
def test_no_lab_notebook_residue(repo_root, pages, pattern, what):
    texts = dict(pages, **{f"campaigns/{p.name}": p.read_text()
                           for p in sorted((repo_root / "docs" / "campaigns").glob("*.yaml"))})
    hits = [f"{name}:{i}: {line.strip()}" for name, text in texts.items()
            for i, line in enumerate(text.splitlines(), 1) if re.search(pattern, line)]
    assert not hits, f"{what} in docs/:\n" + "\n".join(hits)


def test_figures_tables_have_the_one_format(pages):
    keys = {}
    for name, text in pages.items():
        tables = FIGURES.findall(text)
        assert len(tables) <= 1, f"{name}: more than one figures table"
        for table in tables:
            rows = table.strip().splitlines()
            assert rows[:2] == ["| figure | value | command |", "| --- | --- | --- |"], name
            for row in rows[2:]:
                cells = [c.strip() for c in row.strip().strip("|").split(" | ")]
                assert len(cells) == 3 and all(cells), f"{name}: {row}"
                assert KEY.match(cells[0]), f"{name}: key {cells[0]} is not snake_case.dotted"
                assert cells[2].startswith("`") and cells[2].endswith("`"), f"{name}: command {cells[2]}"
                assert cells[0] not in keys, f"{cells[0]} in {name} and {keys.get(cells[0])}"
                keys[cells[0]] = name
