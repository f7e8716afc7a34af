"""The ROS 2 bridge: the run's robots as ROS 2 topics over rmw_zenoh, read-only.

It follows the run on its bus like any service (validated, signed messages, through the Bus
seam), and republishes on the same router, on rmw_zenoh's keys (shared/ros2.py), what a ROS 2
machine running rmw_zenoh understands:

    /<robot>/pose      geometry_msgs/msg/PoseStamped  each Step's observed pose, frame `world`
    /<robot>/cmd_vel   geometry_msgs/msg/Twist        the motion the robot chose for that tick
    /crossllm/status   std_msgs/msg/String            the run's status (phase, round) as JSON

as one node (`/crossllm_bridge`, its liveliness token and one per publisher) of one rmw_zenoh
context (its own Zenoh session, services/bus/zenoh_ros.py). A Step or action the world re-sends
is exported once (per robot, round and tick); evaluation episodes are not exported. Header stamps,
attachment timestamps and the MCAP's log times are the wall clock when the bridge exports a
message (live tools want wall time; the round and tick are in the status and in ticks.csv).

With `--bag PATH` the same messages also go to a rosbag2-compatible MCAP (encode.RosBag),
closed when the run ends, or on SIGTERM.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import click

from contracts import keys
from contracts import messages as m
from services import health, runtime
from services.bus import Bus, Dispatch, Subscription
from services.bus.zenoh_ros import RosSession
from services.ready import READY_FILE_ENV, write_ready_file
from services.ros2_bridge import encode
from shared import ros2
from shared.config import ExperimentConfig
from shared.ros2 import Node, RosType

log = logging.getLogger("crossllm.ros2")
SERVICE = "ros2_bridge"


class Export:
    """The ROS 2 side: one node, a publisher per topic (its entity id, sequence and GID)."""

    def __init__(self, ros: RosSession, domain: int, bag: encode.RosBag | None) -> None:
        self.ros = ros
        self.node = Node(domain=domain, zid=ros.zid)
        self.bag = bag
        self._topics: dict[str, tuple[str, bytes, list[int]]] = {}  # topic -> key, gid, [sequence]
        ros.token(self.node.node_token())

    def add(self, topic: str, ros_type: RosType) -> None:
        entity_id = len(self._topics) + 1  # rmw_zenoh numbers a context's entities after its node
        token = self.node.publisher_token(entity_id, topic, ros_type)
        key = ros2.data_key(self.node.domain, topic, ros_type)
        self.ros.declare(key)
        self.ros.token(token)
        self._topics[topic] = (key, ros2.gid_of(token), [0])
        if self.bag is not None:
            self.bag.add_topic(topic, ros_type)

    def publish(self, topic: str, payload: bytes, stamp_ns: int) -> None:
        key, gid, sequence = self._topics[topic]
        sequence[0] += 1
        self.ros.put(key, payload, ros2.attachment(sequence[0], stamp_ns, gid))
        if self.bag is not None:
            self.bag.write(topic, payload, stamp_ns, sequence[0])


class Bridge:
    """Run-side: the Steps, actions and statuses of one run, exported once each."""

    def __init__(self, bus: Bus, run_id: str, cfg: ExperimentConfig, export: Export) -> None:
        self.bus = bus
        self.run_id = run_id
        self.export = export
        self.topics = ros2.robot_topics([slot.robot_id for slot in cfg.robots])
        self._seen: set[tuple[str, str, int, int]] = set()  # (kind, robot, round, tick)
        self.exported = {"pose": 0, "cmd_vel": 0, "status": 0}
        for pose, cmd_vel in self.topics.values():
            export.add(pose, ros2.POSE_STAMPED)
            export.add(cmd_vel, ros2.TWIST)
        export.add(ros2.STATUS_TOPIC, ros2.STRING)

    def _first(self, kind: str, key: str, round_index: int, tick: int) -> str | None:
        """The robot of a per-robot key, the first time (kind, robot, round, tick) is seen."""
        rid = keys.robot_of(key)
        if rid not in self.topics:
            self.bus.stats.rejections.note(key, "unknown_robot", f"ros2 bridge: {kind} of {rid}")
            return None
        seen = (kind, rid, round_index, tick)
        if seen in self._seen:
            return None
        self._seen.add(seen)
        return rid

    async def _on_step(self, key: str, step: m.Step) -> None:
        obs = step.observation
        if obs is None:  # a terminal robot's acknowledgement request: no new pose
            return
        rid = self._first("pose", key, step.round, step.tick)
        if rid is not None:
            stamp = time.time_ns()
            self.export.publish(
                self.topics[rid][0], encode.pose_stamped(obs.x, obs.y, obs.heading, stamp), stamp
            )
            self.exported["pose"] += 1

    async def _on_action(self, key: str, action: m.ActionMsg) -> None:
        if action.turn_deg is None or action.forward is None:  # an acknowledgement
            return
        rid = self._first("cmd_vel", key, action.round, action.tick)
        if rid is not None:
            stamp = time.time_ns()
            self.export.publish(self.topics[rid][1], encode.twist(action.turn_deg, action.forward), stamp)
            self.exported["cmd_vel"] += 1

    def status(self, status: m.RunStatus) -> None:
        text = json.dumps({"run_id": self.run_id, "phase": status.phase, "round": status.round,
                           "message": status.message})  # fmt: skip
        stamp = time.time_ns()
        self.export.publish(ros2.STATUS_TOPIC, encode.string(text), stamp)
        self.exported["status"] += 1

    async def run(self, inbox: Subscription) -> str:
        """Export what `inbox` (from `subscribe_exported`) holds and receives until the world ends
        the run; returns its final phase."""
        rid = self.run_id
        end = runtime.WorldEnd(self.bus, rid)

        async def on_status(key: str, status: m.RunStatus) -> str | None:
            self.status(status)
            return await end.status(key, status)

        dispatch = Dispatch[str](SERVICE, self.bus.stats.rejections)
        dispatch.on(m.Step, self._on_step).on(m.ActionMsg, self._on_action).on(m.RunStatus, on_status)
        try:
            return await runtime.serve_until_end(dispatch.run(inbox), end)
        finally:
            inbox.close()


def subscribe_exported(bus: Bus, run_id: str) -> Subscription:
    """What the bridge exports: every robot's Steps and actions, and the world's status."""
    return bus.subscribe(
        keys.robot_step_all(run_id), keys.robot_action_all(run_id), keys.world_status(run_id)
    )


# -- the process: `python -m services.ros2_bridge` --------------------------------------------
async def _until_sigterm(work: asyncio.Future[str]) -> str:
    """`work`'s phase, or "stopped" on SIGTERM (the launcher's stop): `work` is cancelled, so the
    MCAP is closed whole either way."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    waiter = asyncio.ensure_future(stop.wait())
    both: set[asyncio.Future[Any]] = {work, waiter}
    try:
        done, _ = await asyncio.wait(both, return_when=asyncio.FIRST_COMPLETED)
        return work.result() if work in done else "stopped"
    finally:
        loop.remove_signal_handler(signal.SIGTERM)
        for task in (work, waiter):
            task.cancel()
        await asyncio.gather(work, waiter, return_exceptions=True)


def serve(run_id: str, connect: list[str], domain: int, bag_path: Path | None) -> int:
    async def body(bus: Bus) -> int:
        # subscribed before the configuration is asked for: the first ticks wait here meanwhile
        samples = subscribe_exported(bus, run_id)
        # the launcher starts the world only once this file says so: the bridge sees round 1, tick 0
        write_ready_file(os.environ.get(READY_FILE_ENV), subscribed=run_id)
        cfg, _ = await runtime.fetch_config(bus, run_id, runtime.instance_name())
        ros = await RosSession.connect(connect)
        bag: encode.RosBag | None = None
        try:
            bag = encode.RosBag(bag_path) if bag_path is not None else None
            bridge = Bridge(bus, run_id, cfg, Export(ros, domain, bag))
            where = f", bag {bag.path}" if bag else ""
            log.info("ros2 bridge of run %s up: domain %d, node %s, zid %s, %d robots%s", run_id, domain,
                     ros2.NODE_NAME, ros.zid, len(cfg.robots), where)  # fmt: skip
            health.mark_up()
            work = asyncio.ensure_future(runtime.until_world_gone(bus, run_id, SERVICE, bridge.run(samples)))
            phase = await _until_sigterm(work)
            log.info("ros2 bridge exported %s", ", ".join(f"{n} {k}" for k, n in bridge.exported.items()))
        finally:
            if bag is not None:
                bag.close()
                log.info("ros2 bag %s: %d messages", bag.path, bag.count)
            await ros.close()
        if phase == "stopped":
            return runtime.stopped_exit_code()
        return runtime.finished(SERVICE, run_id, phase)

    return runtime.run_on_bus(connect, body, run_id, SERVICE)


def _domain(ctx: click.Context, param: click.Parameter, value: int) -> int:
    try:
        return ros2.check_domain(value, "--domain-id")
    except ValueError as exc:
        raise click.BadParameter(str(exc), param=param) from None


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@click.option("--domain-id", envvar="ROS_DOMAIN_ID", type=int, default=0, show_default=True, callback=_domain,
              help=f"ROS 2 domain id, 0-{ros2.DOMAIN_MAX} [ROS_DOMAIN_ID].")  # fmt: skip
@click.option("--bag", "bag_path", envvar="CROSSLLM_ROS2_BAG", default=None,
              type=click.Path(path_type=Path, dir_okay=False),
              help="Also write the exported topics to this rosbag2-compatible MCAP"
              " [CROSSLLM_ROS2_BAG].")  # fmt: skip
@runtime.log_option
def main(run_id: str, connect: str, domain_id: int, bag_path: Path | None, log_level: str) -> None:
    """The ROS 2 bridge: the run's robots as ROS 2 topics over rmw_zenoh (read-only)."""
    runtime.setup_logging(log_level)
    sys.exit(serve(run_id, runtime.endpoints(connect), domain_id, bag_path))
