"""Stopping a run from outside: a StopRequest to its world, which stops at the next round commit
(`crossllm stop`, and the launcher's first Ctrl-C)."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from contracts import keys
from contracts import messages as m
from crossllm.launch.run_identity import find_run_dir
from services.bus import BusError, query_typed
from services.bus.credentials import Credentials
from services.bus.signing import KEY_FILE_ENV, KEY_FILE_NAME, load_key
from services.bus.zenoh_bus import ZenohBus

STOP_QUERY_S = 10.0
"""How long Ctrl-C's stop request waits for the world's answer."""


def stop_key(run_id: str, run_dir: Path | None = None, env: Mapping[str, str] | None = None) -> bytes | None:
    """The run key a stop request is signed with (a world with a key obeys only signed ones):
    RUN_DIR/run.key with `run_dir`, else the file CROSSLLM_RUN_KEY_FILE names, else the run.key
    beside the run.json of run `run_id` under ./runs (`find_run_dir`: runs/<run-id>/, or one or two
    levels down, as `make run`'s runs/paper/C4); None when there is none (an unkeyed run)."""
    env = os.environ if env is None else env
    if run_dir is not None:
        return load_key(run_dir / KEY_FILE_NAME)
    if env.get(KEY_FILE_ENV, "").strip():
        return load_key(env[KEY_FILE_ENV].strip())
    found = find_run_dir(run_id)
    if found is None or not (found / KEY_FILE_NAME).is_file():
        return None
    return load_key(found / KEY_FILE_NAME)


async def ask_world_to_stop(
    endpoints: Sequence[str], run_id: str, requester: str, reason: str, timeout_s: float,
    secure: Credentials | None = None, run_key: bytes | None = None,
) -> m.StopReply | None:  # fmt: skip
    """Send StopRequest on `keys.world_stop(run_id)` until the world answers (an accepting reply
    preferred) or `timeout_s` passes (None: no world answered), signed with `run_key`."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    key = keys.world_stop(run_id)
    request = m.StopRequest(requester=requester, reason=reason)
    try:
        bus = await ZenohBus.connect(
            endpoints, wait_s=timeout_s, secure=secure, run_key=run_key, sender="stop", reader=True
        )
    except BusError:
        return None
    try:
        while (remaining := deadline - loop.time()) > 0:
            replies = await query_typed(bus, key, request, m.StopReply, timeout=min(2.0, remaining))
            if replies:
                return next((r for r in replies if r.accepted), replies[0])
            await asyncio.sleep(min(0.2, max(0.0, deadline - loop.time())))
        return None
    finally:
        await bus.close()


def request_stop(
    endpoints: Sequence[str], run_id: str, requester: str, reason: str = "", timeout_s: float = 10.0,
    run_key: bytes | None = None,
) -> m.StopReply | None:  # fmt: skip
    """`crossllm stop`: `ask_world_to_stop` from synchronous code."""
    return asyncio.run(ask_world_to_stop(endpoints, run_id, requester, reason, timeout_s, run_key=run_key))
