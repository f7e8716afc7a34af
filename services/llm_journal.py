"""A robot's LLM journal: every reply it received, on disk before it is used.

With real models every call costs time and money, so a reply already received is never requested
again after a crash: a restarted robot replays its interrupted round (or boundary) from its last
checkpoint, makes the same requests, and the journal answers them. One JSON line per reply,
flushed and fsynced; a torn last line (a crash mid-write) is ignored.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import logging
import os
from pathlib import Path

import orjson

from services.durable import fsync_dir
from services.llm_writers import AsyncWriter
from shared.llm.writers import LlmRequest, LlmResponse, PolicyWriter

log = logging.getLogger("crossllm.llm_journal")
JOURNAL_FILE = "llm-journal.jsonl"


def request_key(request: LlmRequest) -> str:
    """The identity of a request: its stage, round, tick, advice mode and exact prompt."""
    doc = [request.stage, request.policy_round, request.tick, request.mode, list(request.messages)]
    return hashlib.sha256(orjson.dumps(doc)).hexdigest()


class LlmJournal:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.replies: dict[str, LlmResponse] = {}
        self.hits = 0
        if path.exists():
            data = path.read_bytes()
            if data and not data.endswith(b"\n"):  # torn by a crash mid-write: cut it off, so the
                with path.open("r+b") as torn:  # next reply does not land on the same line
                    torn.truncate(data.rfind(b"\n") + 1)
                log.warning("%s: cut off a torn last line", path)
            for line in data.splitlines():
                try:
                    doc = orjson.loads(line)
                    self.replies[doc["key"]] = LlmResponse(**doc["response"])
                except (orjson.JSONDecodeError, KeyError, TypeError):
                    log.warning("%s: ignored a torn or invalid journal line", path)
        path.parent.mkdir(parents=True, exist_ok=True)
        new = not path.exists()
        self._file = path.open("ab")
        if new:  # its name is durable too, not only the lines fsynced into it
            fsync_dir(path.parent)

    def lookup(self, request: LlmRequest) -> LlmResponse | None:
        response = self.replies.get(request_key(request))
        if response is not None:
            self.hits += 1
        return response

    def record(self, request: LlmRequest, response: LlmResponse) -> None:
        key = request_key(request)
        self.replies[key] = response
        line = orjson.dumps({"key": key, "response": dataclasses.asdict(response)})
        self._file.write(line + b"\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


@dataclasses.dataclass
class JournaledAsync:
    """An AsyncWriter that answers from the journal when it can, and journals what it gets."""

    inner: AsyncWriter
    journal: LlmJournal

    async def complete(self, request: LlmRequest) -> LlmResponse:
        found = self.journal.lookup(request)
        if found is not None:
            log.info("%s round %d %s: reply taken from the journal", request.robot_id, request.policy_round,
                     request.stage)  # fmt: skip
            return found
        response = await self.inner.complete(request)
        await asyncio.to_thread(self.journal.record, request, response)
        return response

    async def aclose(self) -> None:
        close = getattr(self.inner, "aclose", None)
        if close is not None:
            await close()


@dataclasses.dataclass
class JournaledSync:
    """The blocking (tick-level) writer's journal wrapper."""

    inner: PolicyWriter
    journal: LlmJournal

    def complete(self, request: LlmRequest) -> LlmResponse:
        found = self.journal.lookup(request)
        if found is not None:
            return found
        response = self.inner.complete(request)
        self.journal.record(request, response)
        return response
