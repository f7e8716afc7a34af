"""Stopping a run from outside: a StopRequest to its world, which stops at the next round commit
(`crossllm stop`, and the launcher's first Ctrl-C)."""

from __future__ import annotations

import asyncio
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from contracts import keys
from contracts import messages as m
from crossllm.launch.run_identity import RUN_FILE
from services.bus import BusError, query_typed
from services.bus.signing import KEY_FILE_ENV, KEY_FILE_NAME, load_key
from services.bus.zenoh_bus import Credentials, ZenohBus

STOP_QUERY_S = 10.0
"""How long Ctrl-C's stop request waits for the world's answer."""


def stop_key(run_id: str, run_dir: Path | None = None, env: Mapping[str, str] | None = None) -> bytes | None:
    """The run key a stop request is signed with (a world with a key obeys only signed ones):
    RUN_DIR/run.key with `run_dir`, else the file CROSSLLM_RUN_KEY_FILE names, else the run.key
    beside the run.json of run `run_id` under ./runs (up to three levels down: runs/<run-id>/,
    runs/<campaign>/<config>/, ...); None when there is none (an unkeyed run)."""
    env = os.environ if env is None else env
    if run_dir is not None:
        return load_key(run_dir / KEY_FILE_NAME)
    if env.get(KEY_FILE_ENV, "").strip():
        return load_key(env[KEY_FILE_ENV].strip())
    found = _run_dir_of(run_id, Path("runs"))
    return load_key(found / KEY_FILE_NAME) if found is not None else None


def _run_dir_of(run_id: str, runs: Path) -> Path | None:
    """The newest directory under `runs` (depth <= 3) whose run.json is run `run_id`'s and holds a key."""
    candidates = [runs / run_id / RUN_FILE, *runs.glob(f"*/{RUN_FILE}"), *runs.glob(f"*/*/{RUN_FILE}"),
                  *runs.glob(f"*/*/*/{RUN_FILE}")]  # fmt: skip
    mine = []
    for path in dict.fromkeys(candidates):
        try:
            if json.loads(path.read_text(encoding="utf-8")).get("run_id") == run_id:
                mine.append(path.parent)
        except (OSError, ValueError, AttributeError):
            continue
    keyed = [d for d in mine if (d / KEY_FILE_NAME).is_file()]
    return max(keyed, key=lambda d: (d / KEY_FILE_NAME).stat().st_mtime, default=None)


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
