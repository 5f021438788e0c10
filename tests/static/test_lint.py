"""Lint: ``ruff check`` with the repository's ruff.toml over the code (ros2_ws/src, tests, bench, tools)
finds nothing; and the configuration does catch what it promises (a planted unused import, undefined
name, over-long line), so an empty report is not an empty rule set."""
from __future__ import annotations

import subprocess
import sys

import pytest

LINTED = ("ros2_ws/src", "tests", "bench", "tools")


def _ruff(repo_root, *args, cwd=None):
    cmd = [sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise",
           "--config", str(repo_root / "ruff.toml"), *args]
    return subprocess.run(cmd, cwd=cwd or repo_root, capture_output=True, text=True, timeout=120)


def test_ruff_is_installed():
    r = subprocess.run([sys.executable, "-m", "ruff", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, "ruff is not installed in this Python: run `make setup` (requirements.txt pins it)"


def test_the_code_has_no_lint_findings(repo_root):
    r = _ruff(repo_root, *LINTED)
    assert r.returncode == 0, f"ruff check found (fix them, or `ruff check --fix`):\n{r.stdout}{r.stderr}"


@pytest.mark.parametrize("source, rule", [
    ("import os\n", "F401"),                                   # unused import
    ("def f():\n    return undefined_name\n", "F821"),         # undefined name
    ("def f():\n    x = 1\n", "F841"),                         # unused local variable
    ("X = '" + "a" * 120 + "'\n", "E501"),                     # line longer than 120
    ("X = 1 \n", "W291"),                                      # trailing whitespace
])
def test_the_configuration_reports_each_rule_it_promises(repo_root, tmp_path, source, rule):
    (tmp_path / "planted.py").write_text(source)
    r = _ruff(repo_root, "planted.py", cwd=tmp_path)
    assert r.returncode == 1 and f" {rule} " in r.stdout, r.stdout + r.stderr


def test_a_line_of_120_columns_is_accepted(repo_root, tmp_path):
    (tmp_path / "ok.py").write_text("X = '" + "a" * 114 + "'\n")     # 120 columns
    r = _ruff(repo_root, "ok.py", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
