"""The one-service runner: what every `python -m services.<name>` shares.

A service's entry point parses its flags (each also read from an environment variable, as compose
and Kubernetes set them), connects to Zenoh, runs the service until the experiment is over, closes
the session on every exit path and exits with a code: 0 = done, 1 = failed, 2 = bad arguments or
configuration, 3 = stopped on request at a round commit (resumable), 4 = out of disk (the run's
folder is full: final, the launcher stops the run; services/health.py), 5 = a failure no restart
mends (the world: two conflicting authentic messages, a robot with no usable checkpoint; final),
130 = interrupted. Beside every service's work its event loop touches the heartbeat file the
launcher names (services/health.py), so that the launcher can tell a hung service from a busy one.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import socket
import sys
import uuid
from collections.abc import Awaitable, Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

import click

from contracts import keys
from contracts import messages as m
from services import health, options
from services.bus import Bus, BusError, Rejections, query_until
from services.bus.core import Closeable
from services.bus.credentials import SecureConfigError
from services.bus.endpoint import check_endpoints
from services.bus.signing import RunKeyError
from services.bus.zenoh_bus import DEFAULT_ENDPOINT, ZenohBus
from services.bus.zenoh_tap import WireVersionError, check_wire_version
from shared.config import (
    ConfigError,
    ExperimentConfig,
    generated_roster,
    load_config_file,
    parse_override,
    resolve_config,
)

log = logging.getLogger("crossllm.serve")

EXIT_DONE, EXIT_FAILED, EXIT_USAGE, EXIT_STOPPED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_DISK_FULL = 4
EXIT_FATAL = 5  # the run cannot go on and a restart would not mend it (services/world/state.py Unrecoverable)


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    health.watch_log_writes()


def fail_usage(message: str) -> NoReturn:
    """A bad flag or configuration: say what and where, exit 2 (nothing was started)."""
    click.echo(f"crossllm: error: {message}", err=True)
    sys.exit(EXIT_USAGE)


def endpoints(connect: str) -> list[str]:
    """`tcp/a:7447,tcp/b:7447` -> the list of Zenoh endpoints."""
    return [e.strip() for e in connect.split(",") if e.strip()]


def instance_name() -> str:
    """A name unique to this process, for slot claims and queries."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def finished(service: str, run_id: str, phase: str) -> int:
    """The exit code of a service that followed the run to `phase`."""
    if phase == "done":
        log.info("%s of run %s finished", service, run_id)
        return EXIT_DONE
    if phase == "stopped":
        log.info("%s of run %s stopped on request (resumable)", service, run_id)
        # compose's on-failure policy cannot exempt exit 3: it sets CROSSLLM_STOPPED_EXIT_CODE=0
        return stopped_exit_code()
    log.error("%s of run %s stopped: the run is %s", service, run_id, phase)
    return EXIT_FAILED


def stopped_exit_code() -> int:
    """The exit code of a service stopped on request: 3, or CROSSLLM_STOPPED_EXIT_CODE (compose)."""
    return int(os.environ.get("CROSSLLM_STOPPED_EXIT_CODE", EXIT_STOPPED))


PRESENCE_WAIT_S = 5.0
"""How long a starting service waits for the liveliness token of the one it asks first (`until_alive`)
before it asks anyway, retrying as before."""


async def until_alive(bus: Bus, key: str, timeout_s: float = PRESENCE_WAIT_S) -> bool:
    """Wait until the liveliness token `key` is up (True), at most `timeout_s` (False). A service
    asks its peer once that peer's token is up (each declares it after serving its queries): its
    first query is answered instead of retried 0.2 s later (one such retry per hop of the start-up
    chain world -> metrics -> world -> robots was most of the start-up after the forks)."""
    watch = bus.watch_presence(key)
    try:
        async with asyncio.timeout(timeout_s):
            while not (await watch.get()).alive:
                pass
        return True
    except TimeoutError:
        return False
    finally:
        watch.close()


async def fetch_config(
    bus: Bus, run_id: str, requester: str, timeout_s: float = 120.0
) -> tuple[ExperimentConfig, dict[str, Any]]:
    """Ask the world for the resolved configuration until it answers (or `timeout_s` passes),
    first waiting (bounded) for its token: it serves the configuration before declaring it."""
    key = keys.world_config(run_id)
    what = f"no world answered {key}"
    await until_alive(bus, keys.alive(run_id, "world"), min(PRESENCE_WAIT_S, timeout_s))
    reply = await query_until(bus, key, m.ConfigQuery(requester=requester), m.ConfigReply, timeout_s, what)
    try:
        return resolve_config(file_values=reply.config, where="world configuration"), reply.config
    except ConfigError as exc:
        raise BusError(str(exc)) from exc


WORLD_GRACE_S = 120.0  # how long a service waits for a vanished world to come back


async def world_watchdog(bus: Bus, run_id: str, grace_s: float = WORLD_GRACE_S) -> None:
    """Return (so the caller stops) once the world's liveliness token has been absent for
    `grace_s` (never seen, or gone): no service outlives its experiment by more than that."""
    watch = bus.watch_presence(keys.alive(run_id, "world"))
    loop = asyncio.get_running_loop()
    alive, absent_since = False, loop.time()
    try:
        while True:
            timeout = None if alive else max(0.0, absent_since + grace_s - loop.time())
            try:
                change = await watch.get(timeout)
            except TimeoutError:
                return
            alive = change.alive
            if not alive:
                absent_since = loop.time()
    finally:
        watch.close()


TERMINAL = ("done", "failed", "stopped")
END_CONFIRM_S = 10.0  # a terminal RunStatus is believed once the world's token goes within this


class WorldEnd:
    """Believes a terminal RunStatus only when the world ends with it.

    The world drops its liveliness token right after it publishes `done`, `failed` or `stopped`
    (a forged status leaves the token up). `status(key, msg)` is a Dispatch handler: it returns
    the phase at once when the world's token went away within the last `recent_s`, and otherwise
    remembers it (the newest one); `confirmed` resolves with that phase when the token goes within
    `confirm_s`, or once `confirm_s` passed with no world seen at all. A terminal status the world
    does not end with is counted as rejected (`unverified`)."""

    def __init__(
        self, bus: Bus, run_id: str, confirm_s: float = END_CONFIRM_S, recent_s: float = 5.0
    ) -> None:
        self.bus = bus
        self.run_id = run_id
        self.confirm_s = confirm_s
        self.recent_s = recent_s
        self.alive = False
        self.gone_at: float | None = None  # when the world's token last went away
        self.confirmed: asyncio.Future[str] = asyncio.get_running_loop().create_future()
        self._candidate: tuple[str, float, str] | None = None  # phase, when, key
        self._task = asyncio.create_task(self._track())

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    def _confirm(self, phase: str) -> None:
        if not self.confirmed.done():
            self.confirmed.set_result(phase)

    async def _track(self) -> None:
        watch = self.bus.watch_presence(keys.alive(self.run_id, "world"))
        try:
            while True:
                timeout = None
                if self._candidate is not None:
                    timeout = max(0.0, self._candidate[1] + self.confirm_s - self._now())
                try:
                    change = await watch.get(timeout)
                except TimeoutError:
                    candidate = self._candidate
                    if candidate is None or self._now() < candidate[1] + self.confirm_s:
                        continue  # superseded by a newer status meanwhile: its own deadline
                    phase, _, key = candidate
                    self._candidate = None
                    if self.gone_at is None and not self.alive:  # no world seen at all: it is over
                        self._confirm(phase)
                        continue
                    self.bus.stats.rejections.note(
                        key, "unverified", f"a {phase!r} status while the world stayed up: ignored"
                    )
                    continue
                self.alive = change.alive
                if not change.alive:
                    self.gone_at = self._now()
                    if self._candidate is not None:
                        self._confirm(self._candidate[0])
        finally:
            watch.close()

    async def status(self, key: str, status: m.RunStatus) -> str | None:
        if status.phase not in TERMINAL:
            return None
        if not self.alive and self.gone_at is not None and self._now() - self.gone_at <= self.recent_s:
            return status.phase  # the world's token went with it
        if self._candidate is not None:  # the newest terminal status is the world's last word
            self.bus.stats.rejections.note(key, "unverified", f"a {self._candidate[0]!r} status superseded")
        self._candidate = (status.phase, self._now(), key)
        return None

    async def close(self) -> None:
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)


async def serve_until_end(work: Awaitable[str], end: WorldEnd) -> str:
    """`work` (a service's Dispatch loop returning a phase) until it returns or `end` confirms
    the world's terminal status; the other is cancelled and `end` closed."""
    main = asyncio.ensure_future(work)
    try:
        done, _ = await asyncio.wait({main, end.confirmed}, return_when=asyncio.FIRST_COMPLETED)
        return main.result() if main in done else end.confirmed.result()
    finally:
        main.cancel()
        await asyncio.gather(main, return_exceptions=True)
        await end.close()


async def until_world_gone(
    bus: Bus, run_id: str, what: str, work: Awaitable[str], grace_s: float = WORLD_GRACE_S
) -> str:
    """Run `work` (a service's main loop, returning its final phase) unless the world stays gone
    for `grace_s`: then `work` is cancelled and the phase is "failed" (logged with `what`)."""
    main = asyncio.ensure_future(work)
    guard = asyncio.ensure_future(world_watchdog(bus, run_id, grace_s))
    try:
        done, _ = await asyncio.wait({main, guard}, return_when=asyncio.FIRST_COMPLETED)
        if main in done:
            return main.result()
        log.error("%s: the world of run %s has been gone for %.0f s; giving up", what, run_id, grace_s)
        return "failed"
    finally:
        for task in (main, guard):
            task.cancel()
        await asyncio.gather(main, guard, return_exceptions=True)


def config_from_flags(
    config: str | None, config_file: Path | None, sets: Sequence[str], robots: int | None
) -> ExperimentConfig:
    """Preset -> config file -> --set -> --robots, validated (ConfigError says what and where)."""
    file_values = load_config_file(config_file) if config_file else {}
    overrides = [parse_override(x) for x in sets]
    if robots is not None:
        overrides.append(("roster", [slot.model_dump(mode="json") for slot in generated_roster(robots)]))
    return resolve_config(config, file_values, overrides, where=str(config_file or "command line"))


REPORT_EVERY_S = 2.0  # a service's rejection counts go out at most this often (when they changed)


def rejection_report(service: str, rejections: Rejections) -> m.RejectionReport:
    counts = [m.RejectionCount(key=key, reason=reason, count=n) for key, reason, n in rejections.snapshot()]
    return m.RejectionReport(service=service, total=rejections.total, counts=counts)


async def report_rejections(bus: Bus, run_id: str, service: str, every_s: float = REPORT_EVERY_S) -> None:
    """Publish `service`'s rejection counts whenever they changed, at most every `every_s`
    (until cancelled)."""
    rejections = bus.stats.rejections
    while True:
        await asyncio.sleep(every_s)
        if rejections.version != rejections.reported:
            await _report(bus, run_id, service)


async def _report(bus: Bus, run_id: str, service: str) -> None:
    """Publish the counts; once it is out, the version it carried is the one reported."""
    rejections = bus.stats.rejections
    version = rejections.version
    await bus.publish(keys.telemetry_rejections(run_id, service), rejection_report(service, rejections))
    rejections.reported = version


LAST_REPORT_S = 2.0  # a service's last rejection report waits at most this long to go out
UNNAMED = frozenset({"bus", "robot"})  # a bus no service process named; a robot without its id yet


async def last_report(bus: Bus, run_id: str) -> None:
    """Publish the rejection counts of the service `bus` belongs to once more, if it rejected
    anything not reported yet (best effort: the router may be gone). A bus `run_on_bus` did not
    name (an in-memory run's) reports nothing."""
    rejections = bus.stats.rejections
    rejections.flush()
    if rejections.total and rejections.version != rejections.reported and rejections.where not in UNNAMED:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(_report(bus, run_id, rejections.where), LAST_REPORT_S)


async def leave(bus: Bus, run_id: str, token: Closeable) -> None:
    """Close a service's liveliness token after its last rejection report: metrics takes the
    reports of the services whose tokens are up at the run's end and stops waiting once they
    are gone (services/metrics.py `_last_reports`), so a report sent after the token went could
    miss rejections.json (a board forged in a short run's last seconds did)."""
    try:
        await last_report(bus, run_id)
    finally:
        token.close()


def run_on_bus(
    connect: Sequence[str], body: Callable[[ZenohBus], Awaitable[int]], run_id: str, service: str
) -> int:
    """Connect to Zenoh, run `body`, close the session on every exit path; returns the exit code.

    Meanwhile the service's rejection counts go out on `telemetry/rejections/<service>` (`service`
    is `world`, `board`, `metrics`, or `robot` until the robot knows its id: `bus.stats.rejections
    .where` then names it); at exit the totals go to the log and out once more.

    First the service checks the run's wire version (`keys.wire_token`): a run that speaks another
    one is refused (WireVersionError, exit 5: no restart mends it), else it declares its own."""

    async def main() -> int:
        bus = await ZenohBus.connect(connect, sender=service)
        try:
            await asyncio.to_thread(check_wire_version, bus.session, run_id)
        except BaseException:
            await bus.close()
            raise
        bus.token(keys.wire_token(run_id, service))  # closed with the bus

        async def report() -> None:
            while bus.stats.rejections.where == "robot":  # its id comes with the slot assignment
                await asyncio.sleep(0.2)
            await report_rejections(bus, run_id, bus.stats.rejections.where)

        bus.stats.rejections.where = service
        reporter = asyncio.create_task(report())
        try:
            return await body(bus)
        finally:
            reporter.cancel()
            await asyncio.gather(reporter, return_exceptions=True)
            rejections = bus.stats.rejections
            await last_report(bus, run_id)  # what was rejected after the service left, if anything
            if rejections.total and rejections.where != "robot":
                log.info("%s rejected %d message(s) in all: %s", rejections.where, rejections.total,
                         ", ".join(f"{k} {r} x{n}" for k, r, n in rejections.snapshot()))  # fmt: skip
            await bus.close()

    return run_main(main)


LOOP_ENV = "CROSSLLM_LOOP"
"""`uvloop` (the default where it is installed) or `asyncio` (the standard library's loop)."""
GC_THRESHOLD = (10_000, 10, 10)
"""A service allocates many short-lived objects per message (decoded models, dicts); the default
first-generation threshold (700) ran a collection every few ticks of the lock-step."""


SCHED_ENV = "CROSSLLM_SCHED"
"""`batch` (the default) or `normal`: the CPU scheduling policy every service runs under."""


def scheduling_policy(env: Mapping[str, str] | None = None) -> int | None:
    """The policy a service runs under: Linux's SCHED_BATCH by default, None (left as it is,
    SCHED_OTHER) with CROSSLLM_SCHED=normal or where the platform has no SCHED_BATCH. Another
    value is a usage error.

    A batch task does not preempt the running one when it wakes up. In the lock-step every
    message wakes a process, and with the world, N robots and Zenoh's threads on few cores each
    wake-up preempted a robot in the middle of its learning step and evicted its caches: the same
    learning step cost twice the CPU it costs in-process (measured: ~400 against 196 us). A woken
    batch task waits until the running one blocks, which in the lock-step is soon."""
    choice = (os.environ if env is None else env).get(SCHED_ENV, "batch").strip() or "batch"
    if choice == "normal":
        return None
    if choice != "batch":
        raise ValueError(f"{SCHED_ENV}={choice!r}: expected 'batch' or 'normal'")
    return getattr(os, "SCHED_BATCH", None)


def _schedule(policy: int | None) -> None:
    """This thread (and every thread it starts) under `policy`; a sandbox that refuses it
    leaves the service as it was (logged once)."""
    if policy is None:
        return
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except (OSError, AttributeError) as exc:
        log.info("could not set the scheduling policy (%s): running under the default", exc)


def run_main(main: Callable[[], Awaitable[int]]) -> int:
    """asyncio.run with the service exit codes (and a cProfile dump with CROSSLLM_PROFILE_DIR),
    under the services' scheduling policy (`scheduling_policy`)."""
    gc.set_threshold(*GC_THRESHOLD)
    try:
        _schedule(scheduling_policy())
    except ValueError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    profile_dir = os.environ.get("CROSSLLM_PROFILE_DIR")  # developer aid: one cProfile dump per process
    if not profile_dir:
        return _run_plain(main)
    import cProfile

    profiler = cProfile.Profile()
    profiler.enable()
    try:
        return _run_plain(main)
    finally:
        profiler.disable()
        Path(profile_dir).mkdir(parents=True, exist_ok=True)
        profiler.dump_stats(str(Path(profile_dir) / f"{os.getpid()}.prof"))


async def _with_heartbeat(main: Callable[[], Awaitable[int]]) -> int:
    """`main` beside the heartbeat (services/health.py); a disk found full by a log write that
    failed ends `main` (cancelled: its sessions close) with EXIT_DISK_FULL."""
    work = asyncio.ensure_future(main())
    beat = asyncio.ensure_future(health.heartbeat(os.environ.get(health.HEARTBEAT_ENV)))
    try:
        done, _ = await asyncio.wait({work, beat}, return_when=asyncio.FIRST_COMPLETED)
        if work in done:
            return work.result()
        work.cancel()
        await asyncio.gather(work, return_exceptions=True)
        return _out_of_disk(beat.result())
    finally:
        beat.cancel()
        await asyncio.gather(beat, return_exceptions=True)


def _out_of_disk(what: str) -> int:
    log.error("out of disk: %s; stopping (exit %d, final: free space and resume)", what, EXIT_DISK_FULL)
    return EXIT_DISK_FULL


def loop_factory(env: Mapping[str, str] | None = None) -> Callable[[], asyncio.AbstractEventLoop] | None:
    """The services' event loop: uvloop's (libuv: its wake-ups from Zenoh's thread and its loop
    iterations cost less; side by side it took a fifth off a distributed C4 run's tick loops),
    or the standard library's with CROSSLLM_LOOP=asyncio or where uvloop is not installed (None:
    asyncio's default). Another value is a usage error."""
    choice = (os.environ if env is None else env).get(LOOP_ENV, "uvloop").strip() or "uvloop"
    if choice == "asyncio":
        return None
    if choice != "uvloop":
        raise ValueError(f"{LOOP_ENV}={choice!r}: expected 'uvloop' or 'asyncio'")
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop


def _run_plain(main: Callable[[], Awaitable[int]]) -> int:
    try:
        factory = loop_factory()
    except ValueError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(_with_heartbeat(main))
    except (SecureConfigError, RunKeyError) as exc:  # a settings error: restarting it would not help
        log.error("%s", exc)
        return EXIT_USAGE
    except WireVersionError as exc:  # nothing the user typed is wrong, and no restart mends it
        log.error("%s", exc)
        return EXIT_FATAL
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except Exception as exc:
        if health.is_disk_full(exc):
            return _out_of_disk(f"{type(exc).__name__}: {exc}")
        if isinstance(exc, BusError):
            log.error("%s", exc)
            return EXIT_FAILED
        log.exception("service crashed")
        return EXIT_FAILED


# -- the flags every service shares ----------------------------------------------------------
run_id_option = click.option(
    "--run-id", envvar="CROSSLLM_RUN_ID", required=True, help="Experiment id [CROSSLLM_RUN_ID]."
)


def _checked_connect(ctx: click.Context, param: click.Parameter, value: str) -> str:
    """A bad endpoint is exit 2 at once (a usage error: not restarted), not a session that retries
    it for its whole wait."""
    try:
        check_endpoints(value, "--connect")
    except ValueError as exc:
        raise click.BadParameter(str(exc), param=param) from None
    return value


connect_option = click.option(
    "--connect", envvar="ZENOH_CONNECT", default=DEFAULT_ENDPOINT, show_default=True,
    callback=_checked_connect,
    help="Zenoh router endpoint(s), comma-separated [ZENOH_CONNECT].",
)  # fmt: skip
log_option = click.option("--log-level", envvar="CROSSLLM_LOG_LEVEL", default="INFO", show_default=True)
CONTEXT = options.CONTEXT  # -h is --help
