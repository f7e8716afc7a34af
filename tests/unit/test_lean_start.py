"""A distributed `crossllm run` starts its router having imported only what it needs (issue #22
item 2): no LLM client, no engine, no numpy before the router is up; the rest of the tool's
commands are imported on first use; the start-up's small waits (the router's, a plain-http LLM
client's, a service's first query) are cut."""

from __future__ import annotations

import asyncio
import json
import os
import ssl
import subprocess
import sys
from pathlib import Path

import click

from contracts import keys
from crossllm.cli import COMMANDS, main
from services.bus.memory import MemoryBus, MemoryHub
from services.llm_client.writers import _verify
from services.router import router_config
from services.runtime import until_alive
from shared.config import LlmEndpoint

HEAVY = ("httpx", "numpy", "torch", "pandas", "uvicorn", "fastapi", "pydantic_settings",
         "services.llm_client", "shared.experiment", "shared.evaluation", "shared.llm.writers",
         "services.provenance")  # fmt: skip
"""What the services and the in-process engine import, and the launcher must not before its router."""

_PROBE = """
import json, os, sys
from crossllm.launch.launcher import Launcher

def ensure_router(self):
    print(json.dumps(sorted(m for m in sys.modules)), flush=True)
    os._exit(0)

Launcher.ensure_router = ensure_router
from crossllm.cli import main
main(["run", "--config", "C4", "--rounds", "1", "--seed", "0", "-q", "--no-report", "--out", sys.argv[1]])
"""


def test_the_router_starts_before_any_heavy_import(tmp_path: Path) -> None:
    env = {**os.environ, "CROSSLLM_START": "spawn"}  # no zygote for this probe
    done = subprocess.run([sys.executable, "-c", _PROBE, str(tmp_path / "run")], env=env, capture_output=True,
                          text=True, timeout=120, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    imported = set(json.loads(done.stdout.strip().splitlines()[-1]))
    assert "crossllm.launch.launcher" in imported and "shared.config" in imported  # the probe got there
    assert [m for m in HEAVY if m in imported] == []


def test_every_command_is_found_and_imported_on_first_use() -> None:
    ctx = click.Context(main)
    assert main.list_commands(ctx) == sorted(COMMANDS)
    for name in COMMANDS:
        command = main.get_command(ctx, name)
        assert command is not None and command.name == name
    assert main.get_command(ctx, "no-such-command") is None


def test_a_plain_http_endpoint_loads_no_ca_bundle_and_https_verifies() -> None:
    plain = _verify(LlmEndpoint(base_url="http://127.0.0.1:9/v1"), None)
    secure = _verify(LlmEndpoint(base_url="https://api.example.com/v1"), None)
    assert isinstance(plain, ssl.SSLContext) and isinstance(secure, ssl.SSLContext)
    assert plain.verify_mode == ssl.CERT_REQUIRED and plain.get_ca_certs() == []  # fails closed
    assert secure.verify_mode == ssl.CERT_REQUIRED and secure is not plain


def test_the_router_does_not_wait_out_zenoh_s_scouting_delay() -> None:
    conf = router_config(["tcp/127.0.0.1:0"])
    assert json.loads(conf.get_json("scouting/delay")) == 0


def test_until_alive_returns_once_the_token_is_up_and_false_after_its_bound() -> None:
    async def scenario() -> tuple[bool, bool, bool]:
        hub = MemoryHub()
        asker, peer = MemoryBus(hub), MemoryBus(hub)
        key = keys.alive("lean", "world")
        late = asyncio.create_task(until_alive(asker, key, 5.0))
        await asyncio.sleep(0.05)
        token = peer.token(key)  # comes up while it waits
        came = await asyncio.wait_for(late, 1.0)
        already = await asyncio.wait_for(until_alive(asker, key, 5.0), 1.0)  # reported at once
        token.close()
        never = await until_alive(asker, keys.alive("lean", "metrics"), 0.1)
        return came, already, never

    assert asyncio.run(scenario()) == (True, True, False)
