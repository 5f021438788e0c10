"""docs/tutorial.md runs as written: every ```console block (its ``$ `` lines, as one bash script) and every
```python block is run in order in one temporary directory, and fails the test if it exits non-zero; a
python block followed by an ```output block must print exactly that. A block right after the line
``<!-- tutorial: slow -->`` is marked slow (``-m "not slow"`` leaves it out; it must not be needed by
the blocks after it).

ROS processes of a block get LOCALHOST discovery and a domain reserved for the test (``multiproc_env``);
every process a console block starts in the background is stopped when the block ends.
"""
from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
PAGE = ROOT / "docs" / "tutorial.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```\n", re.S | re.M)
SLOW = "<!-- tutorial: slow -->"


def blocks() -> list[dict]:
    """The page's runnable blocks in order: kind, code, expected output (or None), line, slow."""
    text = PAGE.read_text()
    found = [(m.group(1), m.group(2), m.start()) for m in FENCE.finditer(text)]
    out = []
    for i, (kind, body, start) in enumerate(found):
        if kind not in ("console", "python"):
            continue
        expected = None
        if kind == "python" and i + 1 < len(found) and found[i + 1][0] == "output":
            expected = found[i + 1][1]
        before = text[:start].rstrip("\n").rsplit("\n", 1)[-1]
        out.append({"kind": kind, "body": body, "expected": expected, "slow": before.strip() == SLOW,
                    "line": text.count("\n", 0, start) + 1})
    return out


def console_script(body: str) -> str:
    """The commands of a console block: its ``$ `` lines (with their ``\\`` continuations)."""
    lines, cont = [], False
    for line in body.splitlines():
        if line.startswith("$ ") or cont:
            lines.append(line[2:] if line.startswith("$ ") and not cont else line)
            cont = line.endswith("\\")
    return "\n".join(lines)


BLOCKS = blocks()
PARAMS = [pytest.param(b, id=f"line{b['line']}-{b['kind']}",
                       marks=[pytest.mark.slow, pytest.mark.timeout(900)] if b["slow"] else [])
          for b in BLOCKS]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> pathlib.Path:
    return tmp_path_factory.mktemp("tutorial")


def test_the_tutorial_has_its_blocks():
    kinds = [b["kind"] for b in BLOCKS]
    assert kinds.count("console") >= 7 and kinds.count("python") >= 3, kinds
    assert any(b["expected"] for b in BLOCKS), "no python block with an output block"


@pytest.mark.parametrize("block", PARAMS)
def test_tutorial_block(block, workdir, multiproc_env):
    env = dict(multiproc_env, CARTPEND_ROOT=str(ROOT), MPLBACKEND="Agg")
    if block["kind"] == "console":
        script = console_script(block["body"])
        assert script, f"console block at line {block['line']} has no $ lines"
        # stop whatever the block left running in the background, then report the block's own status
        cmd = ["bash", "-c", "set -eo pipefail\n"
               "trap 'rc=$?; jobs -p | xargs -r kill 2>/dev/null; wait; exit $rc' EXIT\n" + script]
        proc = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True)
    else:
        proc = subprocess.run([sys.executable, "-"], input=block["body"], cwd=workdir, env=env,
                              capture_output=True, text=True)
    where = f"docs/tutorial.md line {block['line']}"
    assert proc.returncode == 0, (f"{where}: exit {proc.returncode}\n--- stdout\n{proc.stdout[-3000:]}"
                                  f"\n--- stderr\n{proc.stderr[-3000:]}")
    if block["expected"] is not None:
        assert proc.stdout == block["expected"], f"{where}: printed\n{proc.stdout}\nthe page says\n{block['expected']}"


def test_no_block_is_left_out_by_a_typo():
    """Every fence of the page is console, python, output or plain text: a ```bash block would not run."""
    kinds = {m.group(1) for m in FENCE.finditer(PAGE.read_text())}
    assert kinds <= {"console", "python", "output", "text", ""}, kinds
    assert os.path.exists(PAGE)
