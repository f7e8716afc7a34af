"""The CROSSLLM_NO_SKIPS=1 hook (tests/no_skips.py) in a pytest of its own: a skip fails it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import REPO

SUITE = """
import pytest

def test_ok():
    pass

def test_needs_chromium():
    pytest.skip("chromium is not installed")
"""


MODULE_SKIP = """
import pytest

playwright = pytest.importorskip("crossllm_no_such_module", reason="no such module here")

def test_never_collected():
    pass
"""


def _pytest(tmp_path: Path, flag: str | None) -> subprocess.CompletedProcess[str]:
    (tmp_path / "test_suite.py").write_text(SUITE)
    (tmp_path / "test_module_skip.py").write_text(MODULE_SKIP)
    env = {k: v for k, v in os.environ.items() if k != "CROSSLLM_NO_SKIPS"}
    if flag is not None:
        env["CROSSLLM_NO_SKIPS"] = flag
    args = [sys.executable, "-m", "pytest", "-q", "-p", "tests.no_skips", "-c", os.devnull,
            "--rootdir", str(tmp_path), "-p", "no:cacheprovider", str(tmp_path)]  # fmt: skip
    return subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)


def test_a_skip_fails_the_session_under_the_flag(tmp_path: Path) -> None:
    done = _pytest(tmp_path, "1")
    assert done.returncode == 1, done.stdout + done.stderr
    assert "CROSSLLM_NO_SKIPS=1: 2 test(s) skipped, which fails the run" in done.stdout
    assert "test_suite.py::test_needs_chromium: Skipped: chromium is not installed" in done.stdout
    assert "test_module_skip.py: Skipped: no such module here" in done.stdout, "a module skipped at import"


@pytest.mark.parametrize("flag", [None, "0"])
def test_without_the_flag_a_skip_is_a_skip(tmp_path: Path, flag: str | None) -> None:
    done = _pytest(tmp_path, flag)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "1 passed, 2 skipped" in done.stdout
