"""Fixtures shared by every test, and the `unit` / `contract` / `integration` markers by folder.

`pytest -m "not slow"` is the quick loop (`make test-fast`); `pytest -m unit` (or contract,
integration) runs one kind. Plain helpers (REPO, run_cli, loopback_port, the router) are in
tests/helpers.py.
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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        try:
            kind = item.path.resolve().relative_to(TESTS).parts[0]
        except ValueError:
            continue
        if kind in KINDS:
            item.add_marker(getattr(pytest.mark, kind))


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
