"""Every service runs under SCHED_BATCH by default (services.runtime.scheduling_policy)."""

from __future__ import annotations

import os
import threading

import pytest

from services import runtime


def test_batch_is_the_default_and_normal_leaves_the_policy_alone() -> None:
    assert runtime.scheduling_policy({}) == os.SCHED_BATCH
    assert runtime.scheduling_policy({"CROSSLLM_SCHED": " "}) == os.SCHED_BATCH  # blank: the default
    assert runtime.scheduling_policy({"CROSSLLM_SCHED": "batch"}) == os.SCHED_BATCH
    assert runtime.scheduling_policy({"CROSSLLM_SCHED": "normal"}) is None


def test_another_policy_is_a_usage_error_naming_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match=r"^CROSSLLM_SCHED='fifo': expected 'batch' or 'normal'$"):
        runtime.scheduling_policy({"CROSSLLM_SCHED": "fifo"})
    monkeypatch.setenv("CROSSLLM_SCHED", "fifo")

    async def never() -> int:
        raise AssertionError("a service must not start under an unknown policy")

    assert runtime.run_main(never) == 2


def _policy_seen_by_a_service(monkeypatch: pytest.MonkeyPatch, value: str | None) -> tuple[int, int]:
    """run_main on a thread of its own (the policy is per thread: the test's stays as it is):
    the policy its main saw, and that of a thread the service started."""
    if value is None:
        monkeypatch.delenv("CROSSLLM_SCHED", raising=False)
    else:
        monkeypatch.setenv("CROSSLLM_SCHED", value)
    seen: list[int] = []

    async def main() -> int:
        seen.append(os.sched_getscheduler(0))
        started = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
        started.start()
        started.join(10)
        return 0

    codes: list[int] = []
    service = threading.Thread(target=lambda: codes.append(runtime.run_main(main)))
    service.start()
    service.join(30)
    assert codes == [0] and len(seen) == 2
    return seen[0], seen[1]


def test_a_service_and_the_threads_it_starts_run_under_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    before = os.sched_getscheduler(0)  # the test's own thread
    assert _policy_seen_by_a_service(monkeypatch, None) == (os.SCHED_BATCH, os.SCHED_BATCH)
    assert os.sched_getscheduler(0) == before  # untouched


def test_normal_keeps_the_policy_the_service_was_started_with(monkeypatch: pytest.MonkeyPatch) -> None:
    inherited = os.sched_getscheduler(0)  # a thread starts with its creator's policy
    assert _policy_seen_by_a_service(monkeypatch, "normal") == (inherited, inherited)
