"""The bus seam: failing a subscription, typed dispatch, typed query handlers and replies."""

from __future__ import annotations

import asyncio
import logging

import pytest

from contracts import keys
from contracts import messages as m
from services.bus import (
    BusError,
    Dispatch,
    Sample,
    Subscription,
    query_handler,
    query_typed,
    query_until,
)
from services.bus.memory import MemoryBus, MemoryHub
from tests.helpers import Lost, run_status

RUN = "bus"


# -- Subscription.fail ---------------------------------------------------------------------
def test_fail_raises_in_a_waiting_get_and_in_every_later_get() -> None:
    async def scenario() -> None:
        bus = MemoryBus(MemoryHub())
        sub = bus.subscribe(keys.world_status(RUN))
        waiting = asyncio.create_task(sub.get())
        await asyncio.sleep(0)
        assert not waiting.done()
        sub.fail(Lost("robot/r2 disappeared"))
        with pytest.raises(Lost, match="r2 disappeared"):
            await asyncio.wait_for(waiting, 1)
        with pytest.raises(Lost):
            await sub.get()
        with pytest.raises(Lost):
            await sub.get(timeout=0.01)  # raises at once, not a timeout
        await bus.publish(keys.world_status(RUN), run_status())  # arrives after the failure
        with pytest.raises(Lost):
            await sub.get()
        with pytest.raises(Lost):
            await anext(sub)
        with pytest.raises(Lost):
            await sub.receive(m.RunStatus)

    asyncio.run(scenario())


def test_fail_comes_after_the_samples_already_queued_and_the_first_failure_wins() -> None:
    async def scenario() -> None:
        bus = MemoryBus(MemoryHub())
        sub = bus.subscribe(keys.world_status(RUN))
        for i in (1, 2):
            await bus.publish(keys.world_status(RUN), run_status(round_index=i))
        sub.fail(Lost("first"))
        sub.fail(Lost("second"))
        await bus.publish(keys.world_status(RUN), run_status(round_index=3))  # after the failure: dropped
        for i in (1, 2):  # in stream order, as if the failure were one more sample
            sample = await sub.get()
            assert isinstance(sample.message, m.RunStatus) and sample.message.round == i
        for _ in range(2):
            with pytest.raises(Lost, match="first"):
                await sub.get(timeout=1)
        assert bus.stats.overflow == 0

    asyncio.run(scenario())


def test_fail_wakes_every_waiting_getter_and_leaves_other_subscriptions_alone() -> None:
    async def scenario() -> None:
        bus = MemoryBus(MemoryHub())
        sub = bus.subscribe(keys.world_status(RUN))
        other = bus.subscribe(keys.world_status(RUN))
        getters = [asyncio.create_task(sub.get()) for _ in range(3)]
        await asyncio.sleep(0)
        sub.fail(Lost("gone"))
        results = await asyncio.wait_for(asyncio.gather(*getters, return_exceptions=True), 1)
        assert all(isinstance(r, Lost) for r in results)
        await bus.publish(keys.world_status(RUN), run_status("done"))
        sample = await other.get(timeout=1)
        assert isinstance(sample.message, m.RunStatus) and sample.message.phase == "done"

    asyncio.run(scenario())


def test_a_full_subscription_can_still_be_failed() -> None:
    async def scenario() -> None:
        sub = Subscription(("x",), lambda: None, maxsize=1)
        assert sub.offer(Sample("x", run_status()))
        assert not sub.offer(Sample("x", run_status()))  # full: the bus counts an overflow
        sub.fail(Lost("gone"))
        assert (await sub.get()).key == "x"
        with pytest.raises(Lost):
            await sub.get()
        with pytest.raises(Lost):
            await sub.get()

    asyncio.run(scenario())


def test_get_without_failure_is_unchanged() -> None:
    async def scenario() -> None:
        bus = MemoryBus(MemoryHub())
        sub = bus.subscribe(keys.world_status(RUN))
        with pytest.raises(TimeoutError):
            await sub.get(timeout=0.01)
        for i in range(3):
            await bus.publish(keys.world_status(RUN), run_status(round_index=i))
        rounds = [(await sub.get()).message for _ in range(3)]
        assert [r.round for r in rounds if isinstance(r, m.RunStatus)] == [0, 1, 2]

    asyncio.run(scenario())


# -- receive -------------------------------------------------------------------------------
def test_receive_skips_and_counts_other_types() -> None:
    async def scenario() -> tuple[m.RunStatus, int]:
        sub = Subscription(("x",), lambda: None)
        sub.queue.put_nowait(Sample("x", m.BoundaryStart(policy_round=1, tokens_spent=0)))
        sub.queue.put_nowait(Sample("x", run_status("done")))
        return await sub.receive(m.RunStatus, timeout=1), sub.unexpected.count

    status, unexpected = asyncio.run(scenario())
    assert status.phase == "done" and unexpected == 1


# -- Dispatch ------------------------------------------------------------------------------
def test_dispatch_routes_by_type_in_arrival_order_until_a_result(caplog: pytest.LogCaptureFixture) -> None:
    seen: list[str] = []

    async def on_boundary(key: str, msg: m.BoundaryStart) -> None:
        await asyncio.sleep(0.01)  # a slow handler still finishes before the next sample
        seen.append(f"boundary {msg.policy_round}")

    async def on_status(key: str, msg: m.RunStatus) -> str | None:
        seen.append(f"status {msg.phase}")
        return msg.phase if msg.phase == "done" else None

    async def scenario() -> tuple[str, int]:
        bus = MemoryBus(MemoryHub())
        sub = bus.subscribe(keys.world_status(RUN), keys.world_boundary(RUN), keys.world_round_end(RUN))
        dispatch = Dispatch[str]("test").on(m.BoundaryStart, on_boundary).on(m.RunStatus, on_status)
        await bus.publish(keys.world_boundary(RUN), m.BoundaryStart(policy_round=1, tokens_spent=0))
        await bus.publish(keys.world_status(RUN), run_status("running"))
        for k in range(3):  # no handler: counted, logged once (bounded rate), not fatal
            await bus.publish(keys.world_round_end(RUN), m.RoundEnd(round=k + 1, outcomes=[], tokens_spent=0))
        await bus.publish(keys.world_boundary(RUN), m.BoundaryStart(policy_round=2, tokens_spent=0))
        await bus.publish(keys.world_status(RUN), run_status("done"))
        await bus.publish(keys.world_status(RUN), run_status("failed"))  # never reached
        return await asyncio.wait_for(dispatch.run(sub), 1), dispatch.unexpected.count

    with caplog.at_level(logging.WARNING, logger="crossllm.bus"):
        result, unexpected = asyncio.run(scenario())
    assert result == "done"
    assert seen == ["boundary 1", "status running", "boundary 2", "status done"]
    assert unexpected == 3
    warnings = [r for r in caplog.records if "RoundEnd" in r.getMessage()]
    assert len(warnings) == 1  # the first at once; the other two wait for the next summary line
    assert "rejected 1 message(s)" in warnings[0].getMessage()
    assert "world/round_end unexpected_type x1" in warnings[0].getMessage()


def test_dispatch_refuses_two_handlers_for_one_type() -> None:
    async def handler(key: str, msg: m.RunStatus) -> None:
        return None

    dispatch = Dispatch[str]("test").on(m.RunStatus, handler)
    with pytest.raises(ValueError, match="two handlers"):
        dispatch.on(m.RunStatus, handler)


def test_dispatch_of_one_sample_returns_the_handler_result() -> None:
    async def on_status(key: str, msg: m.RunStatus) -> str | None:
        return f"{key}:{msg.phase}"

    async def scenario() -> tuple[str | None, str | None]:
        dispatch = Dispatch[str]("test").on(m.RunStatus, on_status)
        known = await dispatch(Sample("k", run_status("done")))
        unknown = await dispatch(Sample("k", m.BoundaryStart(policy_round=1, tokens_spent=0)))
        return known, unknown

    assert asyncio.run(scenario()) == ("k:done", None)


# -- typed queries -------------------------------------------------------------------------
def test_query_handler_answers_none_to_a_request_of_another_type() -> None:
    async def on_claim(key: str, request: m.SlotClaim) -> m.Message:
        return m.SlotAssignment(instance_id=request.instance_id, granted=True, slot=0, robot_id="r1")

    async def scenario() -> tuple[m.Message | None, m.Message | None]:
        handler = query_handler(m.SlotClaim, on_claim)
        good = await handler("k", m.SlotClaim(instance_id="a"))
        wrong = await handler("k", m.ConfigQuery(requester="a"))
        return good, wrong

    good, wrong = asyncio.run(scenario())
    assert isinstance(good, m.SlotAssignment) and good.instance_id == "a"
    assert wrong is None


def test_query_typed_returns_the_replies_of_the_model() -> None:
    async def on_claim(key: str, request: m.SlotClaim) -> m.Message:
        return m.SlotAssignment(instance_id=request.instance_id, granted=True, slot=1, robot_id="r2")

    async def scenario() -> list[m.SlotAssignment]:
        hub = MemoryHub()
        MemoryBus(hub).serve(keys.world_claim(RUN), query_handler(m.SlotClaim, on_claim))
        claim = m.SlotClaim(instance_id="me")
        return await query_typed(MemoryBus(hub), keys.world_claim(RUN), claim, m.SlotAssignment)

    (reply,) = asyncio.run(scenario())
    assert (reply.instance_id, reply.slot, reply.robot_id) == ("me", 1, "r2")


def test_query_until_retries_until_an_accepted_reply_and_names_what_it_waited_for() -> None:
    answers = iter(["other", "other", "me"])  # two replies for someone else, then ours

    async def on_claim(key: str, request: m.SlotClaim) -> m.Message:
        return m.SlotAssignment(instance_id=next(answers), granted=True, slot=2, robot_id="r3")

    async def scenario() -> m.SlotAssignment:
        hub = MemoryHub()
        MemoryBus(hub).serve(keys.world_claim(RUN), query_handler(m.SlotClaim, on_claim))
        return await query_until(
            MemoryBus(hub), keys.world_claim(RUN), m.SlotClaim(instance_id="me"), m.SlotAssignment, 10.0,
            "no slot assignment", accept=lambda r: r.instance_id == "me",
        )  # fmt: skip

    reply = asyncio.run(scenario())
    assert (reply.instance_id, reply.slot) == ("me", 2)
    assert next(answers, None) is None  # exactly three queries were made

    async def nobody() -> m.SlotAssignment:
        claim = m.SlotClaim(instance_id="me")
        return await query_until(
            MemoryBus(MemoryHub()), keys.world_claim(RUN), claim, m.SlotAssignment, 0.0, "no slot assignment"
        )

    with pytest.raises(BusError, match=r"^no slot assignment within 0 s$"):
        asyncio.run(nobody())


def test_query_until_pauses_10_ms_first_then_doubles_up_to_200_ms(monkeypatch: pytest.MonkeyPatch) -> None:
    """The answer at start-up is often a few ms away: the first retry comes after 10 ms, then
    20, 40, 80, 160 and 200 ms from then on (hand-computed doubling, capped)."""
    import services.bus.core as core

    pauses: list[float] = []
    real_sleep = asyncio.sleep

    async def recorded(delay: float) -> None:
        pauses.append(delay)
        await real_sleep(0)

    monkeypatch.setattr(core.asyncio, "sleep", recorded)
    answers = iter([None] * 7 + ["me"])  # seven tries without our answer, then ours

    async def on_claim(key: str, request: m.SlotClaim) -> m.Message | None:
        who = next(answers)
        return None if who is None else m.SlotAssignment(instance_id=who, granted=True, slot=1, robot_id="r2")

    async def scenario() -> m.SlotAssignment:
        hub = MemoryHub()
        MemoryBus(hub).serve(keys.world_claim(RUN), query_handler(m.SlotClaim, on_claim))
        return await query_until(
            MemoryBus(hub),
            keys.world_claim(RUN),
            m.SlotClaim(instance_id="me"),
            m.SlotAssignment,
            60.0,
            "slot",
        )

    assert asyncio.run(scenario()).instance_id == "me"
    assert pauses == [0.01, 0.02, 0.04, 0.08, 0.16, 0.2, 0.2]
