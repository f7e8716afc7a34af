"""The services over the in-memory bus: same classes, same wire format as over Zenoh.

"The bus changes nothing": every configuration gives byte-identical exports to the in-process
runner. Bad messages are counted and dropped; a robot that disappears fails the run clearly.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from contracts import keys
from contracts import messages as m
from services.board import BoardService
from services.bus.memory import MemoryBus, MemoryHub
from services.in_memory import run_in_memory
from services.llm_writers import ThreadedStub
from services.metrics import MetricsService
from services.robot import RobotService
from services.run_dir import EXPORT_FILES, write_run
from services.world import RunFailed, WorldService
from shared.config import ExperimentConfig, generated_roster, resolve_config
from shared.experiment import run_experiment
from shared.llm.stub import StubFaults
from shared.llm.writers import StubPolicyWriter

EXPORTS = EXPORT_FILES


def _cfg(name: str, rounds: int = 5, **extra: object) -> ExperimentConfig:
    return resolve_config(
        name, overrides=[("rounds", rounds), ("max_ticks", 400), ("seed", 11), *extra.items()]
    )


@pytest.mark.parametrize("name", ["C1", "C2", "C3", "C4"])
def test_services_on_memory_bus_equal_in_process(tmp_path: Path, name: str) -> None:
    cfg = _cfg(name, llm={"stub_faults": "garbage=0.2,python_dict=0.2"})
    summary = asyncio.run(run_in_memory(cfg, "mem", tmp_path / "bus"))
    writer = StubPolicyWriter(cfg.seed, StubFaults.parse(cfg.llm.stub_faults))
    write_run(tmp_path / "inproc", run_experiment(cfg, writer, "mem"))
    for name_ in EXPORTS:
        assert (tmp_path / "bus" / name_).read_bytes() == (tmp_path / "inproc" / name_).read_bytes(), name_
    assert summary["records"] == 3 * 5


def test_invalid_messages_are_counted_and_dropped_and_the_run_goes_on(tmp_path: Path) -> None:
    cfg = _cfg("C4", rounds=2)

    async def scenario() -> tuple[int, int]:
        hub = MemoryHub()
        noisy = MemoryBus(hub)
        world_bus = MemoryBus(hub)
        robot_buses = [MemoryBus(hub) for _ in cfg.robots]
        world = WorldService(world_bus, cfg, "bad")
        board = BoardService(MemoryBus(hub), "bad", cfg)
        metrics = MetricsService(MemoryBus(hub), "bad", cfg, tmp_path)
        robots = [
            RobotService(b, "bad", cfg, i, ThreadedStub(StubPolicyWriter(cfg.seed)))
            for i, b in enumerate(robot_buses)
        ]
        tasks = [asyncio.create_task(s.run()) for s in (board, metrics, *robots)]  # type: ignore[attr-defined]
        world_task = asyncio.create_task(world.run())
        await asyncio.sleep(0.05)
        # garbage on keys the world and a robot listen to: not JSON, wrong model, extra field
        noisy.publish_raw(keys.robot_action("bad", "r1"), b"\x00not json")
        noisy.publish_raw(keys.robot_action("bad", "r1"), b'{"round": 1, "tick": 0, "action": "JUMP"}')
        noisy.publish_raw(
            keys.robot_step("bad", "r2"),
            b'{"round": 1, "tick": 0, "observation": null, "previous": null, "x": 1}',
        )
        await world_task
        await asyncio.wait_for(tasks[1], 30)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return world_bus.stats.invalid, robot_buses[1].stats.invalid

    world_invalid, robot_invalid = asyncio.run(scenario())
    assert world_invalid == 2 and robot_invalid == 1
    assert (tmp_path / "records.csv").read_text().count("\n") == 1 + 3 * 2


def test_a_robot_that_disappears_and_does_not_come_back_fails_the_run_clearly(tmp_path: Path) -> None:
    cfg = _cfg("C4", rounds=3)

    async def scenario() -> str:
        hub = MemoryHub()
        world = WorldService(MemoryBus(hub), cfg, "gone")
        world.timeouts.recover_s = 1.0
        services = [
            BoardService(MemoryBus(hub), "gone", cfg),
            MetricsService(MemoryBus(hub), "gone", cfg, tmp_path),
        ]
        robots = [
            RobotService(MemoryBus(hub), "gone", cfg, i, ThreadedStub(StubPolicyWriter(cfg.seed)))
            for i in range(3)
        ]
        tasks = [asyncio.create_task(s.run()) for s in (*services, *robots)]  # type: ignore[attr-defined]
        world_task = asyncio.create_task(world.run())
        status = MemoryBus(hub).subscribe(keys.world_status("gone"))
        while True:  # kill robot r2 once round 2 runs
            sample = await asyncio.wait_for(status.get(), 30)
            assert isinstance(sample.message, m.RunStatus)
            if sample.message.phase == "running" and sample.message.round == 2:
                tasks[3].cancel()  # r2's service task: its liveliness token goes away
                break
        with pytest.raises(RunFailed) as failure:
            await asyncio.wait_for(world_task, 30)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return str(failure.value)

    message = asyncio.run(scenario())
    assert "robot/r2 disappeared" in message and "did not come back" in message


def test_slot_claims_pinned_free_and_refused() -> None:
    cfg = _cfg("C4")

    async def scenario() -> list[m.SlotAssignment]:
        world = WorldService(MemoryBus(MemoryHub()), cfg, "claims")
        out = []
        for claim in (
            m.SlotClaim(instance_id="a", slot=2),
            m.SlotClaim(instance_id="b"),  # unpinned: the highest free slot, 1
            m.SlotClaim(instance_id="a", slot=2),  # a retry gets the same slot
            m.SlotClaim(instance_id="c", slot=1),  # taken by b
            m.SlotClaim(instance_id="d", slot=7),
            m.SlotClaim(instance_id="e"),  # the last free slot, 0
            m.SlotClaim(instance_id="f"),
        ):
            reply = await world._on_claim("k", claim)
            assert isinstance(reply, m.SlotAssignment)
            out.append(reply)
        return out

    a, b, again, taken, outside, e, full = asyncio.run(scenario())
    assert (a.slot, a.robot_id, b.slot, b.robot_id, again.slot) == (2, "r3", 1, "r2", 2)
    assert not taken.granted and "slot 1 is taken" in taken.reason
    assert not outside.granted and "outside the roster 0..2" in outside.reason
    assert e.granted and (e.slot, e.robot_id) == (0, "r1")
    assert not full.granted and "every roster slot is taken" in full.reason


@pytest.mark.parametrize(
    "order",
    [
        ["s1", "s2", 0, 1, 2],  # the scaled robots come up first (compose's race)
        [0, "s1", 1, "s2", 2],
        [2, 1, 0, "s2", "s1"],
    ],
)
def test_scaled_robots_never_take_a_pinned_slot(order: list[object]) -> None:
    """compose --scale: robot-1..3 pin slots 0..2 and two scaled robots claim any slot of a roster
    of 5; in whatever order they come, every claim is granted and the scaled ones get 4 and 3."""
    roster = [slot.model_dump(mode="json") for slot in generated_roster(5)]
    cfg = resolve_config("C4", overrides=[("roster", roster)])

    async def scenario() -> dict[object, m.SlotAssignment]:
        world = WorldService(MemoryBus(MemoryHub()), cfg, "scale")
        replies = {}
        for who in order:
            claim = m.SlotClaim(instance_id=f"i-{who}", slot=who if isinstance(who, int) else None)
            reply = await world._on_claim("k", claim)
            assert isinstance(reply, m.SlotAssignment)
            replies[who] = reply
        return replies

    replies = asyncio.run(scenario())
    assert all(r.granted for r in replies.values()), {w: r.reason for w, r in replies.items()}
    assert [replies[p].slot for p in (0, 1, 2)] == [0, 1, 2]
    first, second = (w for w in order if isinstance(w, str))
    assert (replies[first].slot, replies[second].slot) == (4, 3)
    assert replies[first].robot_id == "r5"


def _http_writer(**settings: object):  # type: ignore[no-untyped-def]
    """Robots whose LLM client talks HTTP to the real stub app (in-process ASGI transport)."""
    import httpx

    from services.llm_client import HttpPolicyWriter
    from services.llm_stub import StubServerSettings, create_app
    from shared.config import LlmEndpoint

    retries = int(settings.pop("max_retries", 3))  # type: ignore[call-overload]
    app = create_app(StubServerSettings(**settings))  # type: ignore[arg-type]

    def factory(cfg: ExperimentConfig, slot: int) -> HttpPolicyWriter:
        endpoint = LlmEndpoint(base_url="http://stub/v1", max_retries=retries, backoff_s=0.0, timeout_s=0.5,
                               response_format="none")  # as a run's robots call the stub  # fmt: skip
        return HttpPolicyWriter(endpoint, cfg.seed, transport=httpx.ASGITransport(app=app))

    return factory


def _calls(path: Path) -> list[dict[str, object]]:
    import json

    return [json.loads(line) for line in (path / "llm_calls.jsonl").read_text().splitlines()]


def test_robots_over_http_to_the_stub_equal_in_process(tmp_path: Path) -> None:
    cfg = _cfg("C4", rounds=3)
    asyncio.run(run_in_memory(cfg, "http", tmp_path / "http", _http_writer(seed=cfg.seed)))
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), "http"))
    for name in ("records.csv", "ticks.csv", "llm_transcripts.jsonl"):
        assert (tmp_path / "http" / name).read_bytes() == (tmp_path / "inproc" / name).read_bytes(), name
    assert all(c["http_status"] == 200 and c["retries"] == 0 for c in _calls(tmp_path / "http"))


@pytest.mark.parametrize("fault", ["http_429", "http_500", "malformed", "timeout"])
def test_transport_faults_are_retried_and_recorded(tmp_path: Path, fault: str) -> None:
    """Over real HTTP to a stub server on 127.0.0.1 (timeouts need a real socket)."""
    from services.llm_client import HttpPolicyWriter
    from services.llm_stub import StubServerSettings, background_server
    from shared.config import LlmEndpoint

    cfg = _cfg("C3", rounds=3)
    settings = StubServerSettings(seed=cfg.seed, port=0, timeout_sleep_s=1.0, **{fault: 0.5})  # type: ignore[arg-type]
    with background_server(settings) as base_url:

        def writer(cfg: ExperimentConfig, slot: int) -> HttpPolicyWriter:
            endpoint = LlmEndpoint(base_url=base_url, max_retries=3, backoff_s=0.0, timeout_s=0.3)
            return HttpPolicyWriter(endpoint, cfg.seed)

        asyncio.run(run_in_memory(cfg, "faulty", tmp_path, writer))
    calls = _calls(tmp_path)
    assert len(calls) == 9
    assert any(int(c["retries"]) > 0 for c in calls)  # type: ignore[call-overload]
    for call in calls:  # a call either succeeded (perhaps after retries) or fell back
        assert (call["fallback"] == "none") == (call["error"] is None)


def test_an_llm_that_always_fails_falls_back_as_the_paper_says(tmp_path: Path) -> None:
    cfg = _cfg("C4", rounds=3)
    asyncio.run(
        run_in_memory(cfg, "down", tmp_path, _http_writer(seed=cfg.seed, http_500=1.0, max_retries=1))
    )
    calls = _calls(tmp_path)
    assert all(c["http_status"] == 500 and c["retries"] == 1 and c["parsed"] is False for c in calls)
    assert [c["fallback"] for c in calls if c["stage"] == "init"] == ["default"] * 3
    assert {c["fallback"] for c in calls if c["stage"] == "refine"} == {"previous"}
    records = (tmp_path / "records.csv").read_text().splitlines()[1:]
    sources = [line.split(",")[-4] for line in records]
    assert sources == ["fallback_default"] * 3 + ["fallback_previous"] * 6


def test_each_rounds_first_commit_hint_asks_metrics_at_once_and_repeats_are_rate_limited() -> None:
    """A RoundCommitted (or ExportsWritten) is a hint anyone could forge: repeats of one hint make
    the world ask metrics at most every 0.2 s, but the first hint of the next round is never held
    back by the round before (on a quiet machine rounds commit < 0.2 s apart: one shared limit
    left every other commit to the world's 1 s poll, ~14 s of a 30-round run)."""
    world = WorldService(MemoryBus(MemoryHub()), resolve_config("C4"), "hints")
    clock = [100.0]
    world._now = lambda: clock[0]  # type: ignore[method-assign]
    asked = []
    hints = [(0.0, ("round", 1)), (0.05, ("round", 1)), (0.08, ("round", 2)), (0.1, ("round", 2)),
             (0.27, ("round", 2)), (0.29, ("round", 2)), (0.3, "exports"), (0.31, "exports")]  # fmt: skip
    for t, about in hints:
        clock[0] = 100.0 + t
        asked.append(world._hint_due(about))
    assert asked == [True, False, True, False, False, True, True, False]
