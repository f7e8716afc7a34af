"""The nemesis' network: the harness's own router, the fault proxy in front of it, and the network
faults (issue #21, item 8).

A run with a network fault (`NET_KINDS`) gets a router the harness starts (`HarnessRouter`, as
`restart:router` does) and a `FaultProxy` in front of it; the run is launched with
`--endpoint tcp/127.0.0.1:<proxy port>`, so every service's Zenoh session crosses the proxy (and
re-connects through it after a fault). Such a run's services are Zenoh clients (ZENOH_MODE=client):
as peers (the default, services/bus/peering.py) the world and the robots would talk over direct
links the proxy never sees, so a partition of "one robot" would cut only its link to the router.
A proxy on every peer link would need the peers' gossiped locators rewritten to proxy ports; the
faults test the protocol's recovery (re-sends, the lease, re-connects), which is the same in
both modes. The faults, fired at the fault's trigger like every kind:

- `delay:all`: 50 ms ± 20 ms on every chunk of every connection, from the trigger until the world's
  next round starts (or the run ends): about one round;
- `partition:robot`: one robot's connections (new ones included) stalled for 5 s, shorter than the
  Zenoh lease (10 s): the session survives, held messages flow on;
- `partition-long:robot`: the same for 15 s, longer than the lease: router and robot drop the
  session, the robot re-connects through the proxy once it heals, the world waits for it (< 60 s);
- `partition:all`: every connection stalled for 5 s;
- `reset:robot`: an RST on each of one robot's connections; it re-connects at once.

Expected of each: the run exits 0 and its exports equal the uninterrupted reference's.
"""

from __future__ import annotations

import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from crossllm.launch import service_command, spawn, stop_processes
from crossllm.testing.nemesis.observe import (
    ROLLOUT_DONE,
    ROUND_STARTS,
    LogTail,
    progress_after,
    service_pids,
    signal_all,
)
from crossllm.testing.nemesis.proxy import FaultProxy
from services.bus.zenoh_bus import router_reachable

if TYPE_CHECKING:
    from crossllm.testing.nemesis.suite import Fault, RunResult

ROUTER_START_S = 20.0
ZENOH_LEASE_S = 10.0


@dataclass(frozen=True)
class NetFault:
    """What a network kind does to the proxy: a delay (ms, jitter ms) or a stall of `hold_s`, of one
    robot or all, or a reset."""

    what: str  # delay | stall | reset
    hold_s: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0


NET_FAULTS = {
    "delay:all": NetFault("delay", hold_s=60.0, delay_ms=50.0, jitter_ms=20.0),  # ends at the next round
    "partition:robot": NetFault("stall", hold_s=5.0),  # < the lease
    "partition-long:robot": NetFault("stall", hold_s=15.0),  # > the lease
    "partition:all": NetFault("stall", hold_s=5.0),
    "reset:robot": NetFault("reset"),
}
NET_KINDS = tuple(NET_FAULTS)


class HarnessRouter:
    """A router the harness owns: started before the run (the launcher then reuses it and leaves it
    alone), for `restart:router` killed and restarted on the same endpoint by the nemesis."""

    def __init__(self, endpoint: str, log_path: Path, env: dict[str, str]) -> None:
        self.endpoint, self.log_path, self.env = endpoint, log_path, env
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        with self.log_path.open("ab") as log:
            self.proc = spawn(service_command("router", "--listen", self.endpoint), self.env, log)
        deadline = time.monotonic() + ROUTER_START_S
        while not router_reachable(self.endpoint):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the harness router on {self.endpoint} did not come up")
            time.sleep(0.1)

    def kill(self) -> None:
        if self.proc is not None:
            signal_all([self.proc.pid], signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None:
            stop_processes([self.proc], grace_s=5.0)


def start_proxy(router_endpoint: str, seed: int) -> FaultProxy:
    """A fault proxy on a free port of 127.0.0.1 forwarding to the router's tcp/ endpoint."""
    host, _, port = router_endpoint.removeprefix("tcp/").rpartition(":")
    proxy = FaultProxy((host, int(port)), seed=seed)
    proxy.start()
    return proxy


class NetInjector:
    """The nemesis of a network-fault run, stepped by the run's poll loop like `Injector`."""

    def __init__(self, fault: Fault, robot_ids: tuple[str, ...], run_id: str, run_dir: Path,
                 proxy: FaultProxy, result: RunResult) -> None:  # fmt: skip
        self.fault, self.net = fault, NET_FAULTS[fault.kind]
        self.run_id, self.run_dir, self.proxy, self.result = run_id, run_dir, proxy, result
        self.name = f"robot-{robot_ids[fault.slot]}" if fault.role == "robot" else "all"
        self.fire_at: float | None = None
        self.fired_at: float | None = None
        self.accepted_before = self.hit = 0
        self.heal_at: float | None = None  # wall time
        self.ended_at: float | None = None

    def step(self, tail: LogTail) -> None:
        now = time.time()
        if self.fire_at is None:
            pattern = ROUND_STARTS if self.fault.timing == "tick" else ROLLOUT_DONE
            seen = tail.first(pattern, group=str(self.fault.round))
            if seen is not None:
                self.fire_at = seen + self.fault.delay_s
        elif not self.result.injected and not self.result.note and now >= self.fire_at:
            self._fire(tail)
        elif self.heal_at is not None and (now >= self.heal_at or self._next_round(tail)):
            self.proxy.heal()
            self.heal_at, self.ended_at = None, time.time()
        elif self.ended_at is not None and self.result.recover_s is None:
            progressed = progress_after(tail, self.ended_at)
            if progressed is not None:
                self.result.recover_s = round(max(0.0, progressed - self.ended_at), 3)

    def _next_round(self, tail: LogTail) -> bool:
        """A delay lasts until the world's next progress after it began (a round start, the end)."""
        if self.net.what != "delay" or self.fired_at is None:
            return False
        return progress_after(tail, self.fired_at) is not None

    def _fire(self, tail: LogTail) -> None:
        tail.poll()
        self.result.landed = tail.where()
        pids: list[int] | None = None
        if self.fault.role == "robot":
            pids = service_pids(self.run_dir, self.run_id, self.name, "robot", self.fault.slot)
            if not pids:
                self.result.note = f"no {self.name} process found at {self.result.landed}"
                return
        self.fired_at = time.time()
        self.accepted_before = self.proxy.accepted
        if self.net.what == "delay":
            self.proxy.delay(self.net.delay_ms, self.net.jitter_ms)
            hit = [c.id for c in self.proxy.connections(resolve=False)]
        elif self.net.what == "stall":
            hit = self.proxy.stall(pids, self.net.hold_s)
        else:
            hit = self.proxy.reset(pids)
        if not hit:  # the fault must touch a connection, or nothing was tested
            self.result.note = f"no connection of {self.name} through the proxy at {self.result.landed}"
            self.proxy.heal()
            return
        self.result.targets, self.result.injected, self.hit = pids or [], True, len(hit)
        if self.net.what == "reset":
            self.ended_at = time.time()
        else:
            self.heal_at = self.fired_at + self.net.hold_s

    def finish(self, exit_code: int | None) -> None:
        if self.result.injected:
            again = self.proxy.accepted - self.accepted_before
            self.result.detail = f"{self.hit} connection(s) hit, {again} opened after"
        if self.heal_at is not None:
            self.proxy.heal()
            self.ended_at = self.ended_at or time.time()
        if self.ended_at is not None and self.result.recover_s is None and exit_code == 0:
            self.result.recover_s = round(max(0.0, time.time() - self.ended_at), 3)
