"""The services' event loop: uvloop by default, the standard library's on request."""

from __future__ import annotations

import asyncio

import pytest

from services import runtime


@pytest.fixture(autouse=True)
def _normal_scheduling(monkeypatch: pytest.MonkeyPatch) -> None:
    """run_main runs on this test's own thread here: it keeps the test process's policy (a
    service's SCHED_BATCH is checked in test_runtime_scheduling.py, on a thread of its own)."""
    monkeypatch.setenv("CROSSLLM_SCHED", "normal")


def test_services_run_on_uvloop_by_default() -> None:
    import uvloop

    factory = runtime.loop_factory({})
    assert factory is uvloop.new_event_loop
    loop = factory()
    try:
        assert isinstance(loop, uvloop.Loop)
    finally:
        loop.close()


def test_crossllm_loop_asyncio_gives_the_standard_librarys_loop() -> None:
    assert runtime.loop_factory({"CROSSLLM_LOOP": "asyncio"}) is None
    assert runtime.loop_factory({"CROSSLLM_LOOP": " "}) is not None  # blank: the default


def test_another_loop_name_is_a_usage_error_naming_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match=r"^CROSSLLM_LOOP='tokio': expected 'uvloop' or 'asyncio'$"):
        runtime.loop_factory({"CROSSLLM_LOOP": "tokio"})
    monkeypatch.setenv("CROSSLLM_LOOP", "tokio")

    async def never() -> int:
        raise AssertionError("a service must not start on an unknown loop")

    assert runtime.run_main(never) == 2


def test_a_service_main_runs_on_the_chosen_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[str] = []

    async def main() -> int:
        seen.append(type(asyncio.get_running_loop()).__module__.split(".")[0])
        return 0

    monkeypatch.setenv("CROSSLLM_LOOP", "uvloop")
    assert runtime.run_main(main) == 0
    monkeypatch.setenv("CROSSLLM_LOOP", "asyncio")
    assert runtime.run_main(main) == 0
    assert seen == ["uvloop", "asyncio"]
