"""services.bus.core.Hot: a worker thread takes a subscription's stream over and hands it back,
with no sample lost, repeated or reordered."""

from __future__ import annotations

import asyncio

import pytest

from contracts import messages as m
from services.bus import Hot, Sample, Subscription, taken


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
