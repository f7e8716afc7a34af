"""Delivery and recovery glue, with hand-written expectations: row ids, the robot's outbox, the
checkpoint stage order, the metrics store (run id, missing rows, idempotent rows, tokens), the
metrics service's acknowledgements and commits, and the robot's LLM journal.

SPEC section 8 "rounds are transactions" (issue #8): every row is kept by its sender until metrics
acknowledges it, a receiver treats a duplicate as a no-op, and a reply received once is never
requested again.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any, Literal

import pytest

from contracts import keys
from contracts import messages as m
from contracts.messages import stage_index
from contracts.rows import row_id, row_round
from services.bus import Subscription
from services.bus.memory import MemoryBus, MemoryHub
from services.llm_journal import JournaledAsync, LlmJournal
from services.metrics import MetricsService, MetricsStore, StoreOfAnotherRun, open_store
from services.robot import Outbox
from shared.config import resolve_config
from shared.llm.writers import LlmRequest, LlmResponse
from tests.helpers import queued, take_acked

RUN = "deliv"


# -- hand-built rows -----------------------------------------------------------------------
def _policy() -> dict[str, Any]:
    return dict(
        step_size=2.5, near_step_size=0.75, max_turn_deg=30.0, align_threshold_deg=12.5, near_distance=6.0,
        far_misaligned="TURN_ONLY", far_aligned="FORWARD", near_misaligned="TURN_AND_FORWARD_SMALL",
        near_aligned="FORWARD_SMALL",
    )  # fmt: skip


def _tick(robot: str, round_index: int, tick: int) -> m.TickRow:
    return m.TickRow(
        run_id=RUN, robot_id=robot, round=round_index, tick=tick, x=49.0, y=40.0 + tick, heading=0.0,
        action="FORWARD", turn_deg=0.0, forward=1.0, x_next=49.0, y_next=41.0 + tick, heading_next=0.0,
        distance=64.0 - tick, angle_error=180.0, distance_next=63.0 - tick, angle_error_next=180.0,
        on_goal_next=False, timeout_next=False, reward=-0.01, epsilon=0.5, llm_action="FORWARD",
    )  # fmt: skip


def _batch(robot: str, round_index: int, ticks: int, llm_calls: int = 0) -> m.TickBatch:
    rows = [_tick(robot, round_index, t) for t in range(ticks)]
    return m.TickBatch(robot_id=robot, round=round_index, rows=rows, llm_calls=llm_calls)


def _record(robot: str, round_index: int) -> m.RecordRow:
    return m.RecordRow(
        run_id=RUN, config="C4", seed=7, robot_id=robot, model="stub-model", round=round_index,
        success=True, finish_tick=30, start_distance=64.0, lower_bound=22, ucb_arm=None, ucb_credit=None,
        next_arm=None, **_policy(), policy_source="llm", episode_reward=1.5, epsilon_end=0.4,
        mean_loss=0.01,
    )  # fmt: skip


def _summary(slot: int, robot: str, round_index: int) -> m.RoundSummaryMsg:
    return m.RoundSummaryMsg(
        slot=slot, robot_id=robot, model="stub-model", round=round_index, success=True, finish_tick=30,
        final_x=0.1, final_y=0.2, final_heading=90.0, final_distance=0.3, policy=m.PolicyFields(**_policy()),
        policy_source="llm", mission="m", rationale="r", expected_dqn_improvement="e",
        cross_llm_summary="c", current_arm=None, next_arm=None, ucb_credit=None, episode_reward=1.5,
        epsilon=0.4, action_counts={"FORWARD": 30}, mean_loss=0.01, best=None,
    )  # fmt: skip


def _call(
    robot: str,
    round_index: int,
    tick: int | None = None,
    prompt_tokens: int | None = 10,
    completion_tokens: int | None = 5,
) -> m.LlmCallRow:
    stage: Literal["init", "refine", "tick"] = "init" if round_index == 1 else "refine"
    if tick is not None:
        stage = "tick"
    return m.LlmCallRow(
        robot_id=robot, model=MODELS[robot], round=round_index, stage=stage, mode="init", latency_ms=1.5,
        prompt_tokens=prompt_tokens, completion_tokens=completion_tokens, http_status=200, retries=0,
        parsed=True, fallback="none", error=None, policy_source="llm", clamped=[], defaulted=[],
        messages=[{"role": "user", "content": "write a policy"}], reply="{}", tick=tick,
    )  # fmt: skip


# -- row ids -------------------------------------------------------------------------------
def test_row_id_of_every_row_kind() -> None:
    assert row_id(_batch("r1", 3, 2)) == "ticks/3"
    assert row_id(_record("r1", 3)) == "record/3"
    assert row_id(_summary(0, "r1", 3)) == "summary/3"
    assert row_id(_call("r1", 4)) == "llm/4/boundary"
    assert row_id(_call("r1", 4, tick=17)) == "llm/4/tick/17"
    assert row_id(_call("r1", 4, tick=0)) == "llm/4/tick/0"  # tick 0 is a tick call, not a boundary
    assert [row_round(r) for r in ("ticks/3", "llm/4/boundary", "llm/4/tick/17")] == [3, 4, 4]


# -- the outbox ----------------------------------------------------------------------------
def test_outbox_keeps_a_row_until_acknowledged_and_resends_it_when_due() -> None:
    box = Outbox()
    ticks_key, record_key = keys.telemetry_ticks(RUN, "r1"), keys.telemetry_record(RUN, "r1")
    batch, record = _batch("r1", 2, 3), _record("r1", 2)
    assert box.add(ticks_key, batch) == "ticks/2"
    assert box.add(record_key, record) == "record/2"
    assert box.due(5.0) == []  # just sent
    time.sleep(0.06)
    assert box.due(0.05) == [(ticks_key, batch), (record_key, record)]
    assert box.due(5.0) == []  # re-sent just now: not due again yet
    box.ack(["ticks/2", "llm/9/boundary"])  # an id it does not hold is ignored
    time.sleep(0.06)
    assert box.due(0.05) == [(record_key, record)]
    box.ack(["record/2"])
    assert box.entries == {} and box.due(0.0) == []


def test_outbox_replaces_a_row_added_again_under_the_same_id() -> None:
    box = Outbox()
    key = keys.telemetry_ticks(RUN, "r1")
    box.add(key, _batch("r1", 2, 3))
    box.add(key, _batch("r1", 2, 1))  # a replayed round's batch
    assert list(box.entries) == ["ticks/2"]
    assert box.entries["ticks/2"] == (key, _batch("r1", 2, 1))


def test_outbox_dump_and_load_round_trip_and_loaded_rows_are_due_at_once() -> None:
    box = Outbox()
    entries = [
        (keys.telemetry_llm(RUN, "r2"), _call("r2", 3)),
        (keys.telemetry_llm(RUN, "r2"), _call("r2", 3, tick=17)),
        (keys.telemetry_ticks(RUN, "r2"), _batch("r2", 3, 2, llm_calls=1)),
        (keys.telemetry_record(RUN, "r2"), _record("r2", 3)),
        (keys.board_summary(RUN, "r2"), _summary(1, "r2", 3)),
    ]
    for key, msg in entries:
        box.add(key, msg)  # type: ignore[arg-type]
    loaded = Outbox.load(box.dump())
    assert list(loaded.entries) == ["llm/3/boundary", "llm/3/tick/17", "ticks/3", "record/3", "summary/3"]
    assert list(loaded.entries.values()) == entries
    assert loaded.due(2.0) == entries  # a restored robot re-sends at once
    assert Outbox.load([]).entries == {}


# -- checkpoint stages ---------------------------------------------------------------------
def test_stage_index_orders_fresh_then_policy_then_round() -> None:
    stages = [("fresh", 0), ("policy", 1), ("round", 1), ("policy", 2), ("round", 2), ("policy", 3)]
    assert [stage_index(stage, k) for stage, k in stages] == [0, 1, 2, 3, 4, 5]
    assert stage_index("round", 30) == 60 and stage_index("policy", 30) == 59


# -- the metrics store ---------------------------------------------------------------------
def _count(store: MetricsStore, table: str) -> int:
    return int(store.db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])


def test_a_store_of_another_run_is_refused_and_open_store_moves_it_aside(tmp_path: Path) -> None:
    path = tmp_path / "metrics.sqlite"
    old = MetricsStore(path, "run-a")
    old.add_record(0, _record("r1", 1))
    old.close()
    with pytest.raises(StoreOfAnotherRun, match="run-a"):
        MetricsStore(path, "run-b")
    again = MetricsStore(path, "run-a")  # its own run id: reopened, rows kept
    assert _count(again, "records") == 1
    again.close()

    fresh = open_store(path, "run-b")
    assert _count(fresh, "records") == 0 and fresh.run_id == "run-b"
    fresh.close()
    aside = sorted(tmp_path.glob("metrics.previous-*.sqlite"))
    assert len(aside) == 1
    kept = MetricsStore(aside[0], "run-a")  # the old run's rows, intact
    assert _count(kept, "records") == 1
    kept.close()


def test_two_stores_moved_aside_within_one_second_both_survive(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(time, "time", lambda: 1_800_000_000.25)  # every move within one second
    path = tmp_path / "metrics.sqlite"
    for run in ("run-a", "run-b", "run-c"):
        open_store(path, run).close()
    assert len(list(tmp_path.glob("metrics.previous-*.sqlite"))) == 2  # run-a's and run-b's stores


def test_missing_names_exactly_what_each_slot_of_a_round_lacks(tmp_path: Path) -> None:
    store = MetricsStore(tmp_path / "m.sqlite", RUN)
    # slot 0: summary and boundary call only (no ticks, no record)
    store.add_summary(0, _summary(0, "r1", 2))
    store.add_llm_call(0, _call("r1", 2))
    # slot 1: everything but the boundary call (a tick call does not stand in for it)
    store.add_ticks(1, _batch("r2", 2, 3, llm_calls=1))
    store.add_record(1, _record("r2", 2))
    store.add_summary(1, _summary(1, "r2", 2))
    store.add_llm_call(1, _call("r2", 2, tick=1))
    # slot 2: its batch announces 2 tick calls, only 1 is stored
    store.add_ticks(2, _batch("r3", 2, 3, llm_calls=2))
    store.add_record(2, _record("r3", 2))
    store.add_summary(2, _summary(2, "r3", 2))
    store.add_llm_call(2, _call("r3", 2))
    store.add_llm_call(2, _call("r3", 2, tick=0))
    # round 1 rows do not count for round 2, nor the other way round
    store.add_llm_call(1, _call("r2", 1))
    store.add_llm_call(0, _call("r1", 3, tick=0))

    assert store.missing(2, 3, boundary_calls=True) == {
        0: ["record", "ticks"],
        1: ["boundary llm call"],
        2: ["1 tick llm call(s)"],
    }
    assert store.missing(2, 3, boundary_calls=False) == {0: ["record", "ticks"], 2: ["1 tick llm call(s)"]}
    assert store.missing(3, 2, boundary_calls=True) == {
        0: ["record", "ticks", "summary", "boundary llm call"],
        1: ["record", "ticks", "summary", "boundary llm call"],
    }
    # one slot at a time (what a new row of that slot checks): the same answer for that slot
    assert store.missing(2, 3, boundary_calls=True, slot=0) == {0: ["record", "ticks"]}
    assert store.missing(2, 3, boundary_calls=True, slot=1) == {1: ["boundary llm call"]}
    assert store.missing(2, 3, boundary_calls=False, slot=1) == {}
    assert store.missing(2, 3, boundary_calls=True, slot=2) == {2: ["1 tick llm call(s)"]}
    assert store.missing(3, 2, boundary_calls=True, slot=1) == {
        1: ["record", "ticks", "summary", "boundary llm call"]
    }
    store.add_ticks(0, _batch("r1", 2, 2))
    store.add_record(0, _record("r1", 2))
    store.add_llm_call(1, _call("r2", 2))
    store.add_llm_call(2, _call("r3", 2, tick=2))
    assert store.missing(2, 3, boundary_calls=True) == {}
    store.close()


def test_a_row_stored_twice_is_one_row(tmp_path: Path) -> None:
    store = MetricsStore(tmp_path / "m.sqlite", RUN)
    for _ in range(2):
        store.add_record(0, _record("r1", 1))
        store.add_summary(0, _summary(0, "r1", 1))
        store.add_llm_call(0, _call("r1", 1))
        store.add_llm_call(0, _call("r1", 1, tick=4))
        store.add_ticks(0, _batch("r1", 1, 3, llm_calls=1))
    assert [_count(store, t) for t in ("records", "summaries", "llm_calls", "ticks", "tick_batches")] == [
        1, 1, 2, 3, 1,
    ]  # fmt: skip
    store.close()


def test_the_first_tick_batch_of_a_robot_round_wins_and_a_resent_one_is_a_no_op(tmp_path: Path) -> None:
    store = MetricsStore(tmp_path / "m.sqlite", RUN)
    assert store.add_ticks(0, _batch("r1", 1, 3, llm_calls=2)) == "new"
    assert store.add_ticks(1, _batch("r2", 1, 4)) == "new"
    assert store.add_ticks(0, _batch("r1", 2, 5)) == "new"
    assert store.add_ticks(0, _batch("r1", 1, 3, llm_calls=2)) == "same"  # a re-send
    assert store.add_ticks(0, _batch("r1", 1, 2, llm_calls=1)) == "conflict"  # another one: kept out
    assert store.add_ticks(0, _batch("r1", 1, 3, llm_calls=1)) == "conflict"  # the call count counts
    rows = store.db.execute("SELECT round, slot, tick FROM ticks ORDER BY round, slot, tick").fetchall()
    assert rows == [
        (1, 0, 0), (1, 0, 1), (1, 0, 2),
        (1, 1, 0), (1, 1, 1), (1, 1, 2), (1, 1, 3),
        (2, 0, 0), (2, 0, 1), (2, 0, 2), (2, 0, 3), (2, 0, 4),
    ]  # fmt: skip
    batches = store.db.execute("SELECT round, slot, llm_calls FROM tick_batches ORDER BY round, slot")
    assert batches.fetchall() == [(1, 0, 2), (1, 1, 0), (2, 0, 0)]
    store.close()


def test_the_first_record_summary_and_call_of_a_key_win(tmp_path: Path) -> None:
    store = MetricsStore(tmp_path / "m.sqlite", RUN)
    assert store.add_record(0, _record("r1", 1)) == "new"
    assert store.add_record(0, _record("r1", 1)) == "same"
    changed = _record("r1", 1).model_copy(update={"finish_tick": 999})
    assert store.add_record(0, changed) == "conflict"
    assert store.add_summary(0, _summary(0, "r1", 1)) == "new"
    assert store.add_summary(0, _summary(0, "r1", 1).model_copy(update={"rationale": "forged"})) == "conflict"
    call = _call("r1", 2, prompt_tokens=5, completion_tokens=6)
    assert store.add_llm_call(0, call) == "new"
    assert store.add_llm_call(0, call) == "same"
    assert store.add_llm_call(0, call.model_copy(update={"reply": "forged"})) == "conflict"
    (kept,) = store.db.execute("SELECT row FROM records").fetchone()
    assert b'"finish_tick":999' not in kept
    assert len(store.summaries()) == 1 and store.summaries()[0].rationale != "forged"
    store.close()


def test_boundary_tokens_sum_the_boundary_calls_up_to_a_round(tmp_path: Path) -> None:
    store = MetricsStore(tmp_path / "m.sqlite", RUN)
    store.add_llm_call(0, _call("r1", 1, prompt_tokens=100, completion_tokens=20))
    store.add_llm_call(1, _call("r2", 1, prompt_tokens=None, completion_tokens=30))
    store.add_llm_call(0, _call("r1", 1, tick=3, prompt_tokens=1000, completion_tokens=1000))  # tick call
    store.add_llm_call(0, _call("r1", 2, prompt_tokens=7, completion_tokens=None))
    store.add_llm_call(1, _call("r2", 2, prompt_tokens=None, completion_tokens=None))  # a budget refusal
    store.add_llm_call(0, _call("r1", 3, prompt_tokens=50, completion_tokens=50))
    assert [store.boundary_tokens(k) for k in (0, 1, 2, 3)] == [0, 150, 157, 257]
    store.close()


# -- the metrics service: acknowledgements and commits -------------------------------------
ROBOTS = ("r1", "r2", "r3")
MODELS = {slot.robot_id: slot.model for slot in resolve_config("C4").robots}  # metrics checks a call's model


async def _publish_round(bus: MemoryBus, round_index: int, tokens: tuple[int | None, int | None]) -> None:
    for slot, robot in enumerate(ROBOTS):
        await bus.publish(keys.telemetry_ticks(RUN, robot), _batch(robot, round_index, 2))
        await bus.publish(keys.telemetry_record(RUN, robot), _record(robot, round_index))
        await bus.publish(keys.board_summary(RUN, robot), _summary(slot, robot, round_index))
        call = _call(robot, round_index, prompt_tokens=tokens[0], completion_tokens=tokens[1])
        await bus.publish(keys.telemetry_llm(RUN, robot), call)


async def _state(bus: MemoryBus) -> m.MetricsState:
    for _ in range(100):
        replies = await bus.query(keys.metrics_state(RUN), m.MetricsStateQuery(requester="test"))
        if replies:
            assert isinstance(replies[0], m.MetricsState)
            return replies[0]
        await asyncio.sleep(0.01)
    raise AssertionError("metrics did not answer its state query")


async def _take(sub: Subscription, n: int) -> list[m.Message]:
    """The next `n` messages of `sub` (each within 5 s)."""
    return [(await sub.get(5.0)).message for _ in range(n)]


def _acked(acks: list[m.Message]) -> list[tuple[str, list[str]]]:
    return [(a.robot_id, a.ids) for a in acks if isinstance(a, m.RowsAck)]


def test_metrics_acknowledges_every_row_and_commits_rounds_in_order(tmp_path: Path) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("seed", 7)])
    assert tuple(slot.robot_id for slot in cfg.robots) == ROBOTS

    async def scenario() -> None:
        hub = MemoryHub()
        bus = MemoryBus(hub)
        acks = bus.subscribe(keys.metrics_ack_all(RUN))
        commits = bus.subscribe(keys.metrics_committed(RUN), keys.metrics_done(RUN))
        world = bus.token(keys.alive(RUN, "world"))  # metrics believes the world's "done" as it goes
        service = MetricsService(MemoryBus(hub), RUN, cfg, tmp_path)
        task = asyncio.create_task(service.run())
        state = await _state(bus)
        assert (state.committed, state.exports_written) == (0, False)
        assert state.missing == [f"{r}: record, ticks, summary, boundary llm call" for r in ROBOTS]

        # round 2 first: only its boundary calls fit (a boundary writes the next round's policy
        # and may run one round ahead of the commits); its other rows are rejected as future
        await _publish_round(bus, 2, (40, 2))
        assert _acked(await _take(acks, 3)) == [(robot, ["llm/2/boundary"]) for robot in ROBOTS]
        assert queued(commits) == []
        assert service.bus.stats.rejections.counts == {
            ("telemetry/ticks/*", "future"): 3, ("telemetry/record/*", "future"): 3,
            ("board/summary/*", "future"): 3,
        }  # fmt: skip

        await bus.publish(keys.telemetry_ticks(RUN, "r9"), _batch("r9", 1, 2))  # not in the roster
        await bus.publish(keys.telemetry_record(RUN, "r2"), _record("r2", 1))
        assert _acked(await _take(acks, 1)) == [("r2", ["record/1"])]
        state = await _state(bus)
        assert queued(acks) == []
        assert state.committed == 0
        assert state.missing == [
            "r1: record, ticks, summary, boundary llm call",
            "r2: ticks, summary, boundary llm call",
            "r3: record, ticks, summary, boundary llm call",
        ]

        await _publish_round(bus, 1, (100, None))
        assert sum(len(ids) for _, ids in await take_acked(acks, 12)) == 12
        assert await _take(commits, 1) == [m.RoundCommitted(round=1)]
        await _publish_round(bus, 2, (40, 2))  # re-sent (not acknowledged): now they fit
        assert sum(len(ids) for _, ids in await take_acked(acks, 12)) == 12
        done = await _take(commits, 2)
        assert done[0] == m.RoundCommitted(round=2)
        assert isinstance(done[1], m.ExportsWritten) and (done[1].records, done[1].ticks) == (6, 12)
        assert queued(commits) == []
        state = await _state(bus)
        assert (state.committed, state.missing, state.exports_written) == (2, [], True)
        assert state.tokens_through_committed == 3 * 100 + 3 * 42

        await bus.publish(keys.telemetry_record(RUN, "r2"), _record("r2", 1))  # a re-send: acked again
        assert _acked(await _take(acks, 1)) == [("r2", ["record/1"])]
        assert queued(commits) == []

        await bus.publish(keys.world_status(RUN), m.RunStatus(phase="done", round=2))
        await asyncio.sleep(0.05)
        assert not task.done()  # not while the world is up: anyone could have said it
        world.close()
        assert await asyncio.wait_for(task, 5) == "done"

    asyncio.run(scenario())
    assert (tmp_path / "records.csv").read_text().count("\n") == 1 + 6
    assert (tmp_path / "ticks.csv").read_text().count("\n") == 1 + 12


def test_a_restarted_metrics_reopens_its_store_with_the_committed_rounds(tmp_path: Path) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("seed", 7)])

    async def scenario() -> tuple[m.MetricsState, m.MetricsState]:
        hub = MemoryHub()
        bus = MemoryBus(hub)
        first = asyncio.create_task(MetricsService(MemoryBus(hub), RUN, cfg, tmp_path).run())
        await _state(bus)
        await _publish_round(bus, 1, (10, 1))
        await bus.publish(keys.telemetry_record(RUN, "r3"), _record("r3", 2))
        before = await _state(bus)
        first.cancel()
        await asyncio.gather(first, return_exceptions=True)
        commits = bus.subscribe(keys.metrics_committed(RUN))
        second = asyncio.create_task(MetricsService(MemoryBus(hub), RUN, cfg, tmp_path).run())
        after = await _state(bus)
        assert queued(commits) == [m.RoundCommitted(round=1)]  # announced again on reopening
        second.cancel()
        await asyncio.gather(second, return_exceptions=True)
        return before, after

    before, after = asyncio.run(scenario())
    assert before == after
    assert (after.committed, after.tokens_through_committed, after.exports_written) == (1, 33, False)
    assert after.missing == [
        "r1: record, ticks, summary, boundary llm call",
        "r2: record, ticks, summary, boundary llm call",
        "r3: ticks, summary, boundary llm call",
    ]


# -- the LLM journal -----------------------------------------------------------------------
def _request(round_index: int = 2, prompt: str = "board of round 1") -> LlmRequest:
    return LlmRequest(
        robot_id="r1", model="stub-model", policy_round=round_index, stage="refine", mode="KEEP_CURRENT",
        messages=({"role": "system", "content": "You write policies."}, {"role": "user", "content": prompt}),
    )  # fmt: skip


REPLY = LlmResponse(text='{"step_size": 2.5}', latency_ms=812.5, prompt_tokens=120, completion_tokens=30,
                    http_status=200, retries=1, extra={"finish_reason": "stop"})  # fmt: skip


def test_a_recorded_reply_is_found_after_reopening(tmp_path: Path) -> None:
    path = tmp_path / "robot" / "llm-journal.jsonl"
    journal = LlmJournal(path)
    assert journal.lookup(_request()) is None
    journal.record(_request(), REPLY)
    journal.close()
    reopened = LlmJournal(path)
    assert reopened.lookup(_request()) == REPLY
    assert reopened.lookup(_request(prompt="board of round 2")) is None  # another prompt
    assert reopened.lookup(_request(round_index=3)) is None  # another round
    assert reopened.hits == 1
    reopened.close()


def test_a_torn_last_line_is_cut_off_and_every_other_reply_survives(tmp_path: Path) -> None:
    path = tmp_path / "llm-journal.jsonl"
    journal = LlmJournal(path)
    journal.record(_request(2), REPLY)
    journal.record(_request(3), LlmResponse(text="torn"))
    journal.close()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 20])  # a crash mid-write of the second line
    after_crash = LlmJournal(path)
    assert after_crash.lookup(_request(2)) == REPLY
    assert after_crash.lookup(_request(3)) is None
    after_crash.record(_request(4), LlmResponse(text="after the crash"))  # not glued to the torn line
    after_crash.close()
    again = LlmJournal(path)
    assert again.lookup(_request(2)) == REPLY
    assert again.lookup(_request(4)) == LlmResponse(text="after the crash")
    again.close()


class CountingWriter:
    """An AsyncWriter that answers with a fixed reply and counts its calls."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    async def complete(self, request: LlmRequest) -> LlmResponse:
        self.calls.append(request.policy_round)
        return LlmResponse(text=f"round {request.policy_round} reply {len(self.calls)}", prompt_tokens=3)


def test_journaled_writer_never_asks_twice_even_after_a_reopen(tmp_path: Path) -> None:
    path = tmp_path / "llm-journal.jsonl"

    async def scenario() -> tuple[list[LlmResponse], list[int], list[int]]:
        inner = CountingWriter()
        writer = JournaledAsync(inner, LlmJournal(path))
        first = [await writer.complete(_request(2)), await writer.complete(_request(2))]
        writer.journal.close()
        again_inner = CountingWriter()
        again = JournaledAsync(again_inner, LlmJournal(path))
        first.append(await again.complete(_request(2)))
        first.append(await again.complete(_request(3)))  # a new request is asked
        again.journal.close()
        return first, inner.calls, again_inner.calls

    replies, calls, calls_after_reopen = asyncio.run(scenario())
    assert calls == [2] and calls_after_reopen == [3]
    one = LlmResponse(text="round 2 reply 1", prompt_tokens=3)
    assert replies == [one, one, one, LlmResponse(text="round 3 reply 1", prompt_tokens=3)]


def _round_rows(round_index: int) -> list[tuple[str, m.Message]]:
    """Every row round `round_index` of C4 (3 robots) needs, as (robot, row), in a mixed order."""
    rows: list[tuple[str, m.Message]] = []
    for slot, robot in enumerate(("r1", "r2", "r3")):
        rows += [(robot, _call(robot, round_index)), (robot, _summary(slot, robot, round_index)),
                 (robot, _batch(robot, round_index, 3)), (robot, _record(robot, round_index))]  # fmt: skip
    return rows[1::2] + rows[::2]


def _key(robot: str, row: m.Message) -> str:
    if isinstance(row, m.TickBatch):
        return keys.telemetry_ticks(RUN, robot)
    if isinstance(row, m.RecordRow):
        return keys.telemetry_record(RUN, robot)
    if isinstance(row, m.LlmCallRow):
        return keys.telemetry_llm(RUN, robot)
    return keys.board_summary(RUN, robot)


def _handlers(service: MetricsService) -> dict[type, Any]:
    return {m.TickBatch: service._row_handler(MetricsStore.add_ticks),
            m.RecordRow: service._row_handler(MetricsStore.add_record),
            m.LlmCallRow: service._row_handler(MetricsStore.add_llm_call),
            m.RoundSummaryMsg: service._row_handler(MetricsStore.add_summary)}  # fmt: skip


def test_a_round_commits_at_its_last_row_in_any_order_and_after_a_restart(tmp_path: Path) -> None:
    """Each new row checks only its own robot; the round commits exactly when the last of its 12
    rows is stored, whatever the order, and a metrics restarted with most rows already stored
    (re-sent ones are no news) commits at the one row it still lacks."""
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("seed", 7)])

    async def scenario() -> list[int]:
        service = MetricsService(MemoryBus(MemoryHub()), RUN, cfg, tmp_path)
        service.store = MetricsStore(tmp_path / "m.sqlite", RUN)
        handle = _handlers(service)
        seen = []
        for robot, row in _round_rows(1):
            await handle[type(row)](_key(robot, row), row)
            seen.append(service.committed)
        rows2 = _round_rows(2)
        for robot, row in rows2[:-1]:
            await handle[type(row)](_key(robot, row), row)
        seen.append(service.committed)
        service.store.close()
        again = MetricsService(MemoryBus(MemoryHub()), RUN, cfg, tmp_path)  # a restarted metrics
        again.store = MetricsStore(tmp_path / "m.sqlite", RUN)
        await again._advance()
        seen.append(again.committed)
        handle = _handlers(again)
        for robot, row in rows2[:3]:  # re-sent after the restart: already stored
            await handle[type(row)](_key(robot, row), row)
        seen.append(again.committed)
        robot, row = rows2[-1]
        await handle[type(row)](_key(robot, row), row)
        seen.append(again.committed)
        again.store.close()
        return seen

    assert asyncio.run(scenario()) == [0] * 11 + [1, 1, 1, 1, 2]


@pytest.mark.parametrize(
    ("service", "kept"),
    [("world", True), ("robot.r2", True), ("robots.0-2", True), ("robots.1-1", True), ("robot.r9", False),
     ("robots.0-3", False), ("robots.2-1", False), ("robots.a-b", False), ("launcher", False)],
)  # fmt: skip
def test_rejection_reports_are_kept_from_the_runs_services_and_robot_processes(
    tmp_path: Path, service: str, kept: bool
) -> None:
    """A process of several robots (`--robots-per-process`) reports as robots.<first slot>-<last>;
    only the three roster slots of C4 exist here."""
    cfg = resolve_config("C4", overrides=[("rounds", 2)])

    async def scenario() -> tuple[dict[str, m.RejectionReport], dict[tuple[str, str], int]]:
        service_ = MetricsService(MemoryBus(MemoryHub()), RUN, cfg, tmp_path)
        report = m.RejectionReport(service=service, total=2, counts=[])
        await service_._on_rejections(keys.telemetry_rejections(RUN, service), report)
        return service_.reports, dict(service_.bus.stats.rejections.counts)

    reports, counts = asyncio.run(scenario())
    assert (service in reports) is kept
    assert (sum(n for (_, reason), n in counts.items() if reason == "unknown_service") == 0) is kept


# -- group commit: one fsync for the rows that arrived together, acknowledged only after it -------
def _durable_records(path: Path) -> int:
    """Records another connection sees: what a commit made durable (WAL), nothing uncommitted."""
    import sqlite3

    other = sqlite3.connect(str(path))
    try:
        return int(other.execute("SELECT COUNT(*) FROM records").fetchone()[0])
    finally:
        other.close()


def test_a_deferred_store_keeps_its_rows_for_one_commit_and_a_failed_row_leaves_nothing(
    tmp_path: Path,
) -> None:
    path = tmp_path / "m.sqlite"
    store = MetricsStore(path, RUN)
    store.deferred = True
    assert store.add_record(0, _record("r1", 1)) == "new"
    assert store.add_record(1, _record("r2", 1)) == "new"
    assert store.add_record(0, _record("r1", 1)) == "same"  # idempotent inside the group too
    assert _durable_records(path) == 0  # not yet durable: nobody may be told of them
    with pytest.raises(RuntimeError), store._write():  # a row that fails half-way
        store.db.execute("INSERT INTO records VALUES (1, 2, x'00')")
        raise RuntimeError("half-way")
    store.commit()
    assert _durable_records(path) == 2  # both good rows, not the failed one
    store.close()


def test_metrics_acknowledges_a_burst_of_rows_after_one_commit_that_made_them_durable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("seed", 7)])
    commits: list[int] = []
    original = MetricsStore.commit

    def counted(store: MetricsStore) -> None:
        commits.append(_durable_records(tmp_path / "metrics.sqlite"))  # durable before this commit
        original(store)

    monkeypatch.setattr(MetricsStore, "commit", counted)

    async def scenario() -> list[tuple[str, list[str], int]]:
        hub = MemoryHub()
        bus = MemoryBus(hub)
        acks = bus.subscribe(keys.metrics_ack_all(RUN))
        service = MetricsService(MemoryBus(hub), RUN, cfg, tmp_path, db_path=tmp_path / "metrics.sqlite")
        task = asyncio.create_task(service.run())
        await _state(bus)
        commits.clear()
        for robot in ROBOTS:  # one burst: all three in the inbox before metrics runs again
            await bus.publish(keys.telemetry_record(RUN, robot), _record(robot, 1))
        seen = []
        for ack in await _take(acks, 3):
            assert isinstance(ack, m.RowsAck)
            seen.append((ack.robot_id, ack.ids, _durable_records(tmp_path / "metrics.sqlite")))
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return seen

    seen = asyncio.run(scenario())
    assert commits == [0]  # one commit for the burst, with none of it durable before
    assert seen == [("r1", ["record/1"], 3), ("r2", ["record/1"], 3), ("r3", ["record/1"], 3)]


def test_a_group_commit_announces_the_round_first_then_acknowledges_once_per_robot(tmp_path: Path) -> None:
    """A whole round in one burst: one fsync, then RoundCommitted (the world waits for it), then
    one RowsAck per robot naming its four rows in arrival order (not twelve single-row acks)."""
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("seed", 7)])

    async def scenario() -> list[m.Message]:
        hub = MemoryHub()
        bus = MemoryBus(hub)
        out = bus.subscribe(keys.metrics_ack_all(RUN), keys.metrics_committed(RUN))
        service = MetricsService(MemoryBus(hub), RUN, cfg, tmp_path, db_path=tmp_path / "metrics.sqlite")
        task = asyncio.create_task(service.run())
        await _state(bus)
        await _publish_round(bus, 1, (100, None))  # all twelve in the inbox before metrics runs again
        got = await _take(out, 4)
        await asyncio.sleep(0.05)
        got += queued(out)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return got

    got = asyncio.run(scenario())
    assert got[0] == m.RoundCommitted(round=1)
    assert _acked(got[1:]) == [
        (robot, ["ticks/1", "record/1", "summary/1", "llm/1/boundary"]) for robot in ROBOTS
    ]
