"""`crossllm replay`: a recording (services/recording.py) put back on a bus as a live run.

Every message goes out again in its recorded order under a fresh run id: the key's run chunk and
every `run_id` field inside the payload rewritten, signed with a fresh run key (the original
signatures would be refused as replayed, and they name the old key anyway) under the sender
name it had, and timed as recorded, scaled by `speed`. For the run to look live the replay also
holds the world's liveliness token and the wire-version token, and answers `world/config` with
the recorded configuration: `crossllm watch`, `crossllm view` and any outside subscriber follow it
as they follow a run. By default it runs on a router of its own (a free loopback port, as
`crossllm run` does) and waits `lead_s` before the first message, time to start a viewer.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from contracts import keys
from contracts import messages as m
from contracts.registry import encode
from crossllm.launch import PRIVATE_ENDPOINT, Router, check_run_id
from services.bus.signing import KEY_FILE_NAME, PUT, REPLY, Signer, create_key_file, load_key
from services.bus.zenoh_tap import Tap, WireVersionError, refusal, wire_versions
from services.recording import Recording, read_recording, schedule, with_run_id

Echo = Callable[[str], None]


@dataclasses.dataclass(frozen=True)
class ReplayPlan:
    """What `replay` is asked to do."""

    file: Path
    speed: float = 1.0
    connect: str | None = None  # None: a router of the replay's own
    run_id: str | None = None  # None: replay-<recorded run id>-<time>
    out: Path | None = None  # where the fresh run key goes (None: runs/<run id>)
    lead_s: float = 2.0


def fresh_run_id(recorded: str, now: dt.datetime | None = None) -> str:
    """`replay-<recorded>-<HHMMSS>`, cut to one key chunk's 64 characters."""
    stamp = (now or dt.datetime.now(dt.UTC)).strftime("%H%M%S")
    head = f"replay-{recorded}"[: 64 - len(stamp) - 1]
    return f"{head}-{stamp}"


@contextlib.contextmanager
def _router(connect: str | None, log: Path) -> Iterator[str]:
    if connect is not None:
        yield connect
        return
    with Router(PRIVATE_ENDPOINT, log) as router:
        yield router.endpoint


def replay(plan: ReplayPlan, echo: Echo) -> int:
    """Publish the recording; returns how many messages went out. RecordingError (bad file),
    ValueError (bad run id) and WireVersionError (the run id is taken by another version's
    services) say what is wrong."""
    recording = read_recording(plan.file)
    if not recording.entries:
        raise ValueError(f"{plan.file}: the recording holds no message")
    if not recording.complete:
        echo(f"{plan.file}: {recording.problem}; replaying its {len(recording.entries)} complete message(s)")
    run_id = plan.run_id or fresh_run_id(recording.run_id)
    check_run_id(run_id)
    if run_id == recording.run_id:
        raise ValueError(f"--run-id {run_id} is the recorded run's own: a replay needs a fresh one")
    out = plan.out or Path("runs") / run_id
    out.mkdir(parents=True, exist_ok=True)
    key = load_key(create_key_file(out / KEY_FILE_NAME))
    with _router(plan.connect, out / "router.log") as endpoint:
        tap = Tap.open(endpoint.split(","))
        try:
            message = refusal(run_id, wire_versions(tap.session, run_id))
            if message is not None:
                raise WireVersionError(message)
            return _publish(tap, recording, run_id, key, plan, endpoint, out, echo)
        finally:
            tap.close()


def _publish(tap: Tap, recording: Recording, run_id: str, key: bytes, plan: ReplayPlan, endpoint: str,
             out: Path, echo: Echo) -> int:  # fmt: skip
    old = recording.run_id
    signers: dict[str, Signer] = {}

    def signer(sender: str) -> Signer:
        name = sender or "replay"
        if name not in signers:
            signers[name] = Signer(key, name)
        return signers[name]

    tap.token(keys.wire_token(run_id, "replay"))
    tap.token(keys.alive(run_id, "world"))
    if recording.config is not None:
        body = encode(m.ConfigReply(run_id=run_id, config=recording.config))
        config_key = keys.world_config(run_id)
        tap.answer(config_key, lambda: (body, signer("world").sign(REPLY, config_key, body)))
    span = (recording.entries[-1].log_ns - recording.entries[0].log_ns) / 1e9
    echo(
        f"replaying run {old} ({len(recording.entries)} messages, {span:.1f} s recorded) as run {run_id} "
        f"at {plan.speed:g}x on {endpoint} (key: {out / KEY_FILE_NAME})\n"
        f"  follow it: crossllm watch --run-id {run_id} --connect {endpoint}\n"
        f"  or:        crossllm view --run-id {run_id} --connect {endpoint}"
    )
    time.sleep(plan.lead_s)
    start = time.monotonic()
    sent = 0
    for at, entry in schedule(recording.entries, plan.speed):
        delay = start + at - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        new_key = keys.with_run(entry.key, run_id)
        payload = with_run_id(entry.payload, old, run_id)
        tap.put(new_key, payload, signer(entry.sender).sign(PUT, new_key, payload))
        sent += 1
    time.sleep(0.5)  # the last messages reach the subscribers before the world's token goes
    echo(f"replayed {sent} message(s) as run {run_id}")
    return sent
