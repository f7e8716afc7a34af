"""Secrets stay secret (issue #9, item 5): an API key comes from the environment or a file, never
from argv or the configuration, and never appears in any output of a run.

A canary key (`sk-canary-<random>`) is really sent to an HTTP stub that requires it, in-process
(`crossllm run --in-process`, a subprocess: its stdout and stderr are scanned too) and distributed
(real robot processes, their logs, checkpoints, LLM journals and the metrics store), with the key
set via an environment variable and via a file. Then every byte under the run directory is
scanned for the key, raw and base64-, URL- and hex-encoded (inside zip archives too). Rejected
keys (401, with the stub echoing the presented key in full) and an unreachable endpoint are
scanned the same way.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import gzip
import io
import json
import logging
import os
import secrets
import subprocess
import sys
import urllib.parse
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import click
import pytest

from crossllm.launch import launch_distributed
from services.llm_stub import StubServerSettings, background_server
from services.llm_writers import roster_writer
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from tests.helpers import REPO, loopback_port, pids_with_env

KEY_VAR = "CROSSLLM_CANARY_API_KEY"
RunIds = Callable[[str], str]


def canary() -> str:
    return f"sk-canary-{secrets.token_urlsafe(18)}"


# -- the scanner -----------------------------------------------------------------------------------
def encodings(secret: str) -> dict[str, bytes]:
    """The forms a leaked key could take: raw, URL-encoded, hex, and base64 (standard and URL-safe)
    at each of the three alignments it could have inside a longer encoded string."""
    raw = secret.encode()
    forms = {
        "raw": raw,
        "urlencoded": urllib.parse.quote(secret, safe="").encode(),
        "urlencoded+": urllib.parse.quote_plus(secret).encode(),
        "hex": binascii.hexlify(raw),
    }
    for pad in range(3):
        for name, encode in (("base64", base64.b64encode), ("base64url", base64.urlsafe_b64encode)):
            encoded = encode(b"\0" * pad + raw)
            # drop the leading group mixed with the padding and the trailing group mixed with what follows
            start = 4 if pad else 0
            forms[f"{name}@{pad}"] = encoded[start:-4]
    return forms


def leaks(data: bytes, secret: str) -> list[str]:
    found = [name for name, form in encodings(secret).items() if form and form in data]
    lowered = data.lower()
    if secret.lower().encode() in lowered and "raw" not in found:
        found.append("raw (case-folded)")
    return found


def scan_bytes(data: bytes, secret: str, where: str) -> list[str]:
    hits = [f"{where}: {form}" for form in leaks(data, secret)]
    if data[:2] == b"PK":
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as archive:
                for member in archive.namelist():
                    hits += scan_bytes(archive.read(member), secret, f"{where}!{member}")
        except zipfile.BadZipFile:
            pass
    if data[:2] == b"\x1f\x8b":
        with contextlib.suppress(OSError, EOFError):
            hits += scan_bytes(gzip.decompress(data), secret, f"{where} (gunzipped)")
    return hits


def scan_tree(root: Path, secret: str) -> list[str]:
    """Every file under `root` (logs, checkpoints, journals, sqlite, exports, report)."""
    hits: list[str] = []
    files = [p for p in root.rglob("*") if p.is_file()]
    assert files, f"nothing to scan under {root}"
    for path in files:
        hits += scan_bytes(path.read_bytes(), secret, str(path.relative_to(root)))
    return hits


def test_the_scanner_finds_every_form_it_looks_for(tmp_path: Path) -> None:
    """A scanner that finds nothing proves nothing: plant each form and see it caught."""
    secret = canary()
    for name, form in encodings(secret).items():
        (tmp_path / f"{name}.txt").write_bytes(b"prefix " + form + b" suffix")
    for pad in range(3):  # base64 of a longer text holding the key at every alignment
        text = b"x" * pad + b"Authorization: Bearer " + secret.encode() + b"\n"
        (tmp_path / f"b64-{pad}.txt").write_bytes(base64.b64encode(text))
    with zipfile.ZipFile(tmp_path / "archive.zip", "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("inner.json", json.dumps({"key": secret}))
    (tmp_path / "log.gz").write_bytes(gzip.compress(secret.encode()))
    hits = scan_tree(tmp_path, secret)
    for name in (*encodings(secret), "b64-0", "b64-1", "b64-2", "archive.zip!inner.json", "log.gz"):
        assert any(hit.startswith(name) for hit in hits), name
    assert scan_tree(tmp_path, canary()) == []


# -- fixtures --------------------------------------------------------------------------------------
@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("STUB_"):
            monkeypatch.delenv(name)
    monkeypatch.delenv(KEY_VAR, raising=False)


@pytest.fixture
def stub() -> Iterator[Callable[[str | None], str]]:
    """Start HTTP stubs that require a bearer key; yields a starter returning the base URL."""
    stack: list[Any] = []

    def start(required: str | None) -> str:
        server = background_server(StubServerSettings(port=0, seed=0, api_key=required))
        stack.append(server)
        return server.__enter__()

    yield start
    for server in reversed(stack):
        server.__exit__(None, None, None)


def key_source(how: str, key: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """Put the key in the environment or in a file outside the run directory; the endpoint fields."""
    if how == "env":
        monkeypatch.setenv(KEY_VAR, key)
        return {"api_key_env": KEY_VAR}
    key_file = tmp_path / "secrets" / "llm-key"
    key_file.parent.mkdir()
    key_file.write_text(key + "\n", encoding="utf-8")
    key_file.chmod(0o600)
    return {"api_key_file": str(key_file)}


def endpoint(base_url: str, source: dict[str, str], **fields: Any) -> dict[str, Any]:
    values = {"base_url": base_url, "response_format": "none", "timeout_s": 10.0, "max_retries": 1,
              "backoff_s": 0.01, "unreachable_s": 0.0, **source, **fields}  # fmt: skip
    return values


def _calls(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run_dir / "llm_calls.jsonl").read_text().splitlines()]


def crossllm_run(
    out: Path, ep: dict[str, Any], extra_env: dict[str, str]
) -> subprocess.CompletedProcess[str]:
    """`crossllm run --in-process` as a user types it (the key never on the command line)."""
    args = [sys.executable, "-m", "crossllm", "run", "--in-process", "--config", "C3", "--rounds", "3",
            "--max-ticks", "40", "--out", str(out), "--run-id", "secret-inproc",
            "--set", "llm.backend=http", "--set", f"llm.endpoint={json.dumps(ep)}"]  # fmt: skip
    env = {**os.environ, **extra_env}
    return subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)


# -- in-process ------------------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["env", "file"])
def test_in_process_run_sends_the_key_and_leaks_it_nowhere(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stub: Callable[[str | None], str], how: str
) -> None:
    key = canary()
    base_url = stub(key)
    source = key_source(how, key, tmp_path, monkeypatch)
    out = tmp_path / "run"
    result = crossllm_run(out, endpoint(base_url, source), {KEY_VAR: key} if how == "env" else {})
    assert result.returncode == 0, result.stderr[-2000:]
    calls = _calls(out)
    assert len(calls) == 9 and all(c["http_status"] == 200 and c["parsed"] for c in calls)  # key accepted
    assert all(key not in arg for arg in result.args)  # not on the command line
    assert scan_tree(out, key) == []
    assert leaks(result.stdout.encode(), key) == [] and leaks(result.stderr.encode(), key) == []
    provenance = json.loads((out / "config.json").read_text())["provenance"]["robots"][0]["llm"]
    assert provenance[next(iter(source))] == next(iter(source.values()))  # the variable or path only


def test_in_process_run_with_debug_logs_and_a_rejected_key(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    stub: Callable[[str | None], str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The stub wants another key and echoes the presented one in its 401 body: the rows, the
    report, every log line down to httpx's DEBUG and every repr show `***` or nothing."""
    key = canary()
    base_url = stub(canary())  # not our key
    source = key_source("env", key, tmp_path, monkeypatch)
    cfg = resolve_config("C3", overrides=[("rounds", 3), ("max_ticks", 40), ("llm.backend", "http"),
                                          ("llm.endpoint", endpoint(base_url, source))])  # fmt: skip
    caplog.set_level(logging.DEBUG)
    writer = roster_writer(cfg)
    result = run_experiment(cfg, writer, "secret-401")
    write_run(tmp_path / "run", result)
    calls = _calls(tmp_path / "run")
    assert [c["http_status"] for c in calls] == [401] * 9
    assert all(c["error"] == "HTTP 401: Incorrect API key provided: ***" for c in calls)
    assert [c["fallback"] for c in calls] == ["default"] * 3 + ["previous"] * 6
    report = subprocess.run(
        [sys.executable, "-m", "crossllm", "report", str(tmp_path / "run")],
        cwd=REPO, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr[-2000:]
    assert scan_tree(tmp_path / "run", key) == []
    assert leaks((report.stdout + report.stderr).encode(), key) == []
    assert "HTTP 401" in caplog.text and "Authorization" not in caplog.text
    assert leaks(caplog.text.encode(), key) == []
    assert leaks(repr(writer).encode(), key) == [] and leaks(repr(cfg).encode(), key) == []


def test_an_unreachable_endpoint_and_a_missing_key_say_so_without_the_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    key = canary()
    source = key_source("file", key, tmp_path, monkeypatch)
    url = f"http://127.0.0.1:{loopback_port()}/v1"
    out = tmp_path / "run"
    result = crossllm_run(out, endpoint(url, source, max_retries=0), {})
    assert result.returncode == 0, result.stderr[-2000:]
    calls = _calls(out)
    assert all(
        c["error"].startswith("connection error: ConnectError") and c["http_status"] is None for c in calls
    )
    assert scan_tree(out, key) == []
    assert leaks((result.stdout + result.stderr).encode(), key) == []
    # the variable is named but unset: the run refuses to start, naming the variable, not a key
    missing = crossllm_run(tmp_path / "missing", endpoint(url, {"api_key_env": KEY_VAR}), {})
    assert missing.returncode == 2 and f"environment variable {KEY_VAR} (api_key_env)" in missing.stderr
    # the key pasted into the configuration: refused, and not echoed
    pasted = crossllm_run(tmp_path / "pasted", endpoint(url, {"api_key": key}), {})
    assert pasted.returncode == 2 and "never goes into a configuration" in pasted.stderr
    assert leaks((pasted.stdout + pasted.stderr).encode(), key) == []


# -- no command line takes a key -------------------------------------------------------------------
def _options(command: click.Command, path: str) -> Iterator[tuple[str, click.Parameter]]:
    if isinstance(command, click.Group):
        ctx = click.Context(command)
        for name in command.list_commands(ctx):  # crossllm.cli imports each command on first use
            sub = command.get_command(ctx, name)
            assert sub is not None, name
            yield from _options(sub, f"{path} {name}")
    for param in command.params:
        yield path, param


def test_no_command_line_option_takes_a_key() -> None:
    from crossllm import cli
    from crossllm.testing import hostile_server as hostile
    from services import board, llm_stub, local_llm, metrics, robot, router, world

    words = ("key", "token", "secret", "password", "passwd", "credential", "auth", "bearer")
    key_files = {"api_key_file"}  # the stub's: a path to the key (a Docker secret), not the key
    commands = [cli.main, board.main, metrics.main, robot.main, router.main, world.main, hostile.main,
                llm_stub.main, local_llm.main]  # fmt: skip
    offending = [
        f"{path}: {'/'.join(param.opts)}"
        for command in commands
        for path, param in _options(command, command.name or "?")
        if any(word in (param.name or "").lower() for word in words) and param.name not in key_files
    ]
    assert offending == []


@pytest.mark.parametrize(
    ("module", "prefix", "flag"),
    [
        ("services.llm_stub", "STUB", "--api-key"),
        ("services.local_llm", "LOCAL_LLM", "--api-key"),
        ("services.llm_stub", "STUB", "--api_key"),
    ],
)
def test_the_servers_refuse_a_key_on_their_command_line(module: str, prefix: str, flag: str) -> None:
    """Both settings classes have an api_key field: from the environment only, any spelling of
    its option is refused (other users can read a process's arguments), naming the variable."""
    key = canary()
    result = subprocess.run(
        [sys.executable, "-m", module, flag, key, "--port", str(loopback_port())],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2
    assert f"set {prefix}_API_KEY" in result.stderr
    assert leaks((result.stdout + result.stderr).encode(), key) == []


# -- distributed -----------------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["env", "file", "rejected"])
def test_distributed_run_sends_the_key_and_leaks_it_nowhere(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    stub: Callable[[str | None], str],
    zenoh_router: str,
    unique_run_id: RunIds,
    how: str,
) -> None:
    """Robot processes read the key from their environment or the file, send it, and log, journal,
    checkpoint and export nothing of it; with a rejected key the 401 echo is scrubbed everywhere."""
    key = canary()
    base_url = stub(key if how != "rejected" else canary())
    source = key_source("env" if how == "rejected" else how, key, tmp_path, monkeypatch)
    cfg = resolve_config("C3", overrides=[("rounds", 3), ("max_ticks", 40), ("llm.backend", "http"),
                                          ("llm.endpoint", endpoint(base_url, source))])  # fmt: skip
    run_id = unique_run_id(f"secret-{how}")
    out = tmp_path / "run"
    notices: list[str] = []
    launch_distributed(cfg, run_id, out, zenoh_router, timeout_s=240, notify=notices.append)
    calls = _calls(out)
    assert len(calls) == 9
    if how == "rejected":
        assert all(c["http_status"] == 401 and c["error"] == "HTTP 401: Incorrect API key provided: ***"
                   for c in calls)  # fmt: skip
    else:
        assert all(c["http_status"] == 200 and c["parsed"] for c in calls)
    assert (out / "logs").is_dir() and list((out / "checkpoints").rglob("*"))
    logs = "".join(p.read_text(errors="replace") for p in (out / "logs").glob("*.log"))
    assert ("HTTP 401" in logs) == (how == "rejected")  # the failures were logged (scrubbed)
    assert scan_tree(out, key) == []
    assert leaks("\n".join(notices).encode(), key) == []
    assert not pids_with_env(f"CROSSLLM_RUN_ID={run_id}")
