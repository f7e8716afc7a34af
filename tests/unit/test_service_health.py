"""A service's side of its health (services/health.py, services/runtime.py): the heartbeat file and
its state, a full disk recognised in any error chain or in a log line that could not be written,
and the exit code 4 it ends with. In this process, no Zenoh: `run_main` with small async bodies."""

from __future__ import annotations

import asyncio
import errno
import io
import logging
import os
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services import health, runtime


@pytest.fixture(autouse=True)
def _normal_scheduling(monkeypatch: pytest.MonkeyPatch) -> None:
    """run_main runs on this test's own thread here: it keeps the test process's policy (a
    service's SCHED_BATCH is checked in test_runtime_scheduling.py, on a thread of its own)."""
    monkeypatch.setenv("CROSSLLM_SCHED", "normal")


@pytest.fixture(autouse=True)
def fresh_state(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Each test starts as a new process would: not up, the disk not found full."""
    monkeypatch.setattr(health, "_state", health._State())
    monkeypatch.delenv(health.HEARTBEAT_ENV, raising=False)
    yield


def enospc() -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_full_disk_is_recognised_anywhere_in_an_error_chain() -> None:
    assert health.is_disk_full(enospc())
    assert health.is_disk_full(OSError(errno.EDQUOT, "Disk quota exceeded"))
    assert health.is_disk_full(sqlite3.OperationalError("database or disk is full"))
    try:
        try:
            raise enospc()
        except OSError as exc:
            raise RuntimeError("saving the checkpoint failed") from exc
    except RuntimeError as wrapped:
        assert health.is_disk_full(wrapped)
    assert health.is_disk_full(ExceptionGroup("robots", [ValueError("x"), enospc()]))
    assert not health.is_disk_full(OSError(errno.ENOENT, "No such file or directory"))
    assert not health.is_disk_full(sqlite3.OperationalError("database is locked"))
    assert not health.is_disk_full(ValueError("corrupt checkpoint"))


def test_the_heartbeat_touches_its_file_and_says_when_the_service_is_up(tmp_path: Path) -> None:
    beat = tmp_path / "robot-r1.beat"

    async def body() -> list[str]:
        task = asyncio.create_task(health.heartbeat(beat, every_s=0.01))
        seen = []
        for _ in range(200):  # bounded: 2 s at most
            await asyncio.sleep(0.01)
            if beat.exists():
                break
        seen.append(beat.read_text())
        first = beat.stat().st_mtime_ns
        health.mark_up()
        for _ in range(200):
            await asyncio.sleep(0.01)
            if beat.read_text() == "up" and beat.stat().st_mtime_ns != first:
                break
        seen.append(beat.read_text())
        task.cancel()
        return seen

    assert asyncio.run(body()) == ["starting", "up"]


class FullStream(io.StringIO):
    def write(self, text: str) -> int:
        raise enospc()


def test_a_log_line_that_cannot_be_written_for_want_of_space_ends_the_service_with_4(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logger = logging.getLogger()
    handler = logging.StreamHandler(FullStream())
    logger.addHandler(handler)
    try:
        health.watch_log_writes()

        async def main() -> int:
            for _ in range(500):  # a service at work, logging; bounded: 5 s at most
                logging.getLogger("crossllm.test").warning("round %d starts", 1)
                await asyncio.sleep(0.01)
            return runtime.EXIT_DONE

        assert runtime.run_main(main) == runtime.EXIT_DISK_FULL == 4
    finally:
        logger.removeHandler(handler)
    assert health.disk_full() == "a log write failed: [Errno 28] No space left on device"
    assert "Logging error" not in capsys.readouterr().err  # no traceback for each line lost


def test_an_error_of_a_full_disk_ends_the_service_with_4_and_others_with_1() -> None:
    async def full() -> int:
        raise sqlite3.OperationalError("database or disk is full")

    async def broken() -> int:
        raise ValueError("a bug")

    assert runtime.run_main(full) == runtime.EXIT_DISK_FULL
    assert runtime.run_main(broken) == runtime.EXIT_FAILED


def test_run_main_beats_the_file_the_launcher_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    beat = tmp_path / "world.beat"
    monkeypatch.setenv(health.HEARTBEAT_ENV, str(beat))

    async def main() -> int:
        for _ in range(200):  # bounded: 2 s
            if beat.exists():
                return runtime.EXIT_DONE
            await asyncio.sleep(0.01)
        return runtime.EXIT_FAILED

    assert runtime.run_main(main) == runtime.EXIT_DONE
    assert beat.read_text() == "starting"


def test_a_process_without_an_event_loop_beats_from_a_thread_until_stopped(tmp_path: Path) -> None:
    beat = tmp_path / "router.beat"
    stop = threading.Event()
    health.beat_in_thread(beat, stop, every_s=0.01)
    deadline = time.monotonic() + 5
    while not beat.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    health.mark_up()
    while beat.read_text() != "up" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert beat.read_text() == "up"
    stop.set()
    time.sleep(0.05)  # a beat in flight lands
    last = beat.stat().st_mtime_ns
    time.sleep(0.1)
    assert beat.stat().st_mtime_ns == last  # stopped: no more beats
    health.beat_in_thread("", stop)  # no file named: nothing to beat
