"""Duplicate and out-of-order delivery into metrics, the board and the robot (issue #13 item 2).

SPEC 8: rounds are transactions; a receiver treats a duplicate as a no-op. The expectations are
counted by hand from the rows each scenario sends: a replayed row never adds a row, a row that
arrives out of order lands in the same place as in order (exports sorted by round, tick, roster
slot; boards in roster order), and the first row of a key wins over a different second one.
Everything runs on the in-memory bus, no processes.
"""

from __future__ import annotations

import asyncio
import csv
import json
from pathlib import Path
from typing import Any

from contracts import keys
from contracts import messages as m
from services.board import BoardService
from services.bus import Subscription
from services.bus.memory import MemoryBus, MemoryHub
from services.metrics import MetricsService
from services.robot import Outbox, RobotService
from shared.config import ExperimentConfig, resolve_config
from shared.llm.writers import LlmRequest, LlmResponse
from shared.policy.schema import Action
from shared.robot.agent import start_pose
from shared.wire import motion_of, observation_msg, outcome_msg, transition_msg
from shared.world.rollout import Rollout
from tests.helpers import queued, take_acked

RUN = "glue-deliv"
ROBOTS = ("r1", "r2", "r3")
POLICY: dict[str, Any] = dict(
    step_size=2.0, near_step_size=0.5, max_turn_deg=30.0, align_threshold_deg=10.0, near_distance=5.0,
    far_misaligned="TURN_AND_FORWARD", far_aligned="FORWARD", near_misaligned="TURN_ONLY",
    near_aligned="FORWARD_SMALL",
)  # fmt: skip


def _cfg(rounds: int = 2, **over: Any) -> ExperimentConfig:
    return resolve_config("C4", overrides=[("rounds", rounds), ("seed", 3), *over.items()])


MODELS = {slot.robot_id: slot.model for slot in _cfg().robots}
TICKS = {"r1": 2, "r2": 3, "r3": 1}  # rows per robot-round batch


# -- hand-built rows ---------------------------------------------------------------------------------
def _tick(robot: str, k: int, t: int) -> m.TickRow:
    return m.TickRow(
        run_id=RUN, robot_id=robot, round=k, tick=t, x=0.0, y=float(t), heading=0.0, action="FORWARD",
        turn_deg=0.0, forward=1.0, x_next=0.0, y_next=t + 1.0, heading_next=0.0, distance=50.0 - t,
        angle_error=0.0, distance_next=49.0 - t, angle_error_next=0.0, on_goal_next=False,
        timeout_next=False, reward=-0.01, epsilon=1.0, llm_action="FORWARD",
    )  # fmt: skip


def _batch(robot: str, k: int) -> m.TickBatch:
    return m.TickBatch(robot_id=robot, round=k, rows=[_tick(robot, k, t) for t in range(TICKS[robot])])


def _record(robot: str, k: int, finish_tick: int = 30) -> m.RecordRow:
    return m.RecordRow(
        run_id=RUN, config="C4", seed=3, robot_id=robot, model=MODELS[robot], round=k, success=True,
        finish_tick=finish_tick, start_distance=59.5, lower_bound=20, ucb_arm=None, ucb_credit=None,
        next_arm=None, **POLICY, policy_source="llm", episode_reward=0.5, epsilon_end=1.0, mean_loss=None,
    )  # fmt: skip


def _summary(robot: str, k: int, finish_tick: int = 30, mission: str = "m") -> m.RoundSummaryMsg:
    best = m.BestRecordMsg(robot_id=robot, round=k, finish_tick=finish_tick, policy=m.PolicyFields(**POLICY))
    return m.RoundSummaryMsg(
        slot=ROBOTS.index(robot), robot_id=robot, model=MODELS[robot], round=k, success=True,
        finish_tick=finish_tick, final_x=10.0, final_y=-5.0, final_heading=180.0, final_distance=0.0,
        policy=m.PolicyFields(**POLICY), policy_source="llm", mission=mission, rationale="r",
        expected_dqn_improvement="e", cross_llm_summary="c", current_arm=None, next_arm=None,
        ucb_credit=None, episode_reward=0.5, epsilon=1.0, action_counts={"FORWARD": finish_tick},
        mean_loss=None, best=best,
    )  # fmt: skip


def _call(robot: str, k: int) -> m.LlmCallRow:
    return m.LlmCallRow(
        robot_id=robot, model=MODELS[robot], round=k, stage="init" if k == 1 else "refine", mode="",
        latency_ms=1.0, prompt_tokens=10, completion_tokens=5, http_status=200, retries=0, parsed=True,
        fallback="none", error=None, policy_source="llm", clamped=[], defaulted=[],
        messages=[{"role": "user", "content": "write"}], reply="{}",
    )  # fmt: skip


def _rows(robot: str, k: int) -> dict[str, tuple[str, m.Message]]:
    return {
        "ticks": (keys.telemetry_ticks(RUN, robot), _batch(robot, k)),
        "record": (keys.telemetry_record(RUN, robot), _record(robot, k)),
        "summary": (keys.board_summary(RUN, robot), _summary(robot, k)),
        "llm": (keys.telemetry_llm(RUN, robot), _call(robot, k)),
    }


async def _take(sub: Subscription, n: int) -> list[m.Message]:
    return [(await sub.get(5.0)).message for _ in range(n)]


async def _state(bus: MemoryBus) -> m.MetricsState:
    for _ in range(200):
        replies = await bus.query(keys.metrics_state(RUN), m.MetricsStateQuery(requester="test"))
        if replies and isinstance(replies[0], m.MetricsState):
            return replies[0]
        await asyncio.sleep(0.01)
    raise AssertionError("metrics did not answer its state query")


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


# ---- metrics ---------------------------------------------------------------------------------------
def test_metrics_replayed_and_reordered_rows_give_the_in_order_exports_once(tmp_path: Path) -> None:
    cfg = _cfg(rounds=2)
    assert tuple(s.robot_id for s in cfg.robots) == ROBOTS

    async def scenario() -> tuple[int, dict[str, int], list[m.Message]]:
        hub = MemoryHub()
        bus = MemoryBus(hub)
        acks = bus.subscribe(keys.metrics_ack_all(RUN))
        commits = bus.subscribe(keys.metrics_committed(RUN), keys.metrics_done(RUN))
        world = bus.token(keys.alive(RUN, "world"))
        service = MetricsService(MemoryBus(hub), RUN, cfg, tmp_path)
        task = asyncio.create_task(service.run())
        await _state(bus)
        sent = 0
        # round 1: robots in reverse roster order, kinds in reverse, every row twice in a row
        for robot in reversed(ROBOTS):
            for kind in ("llm", "summary", "record", "ticks"):
                key, row = _rows(robot, 1)[kind]
                await bus.publish(key, row)
                await bus.publish(key, row)
                sent += 2
        # a different record of r2 round 1 (finish 999): kept out, the first one wins
        await bus.publish(keys.telemetry_record(RUN, "r2"), _record("r2", 1, finish_tick=999))
        sent += 1
        await take_acked(acks, sent)  # every copy is acknowledged (a re-sent row is stored already)
        assert await _take(commits, 1) == [m.RoundCommitted(round=1)]
        # round 2 in yet another order, with round-1 rows re-sent in between (already committed)
        sent = 0
        for robot in ("r2", "r3", "r1"):
            for kind in ("ticks", "llm", "record", "summary"):
                await bus.publish(*_rows(robot, 2)[kind])
                await bus.publish(*_rows(robot, 1)[kind])
                sent += 2
        await take_acked(acks, sent)
        done = await _take(commits, 2)
        # after the exports: the whole of round 2 once more changes nothing
        for robot in ROBOTS:
            for key, row in _rows(robot, 2).values():
                await bus.publish(key, row)
        await take_acked(acks, 12)
        state = await _state(bus)
        assert (state.committed, state.missing, state.exports_written) == (2, [], True)
        late = queued(commits)
        assert service.store is not None
        counts = {
            table: int(service.store.db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
            for table in ("records", "summaries", "llm_calls", "ticks", "tick_batches")
        }
        conflicts = sum(
            n for (_, reason), n in service.bus.stats.rejections.counts.items() if reason == "conflict"
        )
        await bus.publish(keys.world_status(RUN), m.RunStatus(phase="done", round=2))
        world.close()
        assert await asyncio.wait_for(task, 5) == "done"
        return conflicts, counts, [*done, *late]

    conflicts, counts, commits = asyncio.run(scenario())
    assert conflicts == 1  # the finish-999 record
    # 3 robots x 2 rounds = 6 records, summaries, boundary calls, batches; ticks 2 (2 + 3 + 1) = 12
    assert counts == {"records": 6, "summaries": 6, "llm_calls": 6, "ticks": 12, "tick_batches": 6}
    assert commits[0] == m.RoundCommitted(round=2)
    assert isinstance(commits[1], m.ExportsWritten)
    assert (commits[1].records, commits[1].ticks, commits[1].llm_calls) == (6, 12, 6)
    assert commits[2:] == []  # no round is committed twice, the exports are announced once
    records = [(r["round"], r["robot_id"], r["finish_tick"]) for r in _csv(tmp_path / "records.csv")]
    assert records == [(k, r, "30") for k in ("1", "2") for r in ROBOTS]  # round, then roster slot
    ticks = [(r["round"], r["tick"], r["robot_id"]) for r in _csv(tmp_path / "ticks.csv")]
    # per round by tick then slot: tick 0 r1 r2 r3, tick 1 r1 r2, tick 2 r2
    per_round = [("0", "r1"), ("0", "r2"), ("0", "r3"), ("1", "r1"), ("1", "r2"), ("2", "r2")]
    assert ticks == [(k, t, r) for k in ("1", "2") for t, r in per_round]
    calls = [json.loads(line) for line in (tmp_path / "llm_calls.jsonl").read_text().splitlines()]
    assert [(c["round"], c["robot_id"]) for c in calls] == [(k, r) for k in (1, 2) for r in ROBOTS]


# ---- the board -------------------------------------------------------------------------------------
def test_board_out_of_order_and_duplicate_summaries_build_each_board_once_in_roster_order() -> None:
    cfg = _cfg(rounds=3)
    service = BoardService(MemoryBus(MemoryHub()), RUN, cfg)

    def add(summary: m.RoundSummaryMsg) -> m.BoardMsg | None:
        return service.add(summary, keys.board_summary(RUN, summary.robot_id))

    # round 1 arrives r3, r3 again, r1, a different r1, then r2; r3 and r1 tie at tick 30
    assert add(_summary("r3", 1, 30, "third")) is None
    assert add(_summary("r3", 1, 30, "third")) is None  # identical re-send: no-op, not a conflict
    assert add(_summary("r1", 1, 30, "first")) is None
    assert add(_summary("r1", 1, 30, "forged")) is None  # a different second one: the first wins
    board = add(_summary("r2", 1, 40, "second"))
    assert board is not None and board.round == 1
    assert [(e.robot_id, e.slot, e.mission) for e in board.entries] == [
        ("r1", 0, "first"), ("r2", 1, "second"), ("r3", 2, "third"),
    ]  # fmt: skip
    # best shared: lowest best-so-far tick, 30 for r1 and r3 -> the tie goes to r1 (roster order)
    assert board.best_shared is not None and board.best_shared.robot_id == "r1"
    # every round-1 summary again, after its board: nothing is rebuilt
    for robot in ROBOTS:
        assert add(_summary(robot, 1, 30, "first" if robot == "r1" else "x")) is None
    assert list(service.boards) == [1] and service.boards[1] == board
    # a summary two rounds ahead is refused (last board 1); round 2 then builds normally
    assert add(_summary("r1", 3)) is None
    assert add(_summary("r2", 2, 25)) is None and add(_summary("r1", 2, 35)) is None
    second = add(_summary("r3", 2, 50))
    assert second is not None and [e.robot_id for e in second.entries] == list(ROBOTS)
    best = second.best_shared
    assert best is not None and (best.robot_id, best.finish_tick) == ("r2", 25)  # lowest: r2's 25
    assert sorted(service.boards) == [1, 2]
    assert service.bus.stats.rejections.counts == {
        ("board/summary/*", "conflict"): 1, ("board/summary/*", "future"): 1,
    }  # fmt: skip


def test_board_publishes_each_board_once_however_often_its_summaries_arrive() -> None:
    cfg = _cfg(rounds=3)

    async def scenario() -> list[m.Message]:
        hub = MemoryHub()
        service = BoardService(MemoryBus(hub), RUN, cfg)
        boards = MemoryBus(hub).subscribe(keys.board_round(RUN))
        for robot in ("r2", "r1", "r2", "r3", "r1", "r3", "r2"):
            await service._on_summary(keys.board_summary(RUN, robot), _summary(robot, 1))
        await asyncio.sleep(0)
        return queued(boards)

    published = asyncio.run(scenario())
    assert len(published) == 1
    (board,) = published
    assert isinstance(board, m.BoardMsg) and [e.robot_id for e in board.entries] == list(ROBOTS)


# ---- the robot -------------------------------------------------------------------------------------
def test_outbox_acks_out_of_order_and_twice_then_redelivers_and_forgets_by_round() -> None:
    box = Outbox()
    for k in (1, 2):
        for key, row in _rows("r1", k).values():
            box.add(key, row)  # type: ignore[arg-type]
    ids = ["ticks/1", "record/1", "summary/1", "llm/1/boundary", "ticks/2", "record/2", "summary/2",
           "llm/2/boundary"]  # fmt: skip
    assert list(box.entries) == ids
    box.ack(["record/2", "ticks/1"])  # round 2's before round 1's
    box.ack(["record/2", "ticks/1", "record/9"])  # twice, and an id it never held
    assert list(box.entries) == ["record/1", "summary/1", "llm/1/boundary", "ticks/2", "summary/2",
                                 "llm/2/boundary"]  # fmt: skip
    assert list(box.delivered) == ["record/2", "ticks/1"]
    # while round 1 is not known committed, its delivered rows are sent again (round 2's are not)
    assert box.redeliver(1) == [_rows("r1", 1)["ticks"]]
    assert box.redeliver(2) == [_rows("r1", 2)["record"], _rows("r1", 1)["ticks"]]
    box.committed(1)
    assert list(box.delivered) == ["record/2"] and box.redeliver(1) == []


class CountingAsyncWriter:
    def __init__(self) -> None:
        self.requests: list[LlmRequest] = []

    async def complete(self, request: LlmRequest) -> LlmResponse:
        self.requests.append(request)
        return LlmResponse(json.dumps(POLICY), prompt_tokens=10, completion_tokens=5)


def test_robot_repeated_and_out_of_order_messages_are_handled_once() -> None:
    # T_max = 2: the robot acts at ticks 0 and 1; the transition of tick 1 is a timeout
    cfg = _cfg(rounds=2, max_ticks=2)

    async def scenario() -> dict[str, Any]:
        hub = MemoryHub()
        writer = CountingAsyncWriter()
        robot = RobotService(MemoryBus(hub), RUN, cfg, 0, writer, resend_s=0.0)
        watch = MemoryBus(hub)
        actions = watch.subscribe(keys.robot_action(RUN, "r1"))
        policy = watch.subscribe(keys.robot_policy(RUN, "r1"))
        rows = watch.subscribe(keys.telemetry_ticks(RUN, "r1"), keys.telemetry_record(RUN, "r1"),
                               keys.board_summary(RUN, "r1"), keys.telemetry_llm(RUN, "r1"))  # fmt: skip
        out: dict[str, Any] = {}
        boundary = keys.world_boundary(RUN)
        await robot._on_boundary_start(boundary, m.BoundaryStart(policy_round=1))
        await robot._on_boundary_start(boundary, m.BoundaryStart(policy_round=1))  # the world repeats it
        out["calls"] = len(writer.requests)
        out["ready"] = [msg.round for msg in queued(policy)]
        out["boundary_rows"] = len(queued(rows))

        rollout = Rollout(
            cfg.world_spec, cfg.goal, cfg.max_ticks, 1, [("r1", start_pose(cfg, cfg.robots[0]))]
        )
        step_key = keys.robot_step(RUN, "r1")
        installed = robot.agent.policy
        pending: m.TransitionMsg | None = None
        answers: list[m.Message] = []
        for tick in (0, 1):
            step = m.Step(
                round=1, tick=tick, observation=observation_msg(rollout.observe("r1")), previous=pending
            )
            await robot._step(step_key, step)
            await robot._step(step_key, step)  # a re-sent Step: the same answer, nothing learned
            got = queued(actions)
            answers.extend(got)
            assert isinstance(got[0], m.ActionMsg) and got[0].action is not None
            action = Action(got[0].action)
            assert motion_of(got[0]) == rollout.policy_motion("r1", action, installed)  # its own policy
            pending = transition_msg(rollout.step("r1", action, motion_of(got[0])))
            rollout.advance_robot("r1")
            if tick == 0:  # a Step from the future (tick 3) is refused and learns nothing
                ahead = m.Step(
                    round=1, tick=3, observation=observation_msg(rollout.observe("r1")), previous=pending
                )
                await robot._step(step_key, ahead)
                out["after_future"] = len(robot.agent.controller.agent.replay)  # type: ignore[attr-defined]
        final = m.Step(round=1, tick=2, observation=None, previous=pending)
        await robot._step(step_key, final)
        await robot._step(step_key, final)
        answers.extend(queued(actions))
        out["answers"] = answers
        out["replay"] = len(robot.agent.controller.agent.replay)  # type: ignore[attr-defined]

        mine = rollout.outcome("r1")
        assert mine is not None and (mine.success, mine.finish_tick) == (False, 2)  # timed out at T_max
        # the other robots' outcomes only have to be there, in roster order
        outcomes = [outcome_msg(mine).model_copy(update={"robot_id": rid}) for rid in ROBOTS]
        end = m.RoundEnd(round=1, outcomes=outcomes)
        await robot._round_end(keys.world_round_end(RUN), end)
        out["rows_first_end"] = sorted(type(msg).__name__ for msg in queued(rows))
        robot.outbox.ack(["record/1", "ticks/1"])
        await robot._round_end(keys.world_round_end(RUN), end)  # the world repeats it
        out["rows_repeat_end"] = sorted(type(msg).__name__ for msg in queued(rows))
        out["history"] = [h["round"] for h in robot.agent.history]
        out["outbox"] = list(robot.outbox.entries)
        out["rejections"] = dict(robot.rejections.counts)
        return out

    out = asyncio.run(scenario())
    assert out["calls"] == 1 and out["ready"] == [1, 1]  # one LLM call, PolicyReady answered twice
    assert out["boundary_rows"] == 1  # its llm_calls row
    actions = out["answers"]
    # ticks 0 and 1 each answered twice with the identical action; tick 2 (terminal) acknowledged twice
    assert [(a.round, a.tick) for a in actions] == [(1, 0), (1, 0), (1, 1), (1, 1), (1, 2), (1, 2)]
    assert actions[0] == actions[1] and actions[2] == actions[3] and actions[4] == actions[5]
    assert actions[4].action is None
    assert out["after_future"] == 0  # the tick-3 Step learned nothing
    assert out["replay"] == 2  # two transitions (ticks 0 and 1), each learned once
    # the first RoundEnd publishes the round's three rows; the repeat re-sends only what metrics
    # acknowledged (and the round is not known committed): record/1 and ticks/1
    assert out["rows_first_end"] == ["RecordRow", "RoundSummaryMsg", "TickBatch"]
    assert out["rows_repeat_end"] == ["RecordRow", "TickBatch"]
    assert out["history"] == [1]  # the round ended once
    assert out["outbox"] == ["llm/1/boundary", "summary/1"]
    assert out["rejections"] == {("robot/*/step", "future"): 1}  # the tick-3 Step
