"""The RIHS01 type hashes shared/ros2.py puts in every key and token, recomputed (REP-2011: sha256
of the type description's canonical JSON) by rosbags from its own copies of the ROS 2 message
definitions, for Kilted (the distribution we follow) and Jazzy; and once more from the `ros2msg`
schema text the bridge writes into ros2.mcap, so that text is the real definition too. The
expected values are written out here by hand from where they were published: a wrong constant, a
definition that changed in a distribution, or a schema that drifted fails this test."""

from __future__ import annotations

import pytest

pytest.importorskip("rosbags", reason="rosbags is not installed (the ros2 extra: make install-ros2)")
pytest.importorskip("mcap", reason="mcap is not installed (the ros2 extra: make install-ros2)")

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from services.ros2_bridge.encode import message_definition
from shared import ros2

PUBLISHED = {
    # rmw_zenoh docs/design.md, its key expression examples (`chatter`)
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    # what `ros2 topic info /cmd_vel --verbose` prints on a ROS 2 machine
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    # rosidl-generated bindings of geometry_msgs (PoseStamped's TYPE_HASH)
    "geometry_msgs/msg/PoseStamped": (
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    ),
}
OURS = [ros2.STRING, ros2.TWIST, ros2.POSE_STAMPED]


def test_the_constants_are_the_published_hashes() -> None:
    assert {t.name: t.hash for t in OURS} == PUBLISHED


@pytest.mark.parametrize("store", [Stores.ROS2_KILTED, Stores.ROS2_JAZZY])
@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_rosbags_recomputes_each_hash(store: Stores, name: str) -> None:
    assert get_typestore(store).hash_rihs01(name) == PUBLISHED[name]


@pytest.mark.parametrize("ros_type", OURS, ids=lambda t: t.name)
def test_the_bag_schema_text_hashes_to_the_same(ros_type: ros2.RosType) -> None:
    """Parse the schema text the bag carries (the type and its dependencies, `===` separated)
    into an empty type store and hash it there."""
    text = message_definition(ros_type)
    parts = text.split("=" * 80 + "\n")
    store = get_typestore(Stores.EMPTY)
    types = get_types_from_msg(parts[0], ros_type.name)
    for part in parts[1:]:
        head, _, body = part.partition("\n")
        assert head.startswith("MSG: "), head
        package, short = head.removeprefix("MSG: ").split("/")
        types.update(get_types_from_msg(body, f"{package}/msg/{short}"))
    store.register(types)
    assert store.hash_rihs01(ros_type.name) == PUBLISHED[ros_type.name]
