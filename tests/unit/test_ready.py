"""Ready files (services/ready.py): a server that bound port 0 reports where it listens; the starter's
wait is bounded and says what it waited for."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import pytest

from services.ready import NotReady, wait_ready_file, write_ready_file


def test_the_file_holds_the_info_and_the_pid(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "ready.json"
    write_ready_file(path, url="http://127.0.0.1:41234/v1")
    assert json.loads(path.read_text()) == {"pid": os.getpid(), "url": "http://127.0.0.1:41234/v1"}
    assert [p.name for p in path.parent.iterdir()] == ["ready.json"]  # no temporary file left


def test_no_path_writes_nothing(tmp_path: Path) -> None:
    write_ready_file(None, url="x")
    write_ready_file("", url="x")
    assert list(tmp_path.iterdir()) == []


def test_the_wait_returns_once_the_file_appears(tmp_path: Path) -> None:
    path = tmp_path / "ready.json"
    writer = threading.Timer(0.3, lambda: write_ready_file(path, endpoints=["tcp/127.0.0.1:40001"]))
    writer.start()
    try:
        info = wait_ready_file(path, "the router", timeout_s=30)
    finally:
        writer.cancel()
    assert info["endpoints"] == ["tcp/127.0.0.1:40001"]


def test_a_server_that_exits_first_is_named(tmp_path: Path) -> None:
    with pytest.raises(NotReady, match=r"^the stub LLM exited before it reported where it listens"):
        wait_ready_file(tmp_path / "ready.json", "the stub LLM", timeout_s=30, running=lambda: False)


def test_the_wait_is_bounded(tmp_path: Path) -> None:
    started = time.monotonic()
    with pytest.raises(NotReady, match=r"the view did not report where it listens within 0.2 s"):
        wait_ready_file(tmp_path / "ready.json", "the view", timeout_s=0.2)
    assert time.monotonic() - started >= 0.2


@pytest.mark.parametrize(
    ("text", "why"), [("[1, 2]", "holds list, not an object"), ("{not json", "unreadable")]
)
def test_a_bad_file_is_an_error_not_a_hang(tmp_path: Path, text: str, why: str) -> None:
    path = tmp_path / "ready.json"
    path.write_text(text)
    with pytest.raises(NotReady, match=why):
        wait_ready_file(path, "the router", timeout_s=30)


def test_a_file_left_by_another_process_is_not_the_childs_report(tmp_path: Path) -> None:
    """A server before it (same path) wrote pid 1's report: the wait for pid 4242 goes on until the
    file holds 4242's, and a wait that runs out says whose report it found instead."""
    path = tmp_path / "ready.json"
    path.write_text(json.dumps({"pid": 1, "url": "http://127.0.0.1:1111/v1"}))
    with pytest.raises(
        NotReady, match=r"within 0.2 s \(ready file .*; it holds the report of pid 1, not of pid 4242\)$"
    ):
        wait_ready_file(path, "the stub LLM", timeout_s=0.2, pid=4242)

    fresh = {"pid": 4242, "url": "http://127.0.0.1:2222/v1"}
    writer = threading.Timer(0.3, lambda: path.write_text(json.dumps(fresh)))
    writer.start()
    try:
        info = wait_ready_file(path, "the stub LLM", timeout_s=30, pid=4242)
    finally:
        writer.cancel()
    assert info == fresh
    assert wait_ready_file(path, "the stub LLM", timeout_s=30) == fresh  # no pid: any report
