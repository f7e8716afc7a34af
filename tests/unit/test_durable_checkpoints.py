"""Durable writes and checkpoints that say when they are damaged (issue #21 item 3).

The durable write's fsyncs in their order (a recorder stands in for os.fsync); every truncation
and every single flipped bit of a checkpoint detected, as CorruptCheckpoint naming the file; and
the fallback's choice of checkpoint given a listing with damaged ones and a restore point.
"""

from __future__ import annotations

import asyncio
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

from contracts import messages as m
from services import durable
from services.bus.memory import MemoryBus, MemoryHub
from services.checkpoint import (
    MAGIC,
    MAGIC_V1,
    MAGIC_V2,
    CorruptCheckpoint,
    Saved,
    load_checkpoint,
    save_checkpoint,
)
from services.robot import RobotService
from services.robot.recovery import BAD_SUFFIX, choose_checkpoint
from services.world.state import RollBack, RunFailed, Unrecoverable, older_restore
from shared.config import resolve_config

STATE = {"weights": np.arange(40, dtype=np.float32).reshape(4, 10), "eps": 0.25, "history": [1, 2, 3]}


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return bool(np.array_equal(a["weights"], b["weights"])) and (a["eps"], a["history"]) == (
        b["eps"],
        b["history"],
    )


def test_the_durable_write_fsyncs_the_file_before_the_rename_and_the_directory_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        target = os.readlink(f"/proc/self/fd/{fd}")
        events.append(f"fsync {'dir' if os.path.isdir(target) else 'file'} {Path(target).name}")
        real_fsync(fd)

    def replace(src: str | Path, dst: str | Path) -> None:
        events.append(f"rename -> {Path(dst).name}")
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "run.json"
    durable.durable_write(target, b"{}\n")
    assert len(events) == 3
    assert events[0].startswith("fsync file .run.json.") and events[0].endswith(".tmp")
    assert events[1:] == ["rename -> run.json", f"fsync dir {tmp_path.name}"]
    assert target.read_bytes() == b"{}\n"
    assert [p.name for p in tmp_path.iterdir()] == ["run.json"]  # no temp file left behind
    assert target.stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_a_failed_durable_write_leaves_the_old_file_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "a.ckpt"
    target.write_bytes(b"old")

    def boom(fd: int) -> None:
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError):
        durable.durable_write(target, b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.ckpt"]


def test_a_checkpoint_round_trips_with_its_header(tmp_path: Path) -> None:
    path = tmp_path / "round-0003.ckpt"
    save_checkpoint(path, STATE)
    blob = path.read_bytes()
    assert blob.startswith(MAGIC) and int.from_bytes(blob[48:56], "big") == len(blob) - 56
    assert _same(load_checkpoint(path), STATE)


def test_every_truncation_at_each_eighth_of_the_file_is_detected(tmp_path: Path) -> None:
    path = tmp_path / "round-0003.ckpt"
    save_checkpoint(path, STATE)
    blob = path.read_bytes()
    for eighth in range(8):  # 0/8 (empty) .. 7/8, and one byte short
        for size in {len(blob) * eighth // 8, len(blob) - 1}:
            path.write_bytes(blob[:size])
            with pytest.raises(CorruptCheckpoint) as caught:
                load_checkpoint(path)
            assert caught.value.path == path and str(path) in str(caught.value)
            assert "truncated" in caught.value.reason, (size, caught.value.reason)


def test_a_flipped_bit_anywhere_is_detected(tmp_path: Path) -> None:
    path = tmp_path / "policy-0004.ckpt"
    save_checkpoint(path, STATE)
    blob = path.read_bytes()
    offsets = range(len(blob))  # every byte: header, JSON layout and the arrays' bytes
    reasons = set()
    for offset in offsets:
        damaged = bytearray(blob)
        damaged[offset] ^= 1 << (offset % 8)
        path.write_bytes(bytes(damaged))
        with pytest.raises(CorruptCheckpoint) as caught:
            load_checkpoint(path)
        reasons.add(caught.value.reason.split(":")[0].split(" (")[0])
    assert len(offsets) > 56 + 160 + 100  # header, 160 bytes of weights, the layout
    assert reasons == {"not a checkpoint", "SHA-256 mismatch", "truncated or extended"}


def test_a_file_that_is_not_a_checkpoint_and_a_missing_one_name_the_file(tmp_path: Path) -> None:
    junk = tmp_path / "round-0001.ckpt"
    junk.write_bytes(b"hello, this is not a checkpoint at all, but it is long enough to have a header")
    with pytest.raises(CorruptCheckpoint, match=r"round-0001\.ckpt: not a checkpoint"):
        load_checkpoint(junk)
    with pytest.raises(CorruptCheckpoint, match=r"round-0002\.ckpt: unreadable: No such file"):
        load_checkpoint(tmp_path / "round-0002.ckpt")


def _format_1_payload(state: dict[str, Any]) -> bytes:
    """The payload format 1 wrote, built here by hand: a zip of state.json and arrays.npz."""
    arrays = {"/weights": state["weights"]}
    tree = {"weights": {"__ndarray__": "/weights"}, "eps": state["eps"], "history": state["history"]}
    npz = io.BytesIO()
    np.savez(npz, *arrays.values())
    payload = io.BytesIO()
    with zipfile.ZipFile(payload, "w") as zf:
        zf.writestr("state.json", json.dumps({"tree": tree, "names": {"/weights": "arr_0"}}))
        zf.writestr("arrays.npz", npz.getvalue())
    return payload.getvalue()


def test_a_checkpoint_of_format_1_still_loads_and_so_does_a_bare_zip(tmp_path: Path) -> None:
    """Checkpoints written before format 2 (the zip of an .npz) restore: with the header of
    format 1 by its digest, without any header (a bare zip) by zip's own checks, whose damage is
    still a CorruptCheckpoint rather than a BadZipFile traceback."""
    data = _format_1_payload(STATE)
    path = tmp_path / "round-0002.ckpt"
    path.write_bytes(MAGIC_V1 + hashlib.sha256(data).digest() + len(data).to_bytes(8, "big") + data)
    assert _same(load_checkpoint(path), STATE)
    path.write_bytes(MAGIC_V1 + bytes(32) + len(data).to_bytes(8, "big") + data)
    with pytest.raises(CorruptCheckpoint, match="SHA-256 mismatch"):
        load_checkpoint(path)
    path.write_bytes(data)
    assert zipfile.is_zipfile(path)
    assert _same(load_checkpoint(path), STATE)
    path.write_bytes(data[:-30])
    with pytest.raises(CorruptCheckpoint, match=r"round-0002\.ckpt: unreadable content \("):
        load_checkpoint(path)


def test_format_3_is_the_json_layout_with_each_arrays_digest_then_each_arrays_raw_bytes(
    tmp_path: Path,
) -> None:
    """The payload byte by byte: 8-byte JSON length, the JSON (tree and each array's dtype, shape,
    offset and SHA-256; the header holds the JSON's), then the arrays as they lie in memory, in the
    tree's order; a transposed (non-contiguous) array is written in C order and comes back equal
    and writable."""
    state = {"a": np.array([1, 2], dtype="<i2"), "b": [np.arange(6, dtype="<f4").reshape(2, 3).T], "n": 7}
    path = tmp_path / "policy-0001.ckpt"
    saved = save_checkpoint(path, state)
    blob = path.read_bytes()
    assert blob[:16] == MAGIC == b"CROSSLLM-CKPT-3\n"
    payload = blob[56:]
    size = int.from_bytes(payload[:8], "big")
    assert blob[16:48] == hashlib.sha256(payload[8 : 8 + size]).digest()
    doc = json.loads(payload[8 : 8 + size])
    c_order = np.array([[0, 3], [1, 4], [2, 5]], dtype="<f4").tobytes()
    a_digest, b_digest = hashlib.sha256(b"\x01\x00\x02\x00").hexdigest(), hashlib.sha256(c_order).hexdigest()
    assert doc == {
        "tree": {"a": {"__ndarray__": "/a"}, "b": [{"__ndarray__": "/b/0"}], "n": 7},
        "arrays": {"/a": ["<i2", [2], 0, a_digest], "/b/0": ["<f4", [3, 2], 4, b_digest]},
    }
    assert payload[8 + size :] == b"\x01\x00\x02\x00" + c_order  # 4 + 24 bytes, nothing else
    assert saved == Saved(path, {"/a": a_digest, "/b/0": b_digest})
    back = load_checkpoint(path)
    assert back["n"] == 7 and back["a"].dtype == np.dtype("<i2") and back["a"].tolist() == [1, 2]
    assert back["b"][0].tolist() == [[0.0, 3.0], [1.0, 4.0], [2.0, 5.0]] and back["b"][0].flags.writeable


def test_a_checkpoint_of_format_2_still_loads_and_its_damage_is_caught(tmp_path: Path) -> None:
    weights = STATE["weights"].tobytes()
    tree = {"weights": {"__ndarray__": "/weights"}, "eps": 0.25, "history": [1, 2, 3]}
    doc = json.dumps({"tree": tree, "arrays": {"/weights": ["<f4", [4, 10], 0]}}).encode()
    data = len(doc).to_bytes(8, "big") + doc + weights
    path = tmp_path / "round-0002.ckpt"
    path.write_bytes(MAGIC_V2 + hashlib.sha256(data).digest() + len(data).to_bytes(8, "big") + data)
    assert _same(load_checkpoint(path), STATE)
    path.write_bytes(
        MAGIC_V2 + hashlib.sha256(data).digest() + len(data).to_bytes(8, "big") + data[:-1] + b"?"
    )
    with pytest.raises(CorruptCheckpoint, match="SHA-256 mismatch: the payload is damaged"):
        load_checkpoint(path)


# -- a checkpoint that refers to a base -------------------------------------------------------------
LEARNER = {"w": np.arange(3000, dtype=np.float32), "b": np.ones(7, dtype=np.float64)}


def _base_of(path: Path) -> str | None:
    """The base a format-3 checkpoint names in its layout (None: a whole one)."""
    blob = path.read_bytes()
    assert blob.startswith(MAGIC)
    size = int.from_bytes(blob[56:64], "big")
    base: str | None = json.loads(blob[64 : 64 + size]).get("base")
    return base


def _boundary(tmp_path: Path) -> tuple[Path, Path, dict[str, Any]]:
    """A round checkpoint, then a policy one sharing its learner but not its policy array."""
    round_path, policy_path = tmp_path / "round-0003.ckpt", tmp_path / "policy-0004.ckpt"
    base = save_checkpoint(round_path, {"learner": LEARNER, "policy": np.array([1, 2]), "round": 3})
    assert base is not None
    policy = {"learner": LEARNER, "policy": np.array([5, 6]), "round": 4}
    assert save_checkpoint(policy_path, policy, base) is None  # it refers to a base: none itself
    return round_path, policy_path, policy


def test_a_policy_checkpoint_writes_only_what_its_base_lacks_and_loads_whole(tmp_path: Path) -> None:
    round_path, policy_path, _ = _boundary(tmp_path)
    full = round_path.stat().st_size
    assert full > 12_000 + 56 and policy_path.stat().st_size < 2_000  # 12,056 bytes of learner shared
    assert _base_of(policy_path) == "round-0003.ckpt" and _base_of(round_path) is None
    back = load_checkpoint(policy_path)
    assert back["round"] == 4 and back["policy"].tolist() == [5, 6]
    assert np.array_equal(back["learner"]["w"], LEARNER["w"]) and back["learner"]["w"].flags.writeable
    assert np.array_equal(back["learner"]["b"], LEARNER["b"])


def test_a_policy_checkpoint_whose_base_is_gone_damaged_or_changed_is_unusable_naming_it(
    tmp_path: Path,
) -> None:
    round_path, policy_path, _ = _boundary(tmp_path)
    blob = round_path.read_bytes()
    cases = {
        "unreadable": lambda: round_path.unlink(),
        "unusable: SHA-256 mismatch: array /learner/w": lambda: round_path.write_bytes(
            blob[:-100] + bytes(x ^ 1 for x in blob[-100:])
        ),  # the last bytes are w's
        "no longer holds array /learner/w": lambda: save_checkpoint(
            round_path, {"learner": {"w": LEARNER["w"] + 1, "b": LEARNER["b"]}, "policy": np.array([1, 2])}
        ),
    }
    for reason, damage in cases.items():
        round_path.write_bytes(blob)
        damage()
        with pytest.raises(CorruptCheckpoint) as caught:
            load_checkpoint(policy_path)
        assert caught.value.path == policy_path and "its base round-0003.ckpt" in caught.value.reason
        assert reason in caught.value.reason, (reason, caught.value.reason)


def test_only_a_whole_checkpoint_in_the_same_directory_can_be_a_base(tmp_path: Path) -> None:
    round_path, policy_path, policy = _boundary(tmp_path)
    elsewhere = tmp_path / "other"
    elsewhere.mkdir()
    base = Saved(round_path, {})
    with pytest.raises(ValueError, match="in its own directory"):
        save_checkpoint(elsewhere / "policy-0004.ckpt", policy, base)
    # a checkpoint naming a delta as its base (written by hand: save_checkpoint never does)
    blob = policy_path.read_bytes()
    size = int.from_bytes(blob[56:64], "big")
    doc = json.loads(blob[64 : 64 + size])
    doc["base"] = "policy-0004.ckpt"
    raw = json.dumps(doc).encode()
    chained = tmp_path / "policy-0005.ckpt"
    data = len(raw).to_bytes(8, "big") + raw + blob[64 + size :]
    chained.write_bytes(MAGIC + hashlib.sha256(raw).digest() + len(data).to_bytes(8, "big") + data)
    with pytest.raises(
        CorruptCheckpoint, match=r"its base policy-0004\.ckpt is unusable: refers to a base itself"
    ):
        load_checkpoint(chained)


def test_an_array_of_python_objects_is_refused_on_save_and_on_load(tmp_path: Path) -> None:
    path = tmp_path / "round-0001.ckpt"
    with pytest.raises(TypeError, match="/x holds Python objects"):
        save_checkpoint(path, {"x": np.array([{"a": 1}], dtype=object)})
    assert not path.exists()
    doc = json.dumps({"tree": {"__ndarray__": "/x"}, "arrays": {"/x": ["|O", [1], 0]}}).encode()
    data = len(doc).to_bytes(8, "big") + doc + bytes(8)
    path.write_bytes(MAGIC_V2 + hashlib.sha256(data).digest() + len(data).to_bytes(8, "big") + data)
    with pytest.raises(CorruptCheckpoint, match="of Python objects"):
        load_checkpoint(path)
    doc = json.dumps({"tree": {"__ndarray__": "/x"}, "arrays": {"/x": ["|O", [1], 0, ""]}}).encode()
    data = len(doc).to_bytes(8, "big") + doc + bytes(8)
    path.write_bytes(MAGIC + hashlib.sha256(doc).digest() + len(data).to_bytes(8, "big") + data)
    with pytest.raises(CorruptCheckpoint, match="of Python objects"):
        load_checkpoint(path)


# -- the fallback's choice ------------------------------------------------------------------------
def _listing(tmp_path: Path, names: list[str], corrupt: set[str]) -> list[tuple[int, Path]]:
    """Files of the given names (stage index from the name); the `corrupt` ones truncated."""
    out = []
    for name in names:
        path = tmp_path / name
        save_checkpoint(path, {"name": name})
        if name in corrupt:
            path.write_bytes(path.read_bytes()[:100])
        stage, number = name.removesuffix(".ckpt").split("-")
        out.append((2 * int(number) - (1 if stage == "policy" else 0), path))
    return out


NAMES = ["policy-0009.ckpt", "round-0009.ckpt", "policy-0010.ckpt", "round-0010.ckpt", "policy-0011.ckpt"]


@pytest.mark.parametrize(
    ("limit", "corrupt", "chosen", "set_aside"),
    [
        (21, set(), "policy-0011.ckpt", []),  # the restore point policy 11: its checkpoint
        (21, {"policy-0011.ckpt"}, "round-0010.ckpt", ["policy-0011.ckpt"]),
        (
            21,
            {"policy-0011.ckpt", "round-0010.ckpt"},
            "policy-0010.ckpt",
            ["policy-0011.ckpt", "round-0010.ckpt"],
        ),
        (20, {"policy-0011.ckpt"}, "round-0010.ckpt", []),  # past the restore point: not even read
        (19, {"round-0010.ckpt"}, "policy-0010.ckpt", []),
        (21, {"round-0010.ckpt"}, "policy-0011.ckpt", []),  # an older damaged one is not touched
        (16, set(), None, []),  # nothing at or before round 8
        (21, set(NAMES), None, sorted(NAMES)),
    ],
)
def test_the_newest_intact_checkpoint_not_past_the_restore_point_is_chosen(
    tmp_path: Path, limit: int, corrupt: set[str], chosen: str | None, set_aside: list[str]
) -> None:
    listing = _listing(tmp_path, NAMES, corrupt)
    got = choose_checkpoint(listing, limit, load_checkpoint)
    if chosen is None:
        assert got is None
    else:
        assert got is not None and got[1].name == chosen and got[2] == {"name": chosen}
    bad = sorted(p.name.removesuffix(BAD_SUFFIX) for p in tmp_path.iterdir() if p.name.endswith(BAD_SUFFIX))
    assert bad == sorted(set_aside)
    for name in set_aside:
        assert not (tmp_path / name).exists()  # moved aside, never listed again


# -- what the world makes of a robot restored to an older stage ----------------------------------
@pytest.mark.parametrize(
    ("stage", "round_index", "back_to"),
    [("round", 9, 10), ("policy", 10, 10), ("policy", 1, 1), ("round", 1, 2)],
)
def test_a_robot_restored_to_an_older_stage_rolls_the_run_back_to_the_next_round_start(
    stage: m.Stage, round_index: int, back_to: int
) -> None:
    joined = m.RobotJoined(robot_id="r2", instance_id="i", stage=stage, round=round_index)
    outcome = older_restore(joined, "round 10's end")
    assert isinstance(outcome, RollBack) and outcome.round == back_to and outcome.joined is joined


def test_a_robot_restored_to_nothing_fails_the_run_naming_its_bad_files() -> None:
    bad = m.RobotJoined(robot_id="r2", instance_id="i", stage="fresh", round=0,
                        unusable=["policy-0011.ckpt.bad", "round-0010.ckpt.bad"])  # fmt: skip
    failed = older_restore(bad, "round 10's end")
    assert type(failed) is Unrecoverable and str(failed) == (  # the world exits 2: not restarted
        "r2 has no usable checkpoint to resume from (needed: round 10's end); set aside as unusable: "
        "policy-0011.ckpt.bad, round-0010.ckpt.bad (see its log for why)"
    )
    lost = older_restore(m.RobotJoined(robot_id="r2", instance_id="i", stage="fresh", round=0), "round 3")
    assert type(lost) is RunFailed and "are its checkpoints on a volume that survives restarts?" in str(lost)


def test_a_durable_write_of_parts_writes_them_one_after_the_other(tmp_path: Path) -> None:
    target = tmp_path / "a.ckpt"
    durable.durable_write(target, [b"head|", memoryview(b"body"), memoryview(np.arange(2, dtype="<u2"))])
    assert target.read_bytes() == b"head|body\x00\x00\x01\x00"
    assert [p.name for p in tmp_path.iterdir()] == ["a.ckpt"]


def test_format_2_keeps_every_dtype_and_shape_a_state_may_hold(tmp_path: Path) -> None:
    """0-d, boolean, big-endian, unsigned and empty arrays (an empty one last: its offset is the
    payload's end) come back with their dtype, shape and values, writable."""
    state = {"zero_d": np.array(7, dtype="<i4"), "flags": np.array([True, False]),
             "big": np.array([1.5, 2.5], dtype=">f8"), "u8": np.arange(3, dtype=np.uint8),
             "scalar": np.float64(3.5), "empty": np.zeros((0, 15), dtype=np.float32)}  # fmt: skip
    path = tmp_path / "round-0001.ckpt"
    save_checkpoint(path, state)
    back = load_checkpoint(path)
    assert back["scalar"] == 3.5 and type(back["scalar"]) is float
    for name in ("zero_d", "flags", "big", "u8", "empty"):
        want, got = state[name], back[name]
        assert (got.dtype, got.shape) == (want.dtype, want.shape) and np.array_equal(got, want), name
        assert got.flags.writeable


def test_a_robot_writes_its_policy_checkpoints_against_the_round_before_and_keeps_their_bases(
    tmp_path: Path,
) -> None:
    """RobotService's checkpoints (services/robot/recovery.py): each policy-(k+1) refers to
    round-k; pruning to the newest KEEP_CHECKPOINTS keeps the base of every one kept; the
    restore from the newest delta gives the robot's state as it was written."""
    cfg = resolve_config("C4", overrides=[("rounds", 9)])
    robot = RobotService(MemoryBus(MemoryHub()), "run", cfg, 0, cast(Any, None), checkpoint_dir=tmp_path)
    where = tmp_path / "run" / "r1"

    replay = robot.agent.controller.agent.replay  # type: ignore[attr-defined]
    written: dict[str, Any] = {}

    async def boundaries() -> None:
        await robot._checkpoint("policy", 1)  # the first one has no round before it: whole
        for k in range(1, 5):
            replay._states[0, :] = k  # what a round of learning changes
            robot.ended = robot.installed = k
            await robot._checkpoint("round", k)
            robot.installed = k + 1
            await robot._checkpoint("policy", k + 1)
            robot._prune_checkpoints()
        written.update(robot.agent.state_dict())
        replay._states[0, :] = 5
        robot.ended = 5
        await robot._checkpoint("round", 5)  # a stage that ends on a round: its oldest kept delta's
        robot._prune_checkpoints()  # base is older than the six newest, and kept too

    asyncio.run(boundaries())
    sizes = {p.name: p.stat().st_size for p in where.glob("*.ckpt")}
    assert sorted(sizes) == [
        "policy-0003.ckpt", "policy-0004.ckpt", "policy-0005.ckpt",
        "round-0002.ckpt", "round-0003.ckpt", "round-0004.ckpt", "round-0005.ckpt",
    ]  # fmt: skip
    assert {_base_of(where / name) for name in sizes if name.startswith("policy")} == {
        "round-0002.ckpt",
        "round-0003.ckpt",
        "round-0004.ckpt",
    }
    assert all(sizes[f"policy-{k:04d}.ckpt"] * 20 < sizes[f"round-{k - 1:04d}.ckpt"] for k in (3, 4, 5))
    again = RobotService(MemoryBus(MemoryHub()), "run", cfg, 0, cast(Any, None), checkpoint_dir=tmp_path)
    assert again.restore(m.Restore(stage="policy", round=5, epoch=1)) == ("policy", 5)
    assert (again.installed, again.ended) == (5, 4)
    restored = again.agent.state_dict()
    assert restored["controller"]["replay"]["states"][0, 0] == 4  # round-4's learner, from the base
    assert json.dumps(_plain(restored)) == json.dumps(_plain(written))


def _plain(tree: Any) -> Any:
    """A state tree with its arrays as lists (comparable as JSON)."""
    if isinstance(tree, np.ndarray):
        return [tree.dtype.str, tree.tolist()]
    if isinstance(tree, dict):
        return {k: _plain(v) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return [_plain(v) for v in tree]
    return tree
