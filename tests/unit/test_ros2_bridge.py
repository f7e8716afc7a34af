"""The ROS 2 bridge's run side without Zenoh: what it exports for Steps, actions and statuses (once
per robot, round and tick; nothing for acknowledgements), in which order its tokens come up, the
launcher's topology with --ros2, and the MCAP file naming. The expected keys and tokens are
written out by hand (docs/ros2.md)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
from pathlib import Path

import pytest

pytest.importorskip("rosbags", reason="rosbags is not installed (the ros2 extra: make install-ros2)")
pytest.importorskip("mcap", reason="mcap is not installed (the ros2 extra: make install-ros2)")

from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from contracts import keys
from contracts import messages as m
from crossllm.launch.topology import Ros2Export, topology
from services.bus.memory import MemoryBus, MemoryHub
from services.ros2_bridge.encode import RosBag, free_bag_path
from services.ros2_bridge.service import Bridge, Export, _until_sigterm
from shared.config import resolve_config

RUN = "run1"
POSE_KEY = (
    "3/r1/pose/geometry_msgs::msg::dds_::PoseStamped_/"
    "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
)
TWIST_KEY = (
    "3/r1/cmd_vel/geometry_msgs::msg::dds_::Twist_/"
    "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
)
STATUS_KEY = (
    "3/crossllm/status/std_msgs::msg::dds_::String_/"
    "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
)
STORE = get_typestore(Stores.ROS2_KILTED)


class FakeRos:
    """A RosSession that records instead of publishing."""

    zid = "abc123"

    def __init__(self) -> None:
        self.tokens: list[str] = []
        self.declared: list[str] = []
        self.puts: list[tuple[str, bytes, bytes]] = []

    def token(self, key: str) -> None:
        self.tokens.append(key)

    def declare(self, key: str) -> None:
        self.declared.append(key)

    def put(self, key: str, payload: bytes, attachment: bytes) -> None:
        assert key in self.declared
        self.puts.append((key, payload, attachment))


def _bridge(bag: RosBag | None = None) -> tuple[Bridge, FakeRos, MemoryBus]:
    ros, bus = FakeRos(), MemoryBus(MemoryHub())
    export = Export(ros, 3, bag)  # type: ignore[arg-type]  # the fake has what Export uses
    return Bridge(bus, RUN, resolve_config("C4"), export), ros, bus


def _step(tick: int, observation: bool = True) -> m.Step:
    obs = (
        m.ObservationMsg(x=1.5, y=-2.0, heading=90.0, distance=3.0, angle_error=0.0) if observation else None
    )
    return m.Step(round=1, tick=tick, observation=obs, previous=None)


def test_tokens_node_first_then_a_publisher_per_topic_in_roster_order() -> None:
    _, ros, _ = _bridge()
    head = "@ros2_lv/3/abc123/0"
    tail = "/::,10:,:,:,,"
    assert ros.tokens[0] == f"{head}/0/NN/%/%/crossllm_bridge"
    assert ros.tokens[1] == f"{head}/1/MP/%/%/crossllm_bridge/%r1%pose/{POSE_KEY.split('/', 3)[3]}{tail}"
    assert ros.tokens[2] == f"{head}/2/MP/%/%/crossllm_bridge/%r1%cmd_vel/{TWIST_KEY.split('/', 3)[3]}{tail}"
    assert (
        ros.tokens[7]
        == f"{head}/7/MP/%/%/crossllm_bridge/%crossllm%status/{STATUS_KEY.split('/', 3)[3]}{tail}"
    )
    assert len(ros.tokens) == 8 and len(ros.declared) == 7 and POSE_KEY in ros.declared


async def test_a_step_once_per_robot_round_and_tick_and_no_pose_for_an_acknowledgement() -> None:
    bridge, ros, _ = _bridge()
    key = keys.robot_step(RUN, "r1")
    await bridge._on_step(key, _step(0))
    await bridge._on_step(key, _step(0))  # the world re-sent it
    await bridge._on_step(key, _step(1, observation=False))  # a terminal robot: nothing to show
    await bridge._on_step(key, _step(2))
    assert [k for k, _, _ in ros.puts] == [POSE_KEY, POSE_KEY]
    assert [a[:8] for _, _, a in ros.puts] == [(1).to_bytes(8, "little"), (2).to_bytes(8, "little")]
    pose = STORE.deserialize_cdr(ros.puts[0][1], "geometry_msgs/msg/PoseStamped")
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.orientation.w) == (1.5, -2.0, 1.0)


async def test_actions_once_and_no_twist_for_an_acknowledgement() -> None:
    bridge, ros, _ = _bridge()
    key = keys.robot_action(RUN, "r1")
    act = m.ActionMsg(round=1, tick=0, action="TURN_AND_FORWARD", turn_deg=-45.0, forward=2.0)
    await bridge._on_action(key, act)
    await bridge._on_action(key, act)
    await bridge._on_action(key, m.ActionMsg(round=1, tick=1, action=None, turn_deg=None, forward=None))
    assert [k for k, _, _ in ros.puts] == [TWIST_KEY]
    twist = STORE.deserialize_cdr(ros.puts[0][1], "geometry_msgs/msg/Twist")
    assert twist.linear.x == 2.0 and twist.angular.z == pytest.approx(0.7853981633974483)  # left: +


async def test_a_robot_outside_the_roster_is_counted_not_exported() -> None:
    bridge, ros, bus = _bridge()
    await bridge._on_step(keys.robot_step(RUN, "r9"), _step(0))
    assert ros.puts == [] and bus.stats.rejections.total == 1


def test_status_is_json_and_the_bag_holds_what_went_out(tmp_path: Path) -> None:
    bag = RosBag(tmp_path / "ros2.mcap")
    bridge, ros, _ = _bridge(bag)
    bridge.status(m.RunStatus(phase="running", round=2, message="x"))
    bag.close()
    ((key, payload, _),) = ros.puts
    assert key == STATUS_KEY
    text = STORE.deserialize_cdr(payload, "std_msgs/msg/String").data
    assert json.loads(text) == {"run_id": RUN, "phase": "running", "round": 2, "message": "x"}
    with Reader(tmp_path / "ros2.mcap") as reader:
        assert [(c.topic, bytes(raw)) for c, _, raw in reader.messages()] == [("/crossllm/status", payload)]


def test_a_restarted_bridge_never_overwrites_its_bag(tmp_path: Path) -> None:
    first = tmp_path / "ros2.mcap"
    assert free_bag_path(first) == first
    first.write_bytes(b"earlier")
    assert free_bag_path(first) == tmp_path / "ros2.2.mcap"
    (tmp_path / "ros2.2.mcap").write_bytes(b"")
    assert free_bag_path(first) == tmp_path / "ros2.3.mcap"


def test_topology_adds_the_bridge_only_with_ros2(tmp_path: Path) -> None:
    cfg = resolve_config("C4")
    args = (cfg, RUN, tmp_path / "world.json", tmp_path / "run", "tcp/127.0.0.1:7447", None)
    assert "ros2-bridge" not in [s.name for s in topology(*args)]
    names = [s.name for s in topology(*args, ros2=Ros2Export(5, record=True))]
    assert names[0] == "ros2-bridge"  # first, waited for (subscribed) before the world: every tick is seen
    names = [s.name for s in topology(*args, ros2=Ros2Export(5), record=True)]
    assert names[:3] == ["recorder", "ros2-bridge", "board"]
    bridge = next(s for s in topology(*args, ros2=Ros2Export(5, record=True)) if s.name == "ros2-bridge")
    assert (bridge.name, bridge.args) == ("ros2-bridge", ["ros2-bridge"])
    assert bridge.env["ROS_DOMAIN_ID"] == "5" and bridge.env["CROSSLLM_RUN_ID"] == RUN
    assert bridge.env["CROSSLLM_ROS2_BAG"] == str(tmp_path / "run" / "ros2.mcap")
    plain = next(s for s in topology(*args, ros2=Ros2Export(0)) if s.name == "ros2-bridge")
    assert "CROSSLLM_ROS2_BAG" not in plain.env


async def test_sigterm_cancels_the_work_and_says_stopped() -> None:
    """The launcher's stop ladder sends SIGTERM: the bridge's work is cancelled (its finally
    blocks close the bag) instead of the process dying with the bag unfinished."""
    cancelled = asyncio.Event()

    async def forever() -> str:
        try:
            await asyncio.sleep(3600)
        except asyncio.CancelledError:
            cancelled.set()
            raise
        return "done"

    work = asyncio.ensure_future(forever())
    asyncio.get_running_loop().call_later(0.05, os.kill, os.getpid(), signal.SIGTERM)
    assert await asyncio.wait_for(_until_sigterm(work), 5) == "stopped"
    assert cancelled.is_set() and work.cancelled()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is gone again
