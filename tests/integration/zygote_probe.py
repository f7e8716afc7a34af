"""A service stand-in for tests/integration/test_zygote.py, forked by the zygote
(CROSSLLM_ZYGOTE_EXTRA=tests.integration.zygote_probe): `python -m tests.integration.zygote_probe
REPORT MODE` writes what it sees of itself to REPORT (JSON), a line to stdout and one to stderr,
then with MODE `exit:N` exits N, `fail-once:FILE` exits 1 unless FILE exists (creating it), and
`sleep` sleeps until signalled."""

from __future__ import annotations

import json
import os
import random
import signal
import sys
import time
from pathlib import Path


def main() -> None:
    report, mode = Path(sys.argv[1]), sys.argv[2]
    proc = Path(f"/proc/{os.getpid()}")
    doc = {
        "pid": os.getpid(), "ppid": os.getppid(), "pgid": os.getpgid(0), "sid": os.getsid(0),
        "argv": sys.argv, "cwd": os.getcwd(), "env": dict(os.environ),
        "cmdline": [p.decode() for p in (proc / "cmdline").read_bytes().split(b"\0") if p],
        "proc_environ": [p.decode() for p in (proc / "environ").read_bytes().split(b"\0") if p],
        "random": random.random(), "sigterm_default": signal.getsignal(signal.SIGTERM) == signal.SIG_DFL,
    }  # fmt: skip
    with report.open("a", encoding="utf-8") as out:
        out.write(json.dumps(doc) + "\n")
    print("probe stdout line", flush=True)
    print("probe stderr line", file=sys.stderr, flush=True)
    if mode.startswith("exit:"):
        sys.exit(int(mode.split(":", 1)[1]))
    if mode.startswith("fail-once:"):
        marker = Path(mode.split(":", 1)[1])
        if not marker.exists():
            marker.write_text("failed once", encoding="utf-8")
            sys.exit(1)
        sys.exit(0)
    for _ in range(600):  # bounded: 60 s, then exit 1 (a test that forgot it fails loudly)
        time.sleep(0.1)
    sys.exit(1)


if __name__ == "__main__":
    main()
