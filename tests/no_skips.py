"""`CROSSLLM_NO_SKIPS=1` (set by `.ci/run`): any skipped test fails the session.

A missing optional dependency of a test (the local LLM, chromium, podman, the deploy tools) skips
that test on a developer's machine, with its reason; in CI the same skip is a failure, so nothing
is left untested silently. tests/conftest.py imports the hook; `pytest -p tests.no_skips` loads it
elsewhere.
"""

from __future__ import annotations

import os

import pytest

NO_SKIPS = "CROSSLLM_NO_SKIPS"
"""Set to 1 (`.ci/run` does): a skipped test, or a test module skipped at import (a missing optional
dependency: the local LLM, chromium, podman, the deploy tools), fails the session instead."""


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if os.environ.get(NO_SKIPS) != "1":
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter is not None else []
    if skipped:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
        lines = []
        for report in skipped:
            reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
            lines.append(f"  {report.nodeid}: {reason}")
        message = f"{NO_SKIPS}=1: {len(skipped)} test(s) skipped, which fails the run:\n" + "\n".join(lines)
        if reporter is not None:
            reporter.ensure_newline()
            reporter.write_line(message, red=True)
