"""The docs' tables of figures agree with the results file (bench/results/figures.json): every row whose
key is recorded shows the recorded value and command (``python bench/figures.py --render`` writes them)."""
from __future__ import annotations

import subprocess
import sys


def test_docs_figure_tables_agree_with_the_results_file(repo_root):
    proc = subprocess.run([sys.executable, "bench/figures.py", "--check"], cwd=repo_root,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
