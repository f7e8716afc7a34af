"""`crossllm run` shows its progress (issue #10, item 5), tried as a user would: the real command
as a process, a distributed run over a real router, its stderr a pipe (CI, a log file) or a
pseudo-terminal (a person at a terminal)."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Callable
from pathlib import Path

from tests.helpers import REPO

RunIds = Callable[[str], str]
ROUNDS = 3
ROUND_LINE = re.compile(
    r"^  C4 round +(\d+)/3: r1 (?:ok|TO) +\d+  r2 (?:ok|TO) +\d+  r3 (?:ok|TO) +\d+  "
    r"\[(?:\d+ s|\d+m\d\ds) elapsed, ETA (?:\d+ s|\d+m\d\ds)\]$"
)


def _args(tmp_path: Path, router: str, run_id: str, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "crossllm", "run", "--config", "C4", "--rounds", str(ROUNDS),
        "--max-ticks", "60", "--seed", "1", "--endpoint", router, "--run-id", run_id,
        "--out", str(tmp_path / run_id), "--no-report", "--set", "llm.stub_latency_ms=600", *extra,
    ]  # fmt: skip


def test_not_on_a_terminal_one_line_per_round_and_quiet_prints_none(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    done = subprocess.run(_args(tmp_path, zenoh_router, unique_run_id("lines")), cwd=REPO,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    rounds = [int(mt.group(1)) for line in done.stderr.splitlines() if (mt := ROUND_LINE.match(line))]
    assert rounds == [1, 2, 3], done.stderr

    quiet = subprocess.run([*_args(tmp_path, zenoh_router, unique_run_id("quiet")), "--quiet"], cwd=REPO,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert quiet.returncode == 0, quiet.stderr
    assert " round " not in quiet.stderr and "rounds [" not in quiet.stderr, quiet.stderr
    assert "C4: " in quiet.stderr, "the configuration's final line stays"


def test_on_a_terminal_a_live_bar_with_the_pending_calls(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))  # rows, columns
    env = dict(os.environ)
    proc = subprocess.Popen(_args(tmp_path, zenoh_router, unique_run_id("bar")), cwd=REPO, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=follower)  # fmt: skip
    os.close(follower)
    screen = b""
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([leader], [], [], 1.0)
            if ready:
                try:
                    chunk = os.read(leader, 65536)
                except OSError:  # the process closed its end
                    break
                if not chunk:
                    break
                screen += chunk
            elif proc.poll() is not None:
                break
        code = proc.wait(timeout=60)
    finally:
        proc.kill()
        os.close(leader)
    text = screen.decode(errors="replace")
    assert code == 0, text[-3000:]
    # the bar is redrawn in place (carriage returns), not printed as lines
    assert "\r" in text
    assert "LLM calls pending" in text or "LLM call pending" in text, text[-3000:]
    assert re.search(r"boundary 1: [123] of 3 LLM call", text), text[-3000:]  # the initialisation
    assert re.search(r"boundary [23]: [123] of 3 LLM call", text), text[-3000:]  # a refinement
    final_bar = r"C4 +\d+%\|.*\| 3/3 rounds \[\d\d:\d\d, ETA \d+ s, (?:round 3/3|done)\]"
    assert re.search(final_bar, text), text[-3000:]
    assert re.search(r"round [123]/3", text), text[-3000:]
    assert not ROUND_LINE.search(text), "no plain round lines on a terminal"
