"""shared/ros2.py against rmw_zenoh's documented format (docs/design.md, liveliness_utils.cpp),
and the CLI's refusals for --ros2. Every expected key, token and byte string here is written out
by hand from those sources, not produced by the code under test."""

from __future__ import annotations

import math

import pytest
from click.testing import CliRunner

from crossllm.cli.run import run
from shared import ros2

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
ZID = "aac3178e146ba6f1fc6e6a4085e77f21"  # the design doc's listener session


def test_dds_type_names() -> None:
    assert ros2.STRING.dds_name == "std_msgs::msg::dds_::String_"
    assert ros2.POSE_STAMPED.dds_name == "geometry_msgs::msg::dds_::PoseStamped_"
    assert ros2.TWIST.dds_name == "geometry_msgs::msg::dds_::Twist_"


def test_data_keys_are_the_design_docs() -> None:
    # design.md: `chatter` on domain 0, and under the /robot1 namespace
    chatter = ros2.RosType("std_msgs/msg/String", STRING_HASH)
    assert ros2.data_key(0, "/chatter", chatter) == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert (
        ros2.data_key(0, "/robot1/chatter", chatter)
        == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    )
    assert (
        ros2.data_key(7, "/r1/pose", ros2.POSE_STAMPED)
        == f"7/r1/pose/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
    )
    assert (
        ros2.data_key(232, "/r2/cmd_vel/", ros2.TWIST)
        == f"232/r2/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}"
    )


def test_mangling() -> None:
    assert ros2.mangle("/chatter") == "%chatter"
    assert ros2.mangle("/r1/cmd_vel") == "%r1%cmd_vel"
    assert ros2.mangle("/") == "%"
    assert ros2.mangle("") == "%"


def test_qos_chunks_are_the_design_docs() -> None:
    assert ros2.qos_chunk(ros2.Qos(depth=10)) == "::,10:,:,:,,"  # the listener's subscription
    assert ros2.qos_chunk(ros2.Qos(depth=7)) == "::,7:,:,:,,"  # the talker's publisher
    assert ros2.qos_chunk(ros2.Qos(depth=42)) == "::,:,:,:,,"  # every field rmw_zenoh's default
    assert ros2.qos_chunk(ros2.Qos(reliability=2, durability=1, depth=1)) == "2:1:,1:,:,:,,"


def test_tokens_are_the_design_docs() -> None:
    listener = ros2.Node(domain=2, zid=ZID, node_id=0, name="listener")
    assert listener.node_token() == f"@ros2_lv/2/{ZID}/0/0/NN/%/%/listener"
    chatter = ros2.RosType("std_msgs/msg/String", STRING_HASH)
    # the design doc's example is the subscription (MS) of entity 10; ours are publishers (MP)
    assert listener.publisher_token(10, "/chatter", chatter) == (
        f"@ros2_lv/2/{ZID}/0/10/MP/%/%/listener/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,"
    )
    bridge = ros2.Node(domain=0, zid="f766fbe1")
    assert bridge.publisher_token(3, "/r2/pose", ros2.POSE_STAMPED) == (
        "@ros2_lv/0/f766fbe1/0/3/MP/%/%/crossllm_bridge/%r2%pose/geometry_msgs::msg::dds_::PoseStamped_/"
        f"{POSE_HASH}/::,10:,:,:,,"
    )


def test_attachment_bytes() -> None:
    gid = bytes(range(16))
    raw = ros2.attachment(1, 1_700_000_000_000_000_000, gid)
    # 8 bytes LE sequence, 8 bytes LE ns timestamp, 1 byte GID length, 16 bytes GID (design.md)
    assert raw.hex() == "010000000000000000002a36fe9c971710000102030405060708090a0b0c0d0e0f"
    assert ros2.parse_attachment(raw) == (1, 1_700_000_000_000_000_000, gid)
    with pytest.raises(ValueError, match="16 bytes"):
        ros2.attachment(1, 0, bytes(24))
    with pytest.raises(ValueError, match="start at 1"):
        ros2.attachment(0, 0, gid)
    with pytest.raises(ValueError, match="33 bytes"):
        ros2.parse_attachment(raw[:-1])


def test_gid_is_16_bytes_per_token() -> None:
    a, b = ros2.gid_of("@ros2_lv/0/z/0/1/MP/x"), ros2.gid_of("@ros2_lv/0/z/0/2/MP/x")
    assert len(a) == len(b) == 16 and a != b


@pytest.mark.parametrize(
    ("heading", "z", "w"),
    [
        (0.0, math.sqrt(0.5), math.sqrt(0.5)),  # north = +y: yaw +90 deg
        (90.0, 0.0, 1.0),  # east = +x: yaw 0
        (180.0, -math.sqrt(0.5), math.sqrt(0.5)),  # south: yaw -90 deg
        (270.0, 1.0, 0.0),  # west: yaw 180 deg
        (45.0, math.sin(math.radians(22.5)), math.cos(math.radians(22.5))),  # north-east: yaw 45 deg
        (315.0, math.sin(math.radians(67.5)), math.cos(math.radians(67.5))),  # north-west: yaw 135 deg
    ],
)
def test_quaternion_of_heading(heading: float, z: float, w: float) -> None:
    qx, qy, qz, qw = ros2.quaternion_of(heading)
    assert (qx, qy) == (0.0, 0.0)
    assert qz == pytest.approx(z, abs=1e-12) and qw == pytest.approx(w, abs=1e-12)


def test_twist_of_motion() -> None:
    assert ros2.twist_of(0.0, 2.5) == (2.5, 0.0)
    linear, angular = ros2.twist_of(90.0, 1.0)  # a right (clockwise) turn is negative yaw rate
    assert linear == 1.0 and angular == pytest.approx(-math.pi / 2)
    assert ros2.twist_of(-30.0, 0.0)[1] == pytest.approx(math.pi / 6)
    assert math.copysign(1.0, ros2.twist_of(0.0, 1.0)[1]) == 1.0  # no -0.0


def test_robot_names() -> None:
    assert ros2.robot_topics(["r1", "robot-2", "3"]) == {
        "r1": ("/r1/pose", "/r1/cmd_vel"),
        "robot-2": ("/robot_2/pose", "/robot_2/cmd_vel"),
        "3": ("/robot_3/pose", "/robot_3/cmd_vel"),
    }
    with pytest.raises(ValueError, match="one ROS 2 name, 'a_b'"):
        ros2.robot_topics(["a-b", "a_b"])


def test_domain_range() -> None:
    assert ros2.check_domain(0) == 0 and ros2.check_domain(232) == 232
    with pytest.raises(ValueError, match="0-232, got 233"):
        ros2.check_domain(233)
    with pytest.raises(ValueError, match="0-232, got -1"):
        ros2.check_domain(-1)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--ros2", "--in-process"], "--in-process has none"),
        (["--ros2", "--ros-domain-id", "233"], "a ROS 2 domain id is 0-232, got 233"),
        (["--record"], "give --ros2 with it"),
    ],
)
def test_run_refuses_what_ros2_cannot_do(args: list[str], message: str) -> None:
    result = CliRunner().invoke(run, ["--config", "C4", "--rounds", "1", *args])
    assert result.exit_code == 2, result.output
    assert message in result.output


def test_run_reads_the_domain_from_ros_domain_id() -> None:
    result = CliRunner().invoke(run, ["--config", "C4", "--ros2"], env={"ROS_DOMAIN_ID": "300"})
    assert result.exit_code == 2, result.output
    assert "--ros-domain-id (or ROS_DOMAIN_ID): a ROS 2 domain id is 0-232, got 300" in result.output
