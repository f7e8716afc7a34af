"""`crossllm run --ros2 --record` for real, seen from outside as a ROS 2 machine on the router
would see it (no ROS 2 here): a plain Zenoh session subscribed to the domain's keys and to
`@ros2_lv/**`, every payload decoded with rosbags' CDR, the keys, type hashes, tokens and
attachments checked against rmw_zenoh's docs/design.md (the expected strings are written out
here, not built with shared/ros2.py), the poses and motions against ticks.csv, and ros2.mcap read
back with rosbags' reader and checked with the mcap library."""

from __future__ import annotations

import collections
import csv
import json
import math
import re
import struct
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("rosbags", reason="rosbags is not installed (the ros2 extra: make install-ros2)")
pytest.importorskip("mcap", reason="mcap is not installed (the ros2 extra: make install-ros2)")

from mcap.reader import make_reader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from tests.helpers import raw_capture, run_cli, wait_for

DOMAIN = 7
ROBOTS = ("r1", "r2", "r3")  # C4's roster
POSE = "geometry_msgs::msg::dds_::PoseStamped_"
TWIST = "geometry_msgs::msg::dds_::Twist_"
STRING = "std_msgs::msg::dds_::String_"
HASHES = {
    POSE: "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    TWIST: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    STRING: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}
MSGTYPE = {
    POSE: "geometry_msgs/msg/PoseStamped",
    TWIST: "geometry_msgs/msg/Twist",
    STRING: "std_msgs/msg/String",
}
TOPICS = (
    {f"/{r}/pose": POSE for r in ROBOTS}
    | {f"/{r}/cmd_vel": TWIST for r in ROBOTS}
    | {"/crossllm/status": STRING}
)
KEYS = {f"{DOMAIN}{topic}/{dds}/{HASHES[dds]}": topic for topic, dds in TOPICS.items()}
NODE_TOKEN = re.compile(rf"@ros2_lv/{DOMAIN}/(?P<zid>[0-9a-f]+)/(?P<nid>\d+)/(?P=nid)/NN/%/%/crossllm_bridge")
PUB_TOKEN = re.compile(
    rf"@ros2_lv/{DOMAIN}/(?P<zid>[0-9a-f]+)/(?P<nid>\d+)/(?P<eid>\d+)/MP/%/%/crossllm_bridge/"
    r"(?P<topic>[^/]+)/(?P<type>[^/]+)/(?P<hash>[^/]+)/::,10:,:,:,,"  # reliable, volatile, keep last 10
)
STORE = get_typestore(Stores.ROS2_KILTED)


def _attachment(raw: bytes | None) -> tuple[int, int, bytes]:
    """design.md: int64 LE sequence, int64 LE source timestamp (ns), GID length byte (16), GID."""
    assert raw is not None and len(raw) == 33, raw
    sequence, stamp, size = struct.unpack_from("<qqB", raw)
    assert size == 16
    return sequence, stamp, raw[17:]


def _heading(q: Any) -> float:
    """NetLogo heading (deg clockwise from north) of a yaw-only quaternion."""
    assert q.x == 0.0 and q.y == 0.0
    return (90.0 - math.degrees(2.0 * math.atan2(q.z, q.w))) % 360.0


def _same_angle(a: float, b: float) -> bool:
    return abs((a - b + 180.0) % 360.0 - 180.0) < 1e-9


def _check_tokens(tokens: list[str], gone: list[str]) -> None:
    nodes = [t for t in tokens if NODE_TOKEN.fullmatch(t)]
    pubs = [PUB_TOKEN.fullmatch(t) for t in tokens if t not in nodes]
    assert len(nodes) == 1 and all(pubs), tokens
    node = NODE_TOKEN.fullmatch(nodes[0])
    assert node is not None
    found = {(p["topic"], p["type"], p["hash"]) for p in pubs if p}
    want = {(topic.replace("/", "%"), dds, HASHES[dds]) for topic, dds in TOPICS.items()}
    assert found == want
    assert {(p["zid"], p["nid"]) for p in pubs if p} == {(node["zid"], node["nid"])}  # one context, one node
    entity_ids = [p["eid"] for p in pubs if p]
    assert len(set(entity_ids)) == len(TOPICS) and node["nid"] not in entity_ids
    assert sorted(gone) == sorted(tokens), "the bridge's tokens did not all go at its exit"


def _check_samples(
    samples: list[tuple[str, bytes, bytes | None]], started: int, ended: int
) -> dict[str, list[Any]]:
    """Keys, attachments and CDR payloads; returns topic -> its decoded messages, in order."""
    assert {key for key, _, _ in samples} == set(KEYS), "keys other than rmw_zenoh's for our topics"
    decoded: dict[str, list[Any]] = collections.defaultdict(list)
    sequences: dict[str, list[int]] = collections.defaultdict(list)
    gids: dict[str, set[bytes]] = collections.defaultdict(set)
    for key, payload, raw in samples:
        sequence, stamp, gid = _attachment(raw)
        assert started <= stamp <= ended
        msg = STORE.deserialize_cdr(payload, MSGTYPE[key.split("/")[-2]])
        if hasattr(msg, "header"):
            assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == stamp
        sequences[key].append(sequence)
        gids[key].add(gid)
        decoded[KEYS[key]].append(msg)
    for key, seqs in sequences.items():
        assert seqs == list(range(1, len(seqs) + 1)), f"{key}: sequence numbers {seqs[:5]}..."
    assert all(len(g) == 1 for g in gids.values()) and len(set().union(*gids.values())) == len(KEYS)
    return decoded


def _check_against_ticks(decoded: dict[str, list[Any]], ticks: Path, run_id: str) -> int:
    """Each robot's poses and motions are its ticks.csv rows, in (round, tick) order; the status
    ends with the run done. Returns the number of poses matched."""
    rows = collections.defaultdict(list)
    with ticks.open(newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            rows[row["robot_id"]].append(row)
    matched = 0
    for rid in ROBOTS:
        mine = sorted(rows[rid], key=lambda r: (int(r["round"]), int(r["tick"])))
        poses, twists = decoded[f"/{rid}/pose"], decoded[f"/{rid}/cmd_vel"]
        assert len(poses) == len(twists) == len(mine) > 0, (rid, len(poses), len(twists), len(mine))
        for row, pose, twist in zip(mine, poses, twists, strict=True):
            assert pose.header.frame_id == "world"
            p = pose.pose.position
            assert (p.x, p.y, p.z) == (float(row["x"]), float(row["y"]), 0.0), (
                rid,
                row["round"],
                row["tick"],
            )
            assert _same_angle(_heading(pose.pose.orientation), float(row["heading"]))
            assert twist.linear.x == float(row["forward"]) and (twist.linear.y, twist.linear.z) == (0.0, 0.0)
            assert math.isclose(twist.angular.z, -math.radians(float(row["turn_deg"])), abs_tol=1e-12)
            assert (twist.angular.x, twist.angular.y) == (0.0, 0.0)
            matched += 1
    statuses = [json.loads(s.data) for s in decoded["/crossllm/status"]]
    assert {s["run_id"] for s in statuses} == {run_id}
    assert statuses[-1]["phase"] == "done" and statuses[-1]["round"] == 2
    assert {1, 2} <= {s["round"] for s in statuses if s["phase"] == "running"}
    return matched


def _check_bag(path: Path, samples: list[tuple[str, bytes, bytes | None]]) -> None:
    """rosbag2's mcap layout (mcap library), then every message read back with rosbags' reader:
    the bytes of each topic are those published live, in order."""
    with path.open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "not chunked"
        assert {s.name: s.encoding for s in summary.schemas.values()} == {
            t: "ros2msg" for t in MSGTYPE.values()
        }
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == dict.fromkeys(
            TOPICS, "cdr"
        )
    live = collections.defaultdict(list)
    for key, payload, _ in samples:
        live[KEYS[key]].append(payload)
    stored = collections.defaultdict(list)
    with Reader(path) as bag:
        assert {c.topic: c.msgtype for c in bag.connections} == {t: MSGTYPE[d] for t, d in TOPICS.items()}
        for connection, _, raw in bag.messages():
            STORE.deserialize_cdr(raw, connection.msgtype)
            stored[connection.topic].append(bytes(raw))
    assert stored == live


def test_ros2_export_decodes_and_matches_ticks(tmp_path: Path, zenoh_router: str, unique_run_id: Any) -> None:
    run_id = unique_run_id("ros2")
    out = tmp_path / "run"
    started = time.time_ns()
    with raw_capture(zenoh_router, f"{DOMAIN}/**", "@ros2_lv/**") as seen:
        result = run_cli(
            "run", "--config", "C4", "--rounds", "2", "--max-ticks", "30",
            "--ros2", "--ros-domain-id", str(DOMAIN), "--record",
            "--endpoint", zenoh_router, "--run-id", run_id, "--out", str(out), "--quiet", "--no-report",
            timeout=240,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr[-3000:]
        # the bridge exits after its last put, its tokens going with its session
        wait_for(lambda: len(seen.snapshot()[2]) >= len(TOPICS) + 1, 15, "the bridge's tokens to go")
        samples, tokens, gone = seen.snapshot()
    ended = time.time_ns()
    _check_tokens(tokens, gone)
    decoded = _check_samples(samples, started, ended)
    matched = _check_against_ticks(decoded, out / "ticks.csv", run_id)
    _check_bag(out / "ros2.mcap", samples)
    print(f"ros2 decode check: {len(samples)} samples decoded, {matched} poses matched ticks.csv")
