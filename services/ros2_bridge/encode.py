"""CDR payloads of the three exported ROS 2 types, and the rosbag2-compatible MCAP of them.

The encoding is rosbags' (a pure-Python ROS 2 type system and CDR serializer, docs/libraries.md)
with the Kilted message definitions, the distribution shared/ros2.py follows. The MCAP is what
rosbag2's mcap storage writes: profile `ros2`, one schema per type in encoding `ros2msg` (the
message definition text with its dependencies, as `ros2 bag record` stores it), channels in
message encoding `cdr`, chunked and zstd-compressed, the log time of a message the time the bridge
put it on the ROS 2 side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import Writer
from rosbags.typesys import Stores, get_typestore

from shared import ros2
from shared.ros2 import RosType

STORE = get_typestore(Stores.ROS2_KILTED)
_T = STORE.types
_INFINITE = "\n    sec: 9223372036\n    nsec: 854775807"
OFFERED_QOS = (  # rosbag2's channel metadata: the publisher's QoS (reliable, volatile, keep last 10)
    "- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n"
    f"  deadline:{_INFINITE}\n  lifespan:{_INFINITE}\n  liveliness: 1\n"
    f"  liveliness_lease_duration:{_INFINITE}\n  avoid_ros_namespace_conventions: false"
)


def _time(stamp_ns: int) -> Any:
    return _T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def pose_stamped(x: float, y: float, heading: float, stamp_ns: int) -> bytes:
    """A robot's pose in the `world` frame (z = 0; orientation from the NetLogo heading)."""
    qx, qy, qz, qw = ros2.quaternion_of(heading)
    msg = _T[ros2.POSE_STAMPED.name](
        header=_T["std_msgs/msg/Header"](stamp=_time(stamp_ns), frame_id=ros2.FRAME),
        pose=_T["geometry_msgs/msg/Pose"](
            position=_T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
            orientation=_T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )
    return bytes(STORE.serialize_cdr(msg, ros2.POSE_STAMPED.name))


def twist(turn_deg: float, forward: float) -> bytes:
    """A commanded motion: linear.x the forward distance a tick, angular.z the turn a tick."""
    linear, angular = ros2.twist_of(turn_deg, forward)
    vector = _T["geometry_msgs/msg/Vector3"]
    msg = _T[ros2.TWIST.name](linear=vector(x=linear, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=angular))
    return bytes(STORE.serialize_cdr(msg, ros2.TWIST.name))


def string(text: str) -> bytes:
    return bytes(STORE.serialize_cdr(_T[ros2.STRING.name](data=text), ros2.STRING.name))


def message_definition(ros_type: RosType) -> str:
    """The `ros2msg` schema text: the type's .msg and every type it uses, rosbag2's layout."""
    text, _ = STORE.generate_msgdef(ros_type.name, ros_version=2)
    return text


def free_bag_path(path: Path) -> Path:
    """`path`, or `ros2.2.mcap`, `ros2.3.mcap`, ... when a restarted bridge finds its earlier file
    (never overwritten: what was exported stays readable)."""
    candidate, n = path, 1
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
    return candidate


class RosBag:
    """A rosbag2-compatible MCAP of the exported topics, open until `close` (which writes the
    summary and index: a file closed so is readable by rosbags and `ros2 bag`)."""

    def __init__(self, path: Path) -> None:
        self.path = free_bag_path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file)
        self._writer.start(profile="ros2", library="crossllm")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.count = 0

    def add_topic(self, topic: str, ros_type: RosType) -> None:
        if ros_type.name not in self._schemas:
            self._schemas[ros_type.name] = self._writer.register_schema(
                ros_type.name, "ros2msg", message_definition(ros_type).encode()
            )
        self._channels[topic] = self._writer.register_channel(
            topic, "cdr", self._schemas[ros_type.name],
            {"offered_qos_profiles": OFFERED_QOS, "topic_type_hash": ros_type.hash},
        )  # fmt: skip

    def write(self, topic: str, payload: bytes, stamp_ns: int, sequence: int) -> None:
        self._writer.add_message(self._channels[topic], stamp_ns, payload, stamp_ns, sequence)
        self.count += 1

    def close(self) -> None:
        if self._file.closed:
            return
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]  # mcap's writer is untyped
        finally:
            self._file.close()
