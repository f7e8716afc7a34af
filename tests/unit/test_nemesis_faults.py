"""The nemesis' network and edge faults without processes: the proxy's /proc parsing, the kinds
and their groups, and the edge helpers (checkpoint corruption, rejection counts, the forged board)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from contracts import messages as m
from crossllm.testing.nemesis import KINDS, Fault, RunResult, Workload, parse_kinds, run_line, table
from crossllm.testing.nemesis.edges import (
    EDGE_KINDS,
    corrupt_newest,
    forged_board,
    logged_rejections,
    rejected,
)
from crossllm.testing.nemesis.netfaults import NET_FAULTS, NET_KINDS, ZENOH_LEASE_S
from crossllm.testing.nemesis.proxy import Conn, Stall, _hex_addr, socket_inode
from crossllm.testing.nemesis.suite import run_env

# /proc/net/tcp as the kernel writes it: one listener and one established connection
TCP_TABLE = """\
  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
   0: 0100007F:1F90 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 4242 1 0
   1: 0100007F:D431 0100007F:1F90 01 00000000:00000000 00:00000000 00000000     0        0 5151 1 0
   2: 0100007F:D432 0100007F:1F90 06 00000000:00000000 03:00000ABC 00000000     0        0 0 3 0
"""


def test_hex_addr_is_proc_net_tcps_spelling() -> None:
    assert _hex_addr("127.0.0.1", 5000) == "0100007F:1388"  # little-endian address, big-endian port
    assert _hex_addr("10.1.2.3", 8080) == "0302010A:1F90"


def test_socket_inode_finds_the_connection_by_both_ends(tmp_path: Path) -> None:
    table = tmp_path / "tcp"
    table.write_text(TCP_TABLE)
    # 0xD431 = 54321: the client's port; 0x1F90 = 8080: the proxy's
    assert socket_inode(("127.0.0.1", 54321), ("127.0.0.1", 8080), table) == 5151
    assert socket_inode(("127.0.0.1", 8080), ("0.0.0.0", 0), table) == 4242
    assert socket_inode(("127.0.0.1", 54322), ("127.0.0.1", 8080), table) is None  # TIME_WAIT: inode 0
    assert socket_inode(("127.0.0.1", 1), ("127.0.0.1", 8080), table) is None
    assert socket_inode(("127.0.0.1", 1), ("127.0.0.1", 8080), tmp_path / "absent") is None


def test_a_stall_covers_all_or_its_processes_connections() -> None:
    mine, other, unknown = (
        Conn(1, ("127.0.0.1", 1), 0.0, [10]),
        Conn(2, ("127.0.0.1", 2), 0.0, [11]),
        Conn(3, ("127.0.0.1", 3), 0.0),
    )
    assert all(Stall(None, 0.0).covers(c) for c in (mine, other, unknown))
    one = Stall(frozenset({10}), 0.0)
    assert [one.covers(c) for c in (mine, other, unknown)] == [True, False, False]


def test_the_kinds_and_their_groups() -> None:
    assert NET_KINDS == (
        "delay:all",
        "partition:robot",
        "partition-long:robot",
        "partition:all",
        "reset:robot",
    )
    assert set(NET_KINDS) | set(EDGE_KINDS) <= set(KINDS) and len(KINDS) == 19
    assert NET_FAULTS["partition:robot"].hold_s < ZENOH_LEASE_S < NET_FAULTS["partition-long:robot"].hold_s
    assert parse_kinds("network") == NET_KINDS
    assert parse_kinds("edges,reset:robot") == (*EDGE_KINDS, "reset:robot")
    assert len(parse_kinds("process,network")) == 13
    assert parse_kinds("all") == KINDS
    with pytest.raises(ValueError, match="or a group: process, network, edges, all"):
        parse_kinds("partition:world")


def test_a_failed_expectation_fails_the_run_and_is_reported() -> None:
    fault = Fault(0, "stop:outside", "tick", 2, 0.1)
    result = RunResult("r", "/tmp/r", fault, fault.label(Workload()), exit_code=0, completed=True,
                       injected=True, landed="round 2 rollout")  # fmt: skip
    assert result.ok
    result.problems.append("an anonymous stop was accepted")
    result.detail = "1 replies, 1 accepting"
    assert not result.ok
    assert run_line(result).endswith("(1 replies, 1 accepting); PROBLEM: an anonymous stop was accepted")
    assert table([result]).splitlines()[2] == "stop:outside | 1 | 1 | 1 | 0 | 0 | 0 | 0 | 0 | 1 | -"


def _checkpoints(tmp_path: Path) -> Path:
    """A robot stopped after round 2's boundary: policy-0003 (round 3's policy) is the newest."""
    folder = tmp_path / "checkpoints" / "run" / "r2"
    folder.mkdir(parents=True)
    for name in ("policy-0001", "round-0001", "policy-0002", "round-0002", "policy-0003"):
        (folder / f"{name}.ckpt").write_bytes(bytes(range(10)))
    (folder / "llm-journal.jsonl").write_text("{}\n")  # not a checkpoint
    return folder


def test_corrupt_newest_truncates_or_flips_one_bit_of_the_newest_checkpoint(tmp_path: Path) -> None:
    folder = _checkpoints(tmp_path)
    said = corrupt_newest(tmp_path, "run", "r2", truncate=True)
    assert said == "checkpoints/run/r2/policy-0003.ckpt truncated to 5 of 10 bytes"
    assert (folder / "policy-0003.ckpt").read_bytes() == bytes(range(5))
    assert (folder / "round-0002.ckpt").read_bytes() == bytes(range(10))
    (folder / "policy-0003.ckpt").unlink()  # now round 2's end is the newest
    assert corrupt_newest(tmp_path, "run", "r2", truncate=False).endswith(
        "round-0002.ckpt: one bit flipped at byte 5"
    )
    assert (folder / "round-0002.ckpt").read_bytes() == bytes([0, 1, 2, 3, 4, 4, 6, 7, 8, 9])  # 5 ^ 1
    assert (folder / "policy-0002.ckpt").read_bytes() == bytes(range(10))
    with pytest.raises(FileNotFoundError, match=r"no policy-/round-NNNN\.ckpt"):
        corrupt_newest(tmp_path, "run", "r9", truncate=True)


def test_rejected_counts_one_reason_over_every_service(tmp_path: Path) -> None:
    assert rejected(tmp_path, "unsigned") == 0  # no rejections.json: nothing rejected
    doc = {"run_id": "run", "total": 6, "services": {
        "robot.r1": {"total": 3, "counts": [{"key": "board/round", "reason": "unsigned", "count": 3}]},
        "world": {"total": 3, "counts": [{"key": "board/round", "reason": "unsigned", "count": 2},
                                         {"key": "world/stop", "reason": "forged", "count": 1}]},
    }}  # fmt: skip
    (tmp_path / "rejections.json").write_text(json.dumps(doc))
    assert rejected(tmp_path, "unsigned") == 5
    assert rejected(tmp_path, "forged") == 1
    (tmp_path / "rejections.json").write_text("{not json")
    assert rejected(tmp_path, "unsigned") == 0


def test_the_forged_board_is_well_formed_and_claims_what_nobody_did() -> None:
    board = forged_board("run", ("r1", "r2", "r3"), 2)
    assert isinstance(board, m.BoardMsg) and board.round == 2
    assert [(e.slot, e.robot_id, e.round, e.success, e.finish_tick) for e in board.entries] == [
        (0, "r1", 2, True, 1), (1, "r2", 2, True, 1), (2, "r3", 2, True, 1),
    ]  # fmt: skip
    assert m.BoardMsg.model_validate_json(board.model_dump_json()) == board


def test_logged_rejections_reads_each_services_last_exit_report(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    line = "2026-12-25 00:44:36,469 crossllm.serve INFO robot.r1 rejected {} message(s) in all: {}\n"
    (logs / "robot-r1.log").write_text(
        line.format(1, "board/round unsigned x1")  # an earlier run of a restarted service: superseded
        + line.format(4, "board/round unsigned x3, world/stop forged x1")
    )
    (logs / "world.log").write_text(line.format(2, "board/round unsigned x2"))
    (logs / "board.log").write_text("nothing rejected\n")
    assert logged_rejections(tmp_path, "unsigned") == 5
    assert logged_rejections(tmp_path, "forged") == 1
    assert logged_rejections(tmp_path, "replayed") == 0


def test_a_network_faults_run_is_all_zenoh_clients_and_the_others_keep_the_default(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("ZENOH_MODE", raising=False)
    for kind in ("partition:robot", "partition-long:robot", "partition:all", "delay:all", "reset:robot"):
        env = run_env("n1", Fault(0, kind, "tick", 2))
        assert (env["ZENOH_MODE"], env["CROSSLLM_RUN_ID"]) == ("client", "n1"), kind  # through the proxy
    for fault in (None, Fault(0, "kill9:robot", "tick", 2), Fault(0, "restart:router", "tick", 2)):
        assert "ZENOH_MODE" not in run_env("n1", fault)  # peers, as a user's run
