"""`python -m bench.boundaries` for real: short distributed runs, this tree alternated with a
`--before` tree (here the same checkout), one table row per (N, tree) with finite medians."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from tests.helpers import REPO

pytestmark = pytest.mark.timeout(600)


def test_the_quick_boundary_bench_prints_a_row_per_tree() -> None:
    argv = [sys.executable, "-m", "bench.boundaries", "--quick", "--robots", "3", "--reps", "1",
            "--before", str(REPO)]  # fmt: skip
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=540, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = re.findall(
        r"^\s+3 (before|after)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+15$", done.stdout, re.M
    )
    assert [r[0] for r in rows] == ["before", "after"], done.stdout
    for _, bounds, boundary, commit, policies in rows:
        assert int(bounds) == 10  # K = 10: nine boundaries and the last commit
        assert float(boundary) > 0 and float(commit) > 0 and float(policies) > 0
