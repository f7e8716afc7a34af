"""The forkserver ("zygote"): imports the service modules once and forks each service from them.

A fresh interpreter per service imports the same code again (numpy, pydantic's contract models,
zenoh, the services: ~0.9 CPU-s each, seven of them on two cores), and each holds its own copy of
it (~150 MB RSS a robot). The launcher (crossllm/launch/forkserver.py) starts this process first;
it imports every service module, opens NO Zenoh session (a process forked after a session opened
hangs), freezes the garbage collector's view of what it imported (`gc.freeze`: refcount and GC
writes would otherwise un-share those pages in every child) and then serves fork requests on a
Unix SEQPACKET socket it inherited (`--fd`):

    request  {"op": "spawn", "id", "argv": [python, "-m", module, *args], "env", "cwd"} + the log fd
    first    {"ready": pid, "forks": [module, ...], "at": epoch seconds (its imports done)}
    replies  {"id", "pid"} | {"id", "error"}        events  {"exited": pid, "code": returncode}

A forked child is what `python -m module args` with that environment would be: its own session and
process group (one signal reaches it and what it starts), stdout and stderr into the log fd, the
environment replaced (os.environ and libc's), SIGKILLed when the zygote dies (PR_SET_PDEATHSIG, as
the zygote is when the launcher dies: no orphan on any exit path), signal handlers, random state
and logging reset, and /proc/<pid>/cmdline and /proc/<pid>/environ rewritten to its own command
line and environment (the nemesis, `ps` and the tests find a run's services there). The zygote is
the children's parent: it reaps them and reports each exit code (the returncode convention of
subprocess: -N for signal N). It exits when the launcher closes the socket (or dies), SIGKILLing
any child left.

    python -m services.zygote --fd N     (the launcher's; `crossllm serve` never uses it)
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import gc
import importlib
import json
import os
import random
import select
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, NoReturn

PRELOAD = (  # what `python -m` of each forked role runs, and the modules that bring its imports in
    "services.world.service",
    "services.robot.process",
    "services.board",
    "services.metrics",
    "services.llm_stub.server",
)
OPTIONAL_PRELOAD = ("uvloop",)  # the services' event loop (services/runtime.py loop_factory), if installed
FORKED = ("services.world", "services.robot", "services.board", "services.metrics", "services.llm_stub")
"""The `python -m` modules the zygote forks (any other command is spawned afresh by the launcher)."""
EXTRA_ENV = "CROSSLLM_ZYGOTE_EXTRA"
"""More modules to preload and fork, comma-separated (tests fork a probe of their own this way)."""
MAX_MESSAGE = 1 << 20
_PR_SET_PDEATHSIG = 1


class _Libc:
    """prctl, clearenv and setenv, looked up once (the child between fork and its module)."""

    def __init__(self) -> None:
        lib = ctypes.CDLL(None, use_errno=True)
        self.prctl = lib.prctl
        self.clearenv = lib.clearenv
        self.setenv = lib.setenv
        self.setenv.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_int]


def _proc_areas() -> tuple[int, int, int, int]:
    """(arg_start, arg_end, env_start, env_end) of this process: /proc/self/stat fields 48-51."""
    fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
    arg_start, arg_end, env_start, env_end = (int(x) for x in fields[45:49])
    return arg_start, arg_end, env_start, env_end


def _write_area(start: int, end: int, parts: list[bytes]) -> None:
    """NUL-separated `parts` into [start, end) of our own memory, cut to fit, the rest zeroed."""
    size = end - start
    if size <= 0:
        return
    data = b"".join(p + b"\0" for p in parts)[: size - 1]
    data = data + b"\0" * (size - len(data))
    ctypes.memmove(start, data, size)


def retitle(argv: list[str], env: dict[str, str]) -> None:
    """Make /proc/self/cmdline and /proc/self/environ show this child's command and environment.

    Both are read by the kernel from the memory the zygote was started with; the zygote reserved
    room in both (crossllm/prestart.py's TITLE_ROOM and ENV_ROOM). libc's environment must no
    longer point there: the caller
    replaced it first (`_set_environment`). The run's id and a robot's slot go first, so that a
    cut one still names them."""
    try:
        arg_start, arg_end, env_start, env_end = _proc_areas()
    except (OSError, ValueError, IndexError):
        return
    _write_area(arg_start, arg_end, [a.encode() for a in argv])
    first = ("CROSSLLM_RUN_ID", "ROBOT_SLOT", "ROBOT_SLOTS")
    ordered = [k for k in first if k in env] + [k for k in env if k not in first]
    _write_area(env_start, env_end, [f"{k}={env[k]}".encode() for k in ordered])


def _set_environment(env: dict[str, str], libc: _Libc | None) -> None:
    """os.environ and libc's environment become `env` (a library's getenv sees the child's)."""
    os.environ.clear()  # unsetenv of every key: libc drops its pointers into the start-up block
    if libc is not None:
        libc.clearenv()
    os.environ.update(env)  # setenv: copies on the heap


def _exit_code(status: int) -> int:
    return os.waitstatus_to_exitcode(status)


class Zygote:
    """The serving loop; `serve()` returns only in a forked child, with the request it runs."""

    def __init__(self, sock: socket.socket, forks: list[str]) -> None:
        self.sock = sock
        self.forks = forks
        self.children: set[int] = set()
        self.pid = os.getpid()
        try:
            self.libc: _Libc | None = _Libc()
        except (OSError, AttributeError):
            self.libc = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)

    def _send(self, doc: dict[str, Any]) -> None:
        with contextlib.suppress(OSError):  # the launcher is gone: the loop sees EOF next
            self.sock.send(json.dumps(doc).encode())

    def _reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            self.children.discard(pid)
            self._send({"exited": pid, "code": _exit_code(status)})

    def serve(self) -> dict[str, Any] | None:
        """Fork on request until the launcher closes the socket (then None: the zygote exits)."""
        signal.signal(signal.SIGCHLD, lambda *_: None)
        signal.set_wakeup_fd(self._wake_w)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the launcher ends it by closing the socket
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is the launcher's to handle
        self._send({"ready": self.pid, "forks": self.forks, "at": time.time()})
        while True:
            readable, _, _ = select.select([self.sock.fileno(), self._wake_r], [], [], 5.0)
            if self._wake_r in readable:
                while True:
                    try:
                        if not os.read(self._wake_r, 512):
                            break
                    except BlockingIOError:
                        break
            self._reap()
            if self.sock.fileno() not in readable:
                continue
            try:
                data, fds, _, _ = socket.recv_fds(self.sock, MAX_MESSAGE, 4)
            except OSError:
                data, fds = b"", []
            if not data:  # the launcher closed its end (or died): no child outlives it
                self._kill_all()
                return None
            try:
                request = json.loads(data)
                if request.get("op") != "spawn":
                    raise ValueError(f"unknown request {request.get('op')!r}")
            except (ValueError, AttributeError) as exc:
                for fd in fds:
                    os.close(fd)
                self._send({"id": None, "error": f"bad request: {exc}"})
                continue
            child = self._fork(request, fds)
            if child is not None:
                return child

    def _fork(self, request: dict[str, Any], fds: list[int]) -> dict[str, Any] | None:
        if threading.active_count() != 1:  # a fork copies only this thread: locks others held stay held
            self._send({"id": request.get("id"), "error": "the zygote runs threads; not forking"})
            for fd in fds:
                os.close(fd)
            return None
        sys.stdout.flush()
        sys.stderr.flush()
        try:
            pid = os.fork()
        except OSError as exc:
            for fd in fds:
                os.close(fd)
            self._send({"id": request.get("id"), "error": f"fork failed: {exc}"})
            return None
        if pid == 0:
            self._become_child(request, fds)
            return request
        for fd in fds:
            os.close(fd)
        self.children.add(pid)
        self._send({"id": request.get("id"), "pid": pid})
        return None

    def _become_child(self, request: dict[str, Any], fds: list[int]) -> None:
        """Between fork and the module: what a fresh `python -m` would have."""
        os.setsid()  # its own session and group: the stop ladder signals the group
        if self.libc is not None:
            self.libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
        if os.getppid() != self.pid:  # the zygote died between fork and prctl
            os._exit(128 + int(signal.SIGKILL))
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGCHLD, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        self.sock.close()
        os.close(self._wake_r)
        os.close(self._wake_w)
        null = os.open(os.devnull, os.O_RDWR)
        log = fds[0] if fds else null
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        for fd in {null, *fds}:
            if fd > 2:
                os.close(fd)
        os.chdir(request.get("cwd") or "/")
        env = {str(k): str(v) for k, v in dict(request.get("env") or {}).items()}
        _set_environment(env, self.libc)
        retitle([str(a) for a in request["argv"]], env)
        random.seed()  # a fork shares the parent's random state
        numpy = sys.modules.get("numpy")
        if numpy is not None:
            numpy.random.seed()

    def _kill_all(self) -> None:
        for pid in list(self.children):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)


def run_child(request: dict[str, Any]) -> NoReturn:
    """Run the child's module as `python -m` would (`__main__`, sys.argv, its exit code), then exit
    as the interpreter does (non-daemon threads joined, atexit handlers, stdio flushed) but
    without tearing the interpreter down: that frees every object the zygote imported, and each
    free writes to a page shared with the zygote, copying all of them (measured: a forked world
    took 5 s from its last log line to its exit on a loaded machine, a spawned one 1 s)."""
    import logging
    import runpy
    import traceback

    argv = [str(a) for a in request["argv"]]
    module = argv[2]
    root = logging.getLogger()
    for handler in list(root.handlers):  # the zygote configures none; a child starts with none
        root.removeHandler(handler)
    sys.argv = [module, *argv[3:]]
    torch = sys.modules.get("torch")  # only when a preloaded module brought it in (not imported here)
    if torch is not None:
        torch.set_num_threads(1)  # one thread, as every service (shared/learning/ sets it on import)
    interrupted = False
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as exc:
        code = _exit_status(exc.code)
    except KeyboardInterrupt:
        traceback.print_exc()
        code, interrupted = 130, True
    except BaseException:
        traceback.print_exc()
        code = 1
    shutdown = getattr(threading, "_shutdown", None)  # what Py_Finalize does first: join the threads
    with contextlib.suppress(Exception):
        if shutdown is not None:
            shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    if interrupted:  # as CPython ends on an uncaught KeyboardInterrupt: killed by SIGINT
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    os._exit(code)


def _exit_status(code: object) -> int:
    """SystemExit's code as the interpreter turns it into an exit status."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def preload() -> list[str]:
    """Import every forked role's code (no session is opened by any import); returns the modules
    it forks."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # no BLAS thread pool in a forking process
    extra = [m.strip() for m in os.environ.get(EXTRA_ENV, "").split(",") if m.strip()]
    for name in (*PRELOAD, *extra):
        importlib.import_module(name)
    for name in OPTIONAL_PRELOAD:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)
    gc.collect()
    gc.freeze()  # the imported objects move to a permanent generation: no GC writes to their pages
    return sorted({*FORKED, *extra})


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if "--fd" not in args or args.index("--fd") + 1 >= len(args):
        print("usage: python -m services.zygote --fd N [--title-room PAD] (the launcher's)", file=sys.stderr)
        sys.exit(2)
    sock = socket.socket(fileno=int(args[args.index("--fd") + 1]))
    child = Zygote(sock, preload()).serve()
    if child is None:  # the launcher closed the socket: exit without tearing down what it imported
        for stream in (sys.stdout, sys.stderr):  # (~0.1 s of frees the launcher's shutdown waited on)
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(0)
    run_child(child)


if __name__ == "__main__":
    main()
