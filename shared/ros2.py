"""ROS 2 over rmw_zenoh, the pure part: key expressions, liveliness tokens, the publication
attachment and the pose and motion conventions (no CDR, no Zenoh: services/ros2_bridge does those).

The format is rmw_zenoh's as its docs/design.md states it for ROS 2 **Kilted** (rmw_zenoh_cpp on
zenoh-cpp 1.x). rmw_zenoh's first releases wrote the attachment as named fields (the strings
"sequence_number", "source_timestamp", "source_gid" before each value) and a backport replaced
that with the positional layout below, so an rmw_zenoh of before the change cannot read ours:

    data key     <domain_id>/<fully qualified topic, outer '/' stripped>/<DDS type name>/<type hash>
    node token   @ros2_lv/<domain_id>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node name>
    entity token @ros2_lv/<domain_id>/<zid>/<node_id>/<entity_id>/MP/<enclave>/<namespace>/<node name>/
                 <mangled topic>/<DDS type name>/<type hash>/<qos>
    attachment   int64 sequence number (LE), int64 source timestamp ns since the epoch (LE),
                 the GID length as one byte (16), the 16-byte GID

Mangling replaces every '/' with '%' (an empty enclave or namespace becomes '%'). The QoS chunk
is rmw_zenoh's `qos_to_keyexpr`: each field left empty where it equals rmw_zenoh's default
(reliable, volatile, keep-last, depth 42, infinite durations, automatic liveliness), so a
reliable volatile keep-last-10 publisher is `::,10:,:,:,,` (the design doc's listener example).

Conventions (docs/ros2.md): NetLogo's heading is degrees clockwise from north (+y); ROS's yaw is
counter-clockwise from +x, so yaw = 90 deg - heading. One patch is one metre and one tick one
nominal second: Twist's linear.x is the commanded forward distance a tick, angular.z the commanded
turn a tick in rad (the world's turn_deg is + clockwise, ROS's angular.z + counter-clockwise).
"""

from __future__ import annotations

import hashlib
import math
import re
import struct
from dataclasses import dataclass

DISTRIBUTION = "kilted"
"""The ROS 2 distribution whose rmw_zenoh format (and message definitions) this follows."""
DOMAIN_MAX = 232  # ROS_DOMAIN_ID 0..232: the range ROS 2 documents as safe on every platform
FRAME = "world"
NODE_NAME = "crossllm_bridge"
STATUS_TOPIC = "/crossllm/status"
LIVELINESS_ROOT = "@ros2_lv"
GID_SIZE = 16


@dataclass(frozen=True)
class RosType:
    """A ROS 2 message type: its `pkg/msg/Name`, its DDS name on the wire and its RIHS01 hash."""

    name: str
    hash: str

    @property
    def dds_name(self) -> str:
        """`geometry_msgs/msg/Twist` -> `geometry_msgs::msg::dds_::Twist_` (rmw_zenoh's key chunk)."""
        package, kind, short = self.name.split("/")
        return f"{package}::{kind}::dds_::{short}_"


# RIHS01 type hashes (REP-2011: sha256 of the type description's canonical JSON), the same for
# these three types in Jazzy and Kilted. Where they were checked: std_msgs/String is the value in
# rmw_zenoh's docs/design.md key examples; Twist the one `ros2 topic info --verbose` prints for
# /cmd_vel; PoseStamped the one rosidl-generated bindings carry. tests/contract/test_ros2_types.py
# recomputes all three from the message definitions.
POSE_STAMPED = RosType(
    "geometry_msgs/msg/PoseStamped", "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
)
TWIST = RosType(
    "geometry_msgs/msg/Twist", "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
)
STRING = RosType(
    "std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
)


@dataclass(frozen=True)
class Qos:
    """The QoS fields rmw_zenoh encodes in a token (durations are left at their infinite default)."""

    reliability: int = 1  # RMW_QOS_POLICY_RELIABILITY_RELIABLE
    durability: int = 2  # RMW_QOS_POLICY_DURABILITY_VOLATILE
    history: int = 1  # RMW_QOS_POLICY_HISTORY_KEEP_LAST
    depth: int = 10


_QOS_DEFAULT = Qos(depth=42)  # rmw_zenoh's QoS::default_qos(): RMW_ZENOH_DEFAULT_HISTORY_DEPTH 42
_ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def check_domain(domain: int, where: str = "--ros-domain-id") -> int:
    if not 0 <= domain <= DOMAIN_MAX:
        raise ValueError(f"{where}: a ROS 2 domain id is 0-{DOMAIN_MAX}, got {domain}")
    return domain


def ros_name(robot_id: str) -> str:
    """A robot id as a ROS 2 name token: '-' becomes '_', a leading digit gets `robot_` before it
    (ROS names are letters, digits and '_', not starting with a digit)."""
    name = robot_id.replace("-", "_")
    if name[:1].isdigit():
        name = f"robot_{name}"
    if not _ROS_TOKEN.fullmatch(name):
        raise ValueError(f"robot id {robot_id!r} has no ROS 2 name (letters, digits, '_', '-' only)")
    return name


def robot_topics(robot_ids: list[str]) -> dict[str, tuple[str, str]]:
    """robot id -> (its pose topic, its cmd_vel topic); ValueError if two robots map to one name."""
    topics: dict[str, tuple[str, str]] = {}
    seen: dict[str, str] = {}
    for rid in robot_ids:
        name = ros_name(rid)
        if name in seen:
            raise ValueError(f"robots {seen[name]!r} and {rid!r} have one ROS 2 name, {name!r}")
        seen[name] = rid
        topics[rid] = (f"/{name}/pose", f"/{name}/cmd_vel")
    return topics


def mangle(name: str) -> str:
    """rmw_zenoh's mangle_name: every '/' becomes '%'; an empty name is '%'."""
    return name.replace("/", "%") if name else "%"


def data_key(domain: int, topic: str, ros_type: RosType) -> str:
    """The key expression a ROS 2 publisher of `topic` puts its samples on."""
    return f"{domain}/{topic.strip('/')}/{ros_type.dds_name}/{ros_type.hash}"


def qos_chunk(qos: Qos) -> str:
    """rmw_zenoh's qos_to_keyexpr: `rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:liv,lease_s,lease_ns`,
    a field empty where it is rmw_zenoh's default (the durations always are, here)."""

    def differs(value: int, default: int) -> str:
        return "" if value == default else str(value)

    d = _QOS_DEFAULT
    return (
        f"{differs(qos.reliability, d.reliability)}:{differs(qos.durability, d.durability)}:"
        f"{differs(qos.history, d.history)},{differs(qos.depth, d.depth)}:,:,:,,"
    )


@dataclass(frozen=True)
class Node:
    """One ROS 2 node of a Zenoh session (a context): what every token of its entities names."""

    domain: int
    zid: str
    node_id: int = 0
    name: str = NODE_NAME
    namespace: str = "/"
    enclave: str = "/"

    def _head(self, entity_id: int, kind: str) -> str:
        return (
            f"{LIVELINESS_ROOT}/{self.domain}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
            f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.name)}"
        )

    def node_token(self) -> str:
        return self._head(self.node_id, "NN")

    def publisher_token(self, entity_id: int, topic: str, ros_type: RosType, qos: Qos = Qos()) -> str:
        return (
            f"{self._head(entity_id, 'MP')}/{mangle(topic)}/{ros_type.dds_name}/{ros_type.hash}/"
            f"{qos_chunk(qos)}"
        )


def gid_of(token: str) -> bytes:
    """A publisher's 16-byte GID from its liveliness token. rmw_zenoh hashes the token with
    XXH3-128; any hash unique per entity serves (a subscriber only compares GIDs), so this one
    uses the standard library's sha256 (its first 16 bytes)."""
    return hashlib.sha256(token.encode()).digest()[:GID_SIZE]


def attachment(sequence: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment of one publication: what zenoh-cpp's ext serializer writes for
    (int64, int64, 16 bytes): two little-endian int64 and the GID with its length (LEB128: 0x10)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(gid)}")
    if sequence < 1:
        raise ValueError(f"rmw_zenoh sequence numbers start at 1, got {sequence}")
    return struct.pack("<qqB", sequence, timestamp_ns, GID_SIZE) + gid


def parse_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """(sequence, timestamp ns, gid) of an attachment; ValueError when it is not 33 bytes of that."""
    if len(raw) != 17 + GID_SIZE or raw[16] != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment (33 bytes, GID length 16): {raw.hex()}")
    sequence, stamp = struct.unpack_from("<qq", raw)
    return sequence, stamp, bytes(raw[17:])


def yaw_of(heading_deg: float) -> float:
    """ROS yaw (rad, counter-clockwise from +x, in (-pi, pi]) of a NetLogo heading (degrees
    clockwise from north)."""
    yaw = (90.0 - heading_deg) % 360.0
    if yaw > 180.0:
        yaw -= 360.0
    return math.radians(yaw)


def quaternion_of(heading_deg: float) -> tuple[float, float, float, float]:
    """The orientation (x, y, z, w) of a heading: a rotation by its yaw about +z."""
    half = yaw_of(heading_deg) / 2.0
    return (0.0, 0.0, math.sin(half), math.cos(half))


def twist_of(turn_deg: float, forward: float) -> tuple[float, float]:
    """(linear.x, angular.z) of a commanded motion: patches (m) a tick, rad a tick (+ = left)."""
    return forward, 0.0 - math.radians(turn_deg)  # 0.0 - : no -0.0 for a straight move
