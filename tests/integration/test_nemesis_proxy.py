"""The fault proxy itself, with an echo server behind it: the delay is measured, a stall holds the
bytes both ways and heal releases them in order, a reset gives the client ECONNRESET, and the pid
mapping finds the process on the client end (a real child process)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from crossllm.testing.nemesis.proxy import FaultProxy, owner_pids, socket_inode


@pytest.fixture
def echo() -> Iterator[tuple[str, int]]:
    """A threaded echo server on 127.0.0.1."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.2)
    stop = threading.Event()

    def serve(conn: socket.socket) -> None:
        with conn, contextlib.suppress(OSError):  # a reset reaches this side too
            conn.settimeout(30)
            while (data := conn.recv(65536)) and not stop.is_set():
                conn.sendall(data)

    def accept() -> None:
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            threading.Thread(target=serve, args=(conn,), daemon=True).start()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield server.getsockname()
    stop.set()
    thread.join(5)
    server.close()


@pytest.fixture
def proxy(echo: tuple[str, int]) -> Iterator[FaultProxy]:
    fault_proxy = FaultProxy(echo, seed=1)
    fault_proxy.start()
    yield fault_proxy
    fault_proxy.stop()


def _client(proxy: FaultProxy) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", proxy.port), timeout=5)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _recv_exactly(sock: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = sock.recv(size - len(data))
        if not chunk:
            break
        data += chunk
    return data


def _round_trip(sock: socket.socket, payload: bytes) -> float:
    started = time.monotonic()
    sock.sendall(payload)
    assert _recv_exactly(sock, len(payload)) == payload
    return time.monotonic() - started


def test_delay_is_added_each_way_and_order_is_kept(proxy: FaultProxy) -> None:
    with _client(proxy) as sock:
        plain = min(_round_trip(sock, b"x") for _ in range(5))
        proxy.delay(50, 20)
        delayed = sorted(_round_trip(sock, b"y") for _ in range(10))
        # each chunk is held 30..70 ms each way: a round trip gains 60..140 ms
        assert delayed[0] >= 0.060 and delayed[-1] < 0.140 + 0.1, (plain, delayed)
        sent = b"".join(bytes([i]) * 100 for i in range(50))
        for i in range(50):  # 50 small chunks with jittered holds still arrive in order
            sock.sendall(sent[i * 100 : (i + 1) * 100])
        assert _recv_exactly(sock, len(sent)) == sent
        proxy.delay(0, 0)
        assert min(_round_trip(sock, b"z") for _ in range(3)) < 0.05
    with pytest.raises(ValueError, match="jitter"):
        proxy.delay(10, 20)


def test_a_stall_holds_bytes_both_ways_and_heal_releases_them_in_order(proxy: FaultProxy) -> None:
    with _client(proxy) as one, _client(proxy) as other:
        _round_trip(one, b"warm")
        _round_trip(other, b"warm")
        assert sorted(proxy.stall(None, 30)) == [c.id for c in proxy.connections(resolve=False)]
        one.sendall(b"first ")
        one.sendall(b"second")
        one.settimeout(0.5)
        with pytest.raises(TimeoutError):
            one.recv(100)  # held
        with _client(proxy) as late:  # a connection opened during the stall is stalled too
            late.sendall(b"late")
            late.settimeout(0.3)
            with pytest.raises(TimeoutError):
                late.recv(100)
            proxy.heal()
            late.settimeout(5)
            assert _recv_exactly(late, 4) == b"late"
        one.settimeout(5)
        assert _recv_exactly(one, 12) == b"first second"


def test_a_stall_ends_by_itself(proxy: FaultProxy) -> None:
    with _client(proxy) as sock:
        _round_trip(sock, b"warm")
        proxy.stall(None, 0.6)
        sock.settimeout(5)
        held = _round_trip(sock, b"held")
        assert 0.4 <= held < 3.0, held


def test_a_stall_of_one_process_leaves_the_others_alone(proxy: FaultProxy, tmp_path) -> None:
    child = _echo_child(proxy, tmp_path)
    try:
        with _client(proxy) as mine:
            conns = _wait_for(lambda: [c for c in proxy.connections() if child.pid in (c.pids or [])])
            assert len(conns) == 1
            assert proxy.stall([child.pid], 30) == [conns[0].id]
            assert _round_trip(mine, b"free") < 1.0  # this process's connection still flows
            child.stdin.write(b"go\n")  # type: ignore[union-attr]
            child.stdin.flush()  # type: ignore[union-attr]
            time.sleep(0.5)
            assert child.poll() is None  # its echo is held
            proxy.heal()
            assert child.wait(10) == 0
    finally:
        child.kill()
        child.wait()


def test_reset_gives_the_client_econnreset(proxy: FaultProxy) -> None:
    with _client(proxy) as sock:
        _round_trip(sock, b"warm")
        conn_ids = [c.id for c in proxy.connections(resolve=False)]
        assert proxy.reset(None) == conn_ids
        sock.settimeout(5)
        with pytest.raises(ConnectionResetError):
            sock.recv(100)
        with _client(proxy) as again:  # the proxy still accepts after a reset
            assert _round_trip(again, b"again") < 1.0


def test_the_pid_mapping_finds_the_client_process(proxy: FaultProxy, tmp_path) -> None:
    child = _echo_child(proxy, tmp_path)
    try:
        with _client(proxy) as mine:
            client = mine.getsockname()
            assert owner_pids(client, ("127.0.0.1", proxy.port)) == [os.getpid()]
            found = _wait_for(lambda: [c for c in proxy.connections() if child.pid in (c.pids or [])])
            assert [c.pids for c in found] == [[child.pid]]
            assert socket_inode(("127.0.0.1", 1), ("127.0.0.1", 2)) is None
    finally:
        child.kill()
        child.wait()


def _echo_child(proxy: FaultProxy, tmp_path) -> subprocess.Popen[bytes]:
    """A child process that connects through the proxy, then on "go" sends one message and exits
    0 once its echo is back."""
    script = tmp_path / "child.py"
    script.write_text(
        "import socket, sys\n"
        f"s = socket.create_connection(('127.0.0.1', {proxy.port}))\n"
        "sys.stdin.readline()\n"
        "s.sendall(b'ping')\n"
        "assert s.recv(4) == b'ping'\n"
    )
    return subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE)


def _wait_for(found, timeout_s: float = 5.0):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not (result := found()) and time.monotonic() < deadline:
        time.sleep(0.05)
    return result
