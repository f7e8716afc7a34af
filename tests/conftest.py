"""Fixtures shared by every test, and the kind of a test by its folder.

- tests/unit/: no process, no socket; each test bounded at UNIT_TIMEOUT_S (setup included).
- tests/contract/: the wire and source contracts, checked in this process.
- tests/integration/: real processes, real Zenoh, real HTTP (and the few in-process runs too long
  for the unit bound); every one is `slow`.

The folder adds the `unit` / `contract` / `integration` marker and, for integration, `slow`: no
test marks itself slow (one that does is refused at collection). `pytest -m "not slow"` is the
quick loop (`make test-fast`); `pytest -m unit` (or contract, integration) runs one kind. A test
file outside the three folders is refused. Plain helpers (REPO, run_cli, loopback_port, the
router) are in tests/helpers.py.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from contracts import keys
from tests import helpers
from tests.no_skips import pytest_sessionfinish  # noqa: F401  (the CROSSLLM_NO_SKIPS=1 hook)

TESTS = Path(__file__).resolve().parent
KINDS = ("unit", "contract", "integration")
SLOW_KINDS = {"integration"}
UNIT_TIMEOUT_S = 30.0
TIMEOUTS = {"unit": UNIT_TIMEOUT_S}  # the others keep pyproject's default (timeout = 900)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        try:
            parts = item.path.resolve().relative_to(TESTS).parts
        except ValueError:
            continue  # a test outside tests/ (pytest run on another path): no kind
        kind = parts[0]
        if kind not in KINDS:
            raise pytest.UsageError(
                f"{item.nodeid}: a test lives in tests/{'|'.join(KINDS)}/, which says its kind"
            )
        if item.get_closest_marker("slow") is not None:
            raise pytest.UsageError(
                f"{item.nodeid}: marks itself slow; the folder decides (every test in "
                f"tests/{'|'.join(sorted(SLOW_KINDS))}/ is slow, no other is)"
            )
        item.add_marker(getattr(pytest.mark, kind))
        if kind in SLOW_KINDS:
            item.add_marker(pytest.mark.slow)
        if kind in TIMEOUTS and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(TIMEOUTS[kind]))


@pytest.fixture
def zenoh_router() -> Iterator[str]:
    """A Zenoh router process of this test's own (no test sees another's traffic or failures), on
    the loopback port it bound itself; yields its endpoint."""
    with helpers.zenoh_router() as endpoint:
        yield endpoint


_run_ids = itertools.count(1)


@pytest.fixture
def unique_run_id() -> Callable[[str], str]:
    """`unique_run_id("killed")` -> `killed-<pid>-<n>`: a run id no other test or pytest session on
    this machine uses, so that finding a run's processes by CROSSLLM_RUN_ID finds only ours."""

    def make(base: str) -> str:
        return keys.check_chunk(f"{base}-{os.getpid()}-{next(_run_ids)}", "run id")

    return make
