"""The run key's signatures (services/bus/signing.py): the layout and the MAC checked against
values computed here with the hmac module, forgeries, replays, the window's bounds, the key file."""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import struct
from pathlib import Path

import pytest

from services.bus.signing import (
    KEY_FILE_ENV,
    PUT,
    QUERY,
    REPLY,
    ReplayWindow,
    RunKeyError,
    Signature,
    Signer,
    Verifier,
    create_key_file,
    key_from_env,
    load_key,
)

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
NOW = 1_800_000_000.0  # seconds
KEY_EXPR = "crossllm/run-1/board/round"
PAYLOAD = b'{"round":1}'


def signer(key: bytes = KEY, sender: str = "board", now: float = NOW) -> Signer:
    return Signer(key, sender, clock=lambda: now)


def verifier(now: float = NOW) -> Verifier:
    return Verifier(KEY, clock=lambda: now)


def test_the_attachment_is_laid_out_as_documented_and_its_mac_is_hmac_sha256() -> None:
    s = signer()
    attachment = s.sign(PUT, KEY_EXPR, PAYLOAD)
    header = b"CL1" + bytes([5]) + b"board" + s.instance + struct.pack(">QQ", 1, 1_800_000_000_000)
    assert attachment[: len(header)] == header
    expected = hmac.new(
        KEY, b"P" + struct.pack(">I", len(KEY_EXPR)) + KEY_EXPR.encode() + header + PAYLOAD, hashlib.sha256
    ).digest()
    assert attachment[len(header) :] == expected
    assert len(attachment) == 3 + 1 + 5 + 16 + 16 + 32


def test_each_signature_takes_the_next_counter() -> None:
    s = signer()
    counters = [struct.unpack(">Q", s.sign(PUT, KEY_EXPR, PAYLOAD)[25:33])[0] for _ in range(3)]
    assert counters == [1, 2, 3]


def test_a_genuine_message_verifies_once_and_its_copy_is_replayed() -> None:
    attachment = signer().sign(PUT, KEY_EXPR, PAYLOAD)
    window = ReplayWindow()
    checked = verifier().check(PUT, KEY_EXPR, PAYLOAD, attachment, window)
    assert isinstance(checked, Signature) and checked.sender == "board" and checked.counter == 1
    assert verifier().check(PUT, KEY_EXPR, PAYLOAD, attachment, window) == "replayed"
    # another receiver (its own window) accepts its copy
    assert isinstance(verifier().check(PUT, KEY_EXPR, PAYLOAD, attachment, ReplayWindow()), Signature)


def test_a_resent_message_is_a_new_publication() -> None:
    s, window = signer(), ReplayWindow()
    for _ in range(3):  # the robot's outbox, the world's repeated RoundEnd: same bytes, new counter
        assert isinstance(
            verifier().check(PUT, KEY_EXPR, PAYLOAD, s.sign(PUT, KEY_EXPR, PAYLOAD), window), Signature
        )


def test_unsigned_forged_and_tampered_messages_are_refused() -> None:
    v, window = verifier(), ReplayWindow()
    assert v.check(PUT, KEY_EXPR, PAYLOAD, None, window) == "unsigned"
    assert v.check(PUT, KEY_EXPR, PAYLOAD, b"", window) == "unsigned"
    assert v.check(PUT, KEY_EXPR, PAYLOAD, b"garbage", window) == "forged"
    wrong = signer(OTHER).sign(PUT, KEY_EXPR, PAYLOAD)
    assert v.check(PUT, KEY_EXPR, PAYLOAD, wrong, window) == "forged"
    good = signer().sign(PUT, KEY_EXPR, PAYLOAD)
    assert v.check(PUT, KEY_EXPR, b'{"round":2}', good, window) == "forged"  # another payload
    assert v.check(PUT, "crossllm/run-2/board/round", PAYLOAD, good, window) == "forged"  # another key
    assert v.check(REPLY, KEY_EXPR, PAYLOAD, good, window) == "forged"  # a put is no reply
    renamed = good[:4] + b"world" + good[9:]  # the sender is signed too
    assert v.check(PUT, KEY_EXPR, PAYLOAD, renamed, window) == "forged"
    assert v.check(PUT, KEY_EXPR, PAYLOAD, good[:-1], window) == "forged"  # truncated
    assert isinstance(v.check(PUT, KEY_EXPR, PAYLOAD, good, window), Signature)  # none of them consumed it


def test_a_signature_outside_the_time_window_is_replayed() -> None:
    old = signer(now=NOW - 31).sign(QUERY, KEY_EXPR, PAYLOAD)
    early = signer(now=NOW + 31).sign(QUERY, KEY_EXPR, PAYLOAD)
    recent = signer(now=NOW - 29).sign(QUERY, KEY_EXPR, PAYLOAD)
    window = ReplayWindow()
    assert verifier().check(QUERY, KEY_EXPR, PAYLOAD, old, window) == "replayed"
    assert verifier().check(QUERY, KEY_EXPR, PAYLOAD, early, window) == "replayed"
    assert isinstance(verifier().check(QUERY, KEY_EXPR, PAYLOAD, recent, window), Signature)


def test_the_replay_window_is_bounded_per_instance_and_in_instances() -> None:
    window = ReplayWindow(counters=4, instances=2)
    a, b, c = b"a" * 16, b"b" * 16, b"c" * 16
    assert [window.admit(a, n) for n in (1, 3, 2, 3)] == [True, True, True, False]
    assert window.admit(a, 10)  # newest 10: counters 6 and lower are too old now
    assert not window.admit(a, 6) and window.admit(a, 7) and not window.admit(a, 7)
    for n in range(11, 200):  # pruning keeps the remembered set small
        assert window.admit(a, n)
    assert len(window._seen[a][1]) <= 8
    assert window.admit(b, 1) and window.admit(c, 1)  # a third instance: `a`, least recent, is forgotten
    assert set(window._seen) == {b, c}


def test_the_signer_never_shows_the_key() -> None:
    assert KEY.hex() not in repr(signer()) and repr(verifier()) == "Verifier()"
    with pytest.raises(RunKeyError, match="32 bytes, not 3"):
        Signer(b"abc", "x")


def test_the_key_file_is_created_0600_and_replaced_by_a_fresh_one(tmp_path: Path) -> None:
    path = tmp_path / "run.key"
    old_umask = os.umask(0)  # even with a permissive umask
    try:
        create_key_file(path)
    finally:
        os.umask(old_umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    first = load_key(path)
    assert len(first) == 32
    create_key_file(path)
    assert load_key(path) != first
    assert key_from_env({KEY_FILE_ENV: str(path)}) == load_key(path)
    assert key_from_env({}) is None


def test_a_bad_key_file_says_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(RunKeyError, match="cannot read the run key"):
        load_key(tmp_path / "missing")
    short = tmp_path / "short"
    short.write_bytes(b"x" * 5)
    short.chmod(0o600)
    with pytest.raises(RunKeyError, match="holds 5 bytes, not 32"):
        load_key(short)
    shared = tmp_path / "shared"
    shared.write_bytes(KEY)
    shared.chmod(0o644)
    with pytest.raises(RunKeyError, match=r"readable by others \(mode 644\)"):
        load_key(shared)


def test_crossllm_stop_finds_the_runs_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from crossllm.launch.stop import stop_key

    monkeypatch.chdir(tmp_path)
    assert stop_key("r-1", env={}) is None  # no run directory at all: an unkeyed run
    nested = tmp_path / "runs" / "paper" / "C4"  # a run directory that is not runs/<run-id>/
    nested.mkdir(parents=True)
    (nested / "run.json").write_text('{"run_id": "r-1"}')
    assert stop_key("r-1", env={}) is None  # its run.json, but no key yet
    create_key_file(nested / "run.key")
    other = tmp_path / "runs" / "r-2"
    other.mkdir()
    (other / "run.json").write_text('{"run_id": "r-2"}')
    create_key_file(other / "run.key")
    assert stop_key("r-1", env={}) == load_key(nested / "run.key")
    assert stop_key("r-2", env={}) == load_key(other / "run.key")
    assert stop_key("r-1", run_dir=other, env={}) == load_key(other / "run.key")  # --run-dir first
    assert stop_key("r-1", env={KEY_FILE_ENV: str(other / "run.key")}) == load_key(other / "run.key")
    with pytest.raises(RunKeyError, match="cannot read the run key"):
        stop_key("r-1", run_dir=tmp_path, env={})
