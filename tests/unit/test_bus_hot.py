"""services/bus/hot.py: a worker thread takes a subscription's stream over and hands it back (`Hot`),
or its samples are handled where they arrive (`Inline`), with no sample lost, repeated or reordered."""

from __future__ import annotations

import asyncio
import threading

import pytest

from contracts import messages as m
from services.bus import Hot, Inline, Sample, Subscription, taken


def _sample(tick: int, key: str = "k") -> Sample:
    return Sample(key, m.Step(round=1, tick=tick, observation=None, previous=None), size=10)


def _ticks(items: list[Sample]) -> list[int]:
    return [s.message.tick for s in items]  # type: ignore[attr-defined]


def test_the_worker_gets_the_queued_samples_first_then_the_new_ones_and_the_loop_gets_the_rest_back() -> None:
    async def scenario() -> tuple[list[tuple[str, int]], list[int], int]:
        a, b = Subscription(("a",), lambda: None), Subscription(("b",), lambda: None)
        a.offer(_sample(1))
        a.offer(_sample(2))
        b.offer(_sample(10))
        with Hot({"ra": a, "rb": b}) as hot:
            a.offer(_sample(3))
            b.offer(_sample(11))
            took = []
            for _ in range(4):  # the worker takes four: a's 1 and 2, b's 10, a's 3
                tag, item = hot.inbox.get_nowait()
                sample = taken(item)
                assert sample is not None
                took.append((tag, sample.message.tick))  # type: ignore[attr-defined]
            hot.leave("ra", _sample(3))  # one it did not act on: back to the loop, before a's 4
            a.offer(_sample(4))
        a.offer(_sample(5))  # after the exit: the loop's again
        rest = [await a.get(0) for _ in range(3)]
        assert a.queue.empty()
        return took, _ticks(rest), (await b.get(0)).message.tick  # type: ignore[attr-defined]

    took, rest, left_on_b = asyncio.run(scenario())
    assert took == [("ra", 1), ("ra", 2), ("rb", 10), ("ra", 3)]
    assert rest == [3, 4, 5]  # the one left, the one never taken, the one after the exit
    assert left_on_b == 11


def test_queued_bytes_follow_the_samples_to_the_worker_and_back() -> None:
    async def scenario() -> tuple[int, int]:
        sub = Subscription(("a",), lambda: None)
        sub.offer(_sample(1))
        with Hot({"r": sub}) as hot:
            during = sub.queued_bytes
            hot.leave("r", taken(hot.inbox.get_nowait()[1]))  # type: ignore[arg-type]
        return during, sub.queued_bytes

    assert asyncio.run(scenario()) == (0, 10)


def test_a_pending_item_is_verified_and_decoded_only_when_taken_and_a_rejected_one_is_dropped() -> None:
    calls: list[int] = []

    def pending(tick: int | None):  # type: ignore[no-untyped-def]
        def check() -> Sample | None:
            calls.append(tick or 0)
            return None if tick is None else _sample(tick)

        return check

    async def scenario() -> list[int]:
        sub = Subscription(("a",), lambda: None)
        with Hot({"r": sub}) as hot:
            hot.inbox.put(("r", pending(1)))
            hot.inbox.put(("r", pending(None)))  # rejected at the edge (the bus counted it)
            hot.inbox.put(("r", pending(2)))
            assert calls == []
        return [(await sub.get(0)).message.tick for _ in range(2)]  # type: ignore[attr-defined]

    assert asyncio.run(scenario()) == [1, 2]
    assert calls == [1, 0, 2]


def test_a_failed_subscription_cannot_be_taken_over() -> None:
    sub = Subscription(("a",), lambda: None)
    sub.fail(RuntimeError("gone"))
    hot = Hot({"r": sub})
    with pytest.raises(RuntimeError, match=r"^gone$"), hot:
        pass
    assert hot.inbox.empty() and sub.worker is None


# -- Inline: samples handled where they arrive -----------------------------------------------------
def _taking(below: int, seen: list[tuple[str, int]]):  # type: ignore[no-untyped-def]
    """A handler that takes the samples of ticks below `below` (and records what it saw)."""

    def handle(tag: str, sample: Sample) -> bool:
        tick = sample.message.tick  # type: ignore[attr-defined]
        seen.append((tag, tick))
        return bool(tick < below)

    return handle


def _drain(inline: Inline) -> list[tuple[str, int]]:
    out = []
    while not inline.empty():
        tag, item = inline.get_nowait()
        sample = taken(item)
        assert sample is not None
        out.append((tag, sample.message.tick))  # type: ignore[attr-defined]
        inline.done(tag)
    return out


def test_inline_handles_while_the_handler_takes_and_queues_the_first_it_refuses_and_all_after_it() -> None:
    seen: list[tuple[str, int]] = []
    inline = Inline(_taking(3, seen))
    for tick in (1, 2, 3, 1, 2):  # 3 refused; the 1 and 2 after it would be taken, but wait behind it
        inline.put(("a", _sample(tick)))
    assert seen == [("a", 1), ("a", 2), ("a", 3)]  # the handler never saw the two behind the refusal
    assert (inline.handled, inline.passed) == (2, 3) and inline.queued.is_set()
    assert _drain(inline) == [("a", 3), ("a", 1), ("a", 2)]  # in arrival order, for the owner
    inline.put(("a", _sample(2)))  # the owner took them all: inline again
    assert (inline.handled, inline.passed) == (3, 3) and inline.empty()


def test_inline_keeps_the_order_per_tag_only() -> None:
    seen: list[tuple[str, int]] = []
    inline = Inline(_taking(5, seen))
    inline.put(("a", _sample(7)))  # refused: a's next ones queue behind it
    inline.put(("a", _sample(1)))
    inline.put(("b", _sample(1)))  # b has nothing queued: taken
    assert seen == [("a", 7), ("b", 1)]
    assert _drain(inline) == [("a", 7), ("a", 1)]


def test_inline_never_waits_for_its_owner_a_sample_that_finds_the_lock_held_is_queued() -> None:
    seen: list[tuple[str, int]] = []
    inline = Inline(_taking(10, seen))
    with inline.lock:  # the owner at work
        putter = threading.Thread(target=inline.put, args=(("a", _sample(1)),))
        putter.start()
        putter.join(5.0)
        assert not putter.is_alive(), "put waited for the owner's lock"
    assert seen == [] and _drain(inline) == [("a", 1)]


def test_inline_keeps_a_handler_error_for_the_owner_and_handles_nothing_more() -> None:
    calls = []

    def handle(tag: str, sample: Sample) -> bool:
        calls.append(sample.message.tick)  # type: ignore[attr-defined]
        raise ValueError("learner broke")

    inline = Inline(handle)
    inline.put(("a", _sample(1)))
    inline.put(("b", _sample(2)))  # another tag: still not handled, the error stops it all
    assert calls == [1] and isinstance(inline.error, ValueError) and str(inline.error) == "learner broke"
    assert _drain(inline) == [("a", 1), ("b", 2)]


def test_inline_queues_everything_unverified_until_started_and_verifies_only_what_it_handles() -> None:
    checked: list[int] = []

    def pending(tick: int):  # type: ignore[no-untyped-def]
        def check() -> Sample | None:
            checked.append(tick)
            return _sample(tick)

        return check

    seen: list[tuple[str, int]] = []
    inline = Inline()
    inline.put(("a", pending(1)))
    assert checked == [] and inline.passed == 1  # no handler yet: queued as it came
    inline.start(_taking(10, seen))
    _drain(inline)  # the owner takes it (verified now)
    inline.put(("a", pending(2)))
    inline.put(("a", lambda: None))  # rejected at the edge: neither handled nor queued
    assert checked == [1, 2] and seen == [("a", 2)] and (inline.handled, inline.passed) == (1, 1)
    assert inline.empty()


def test_hot_with_inline_handles_the_queued_samples_first_and_hands_back_the_rest_in_order() -> None:
    async def scenario() -> tuple[list[tuple[str, int]], list[int]]:
        seen: list[tuple[str, int]] = []
        sub = Subscription(("a",), lambda: None)
        sub.offer(_sample(1))  # queued on the loop before the switch
        inline = Inline(_taking(3, seen))
        with Hot({"r": sub}, inline) as hot:
            assert hot.inbox is inline
            sub.offer(_sample(2))  # taken where it arrives
            sub.offer(_sample(3))  # refused: back to the loop
            sub.offer(_sample(1))  # behind it
        sub.offer(_sample(4))  # the loop's again
        return seen, [(await sub.get(0)).message.tick for _ in range(3)]  # type: ignore[attr-defined]

    seen, back = asyncio.run(scenario())
    assert seen == [("r", 1), ("r", 2), ("r", 3)]
    assert back == [3, 1, 4]
