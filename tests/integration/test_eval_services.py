"""Evaluation rollouts through the services (issue #11 item 1) over the in-memory bus: the same
service classes and wire format as over Zenoh, one loop. The world drives the evaluation episodes
(EvalStep -> EvalAction), metrics stores them as part of the round's commit, the exports equal the
in-process run's byte for byte (evals.csv included), and the training exports equal those of the
run without evaluation. A crash during the evaluation phase replays it idempotently.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from contracts import keys
from contracts import messages as m
from services.bus.memory import MemoryBus
from services.in_memory import run_in_memory
from services.run_dir import write_run
from shared.config import ExperimentConfig, resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.integration.test_recovery_memory import RUN, Harness, run_scenario, running, until
from tests.oracle import check_run

TRAINING = ("records.csv", "ticks.csv", "llm_transcripts.jsonl", "summary.json")
EVAL_CFG = resolve_config(
    "C4", overrides=[("rounds", 3), ("max_ticks", 60), ("seed", 11), ("eval_every", 2), ("eval_episodes", 2)]
)
"""Evaluation after round 2 only (E = 2, K = 3): 2 episodes x 3 robots."""


def _reference(tmp_path: Path, cfg: ExperimentConfig, name: str) -> Path:
    out = tmp_path / name
    write_run(out, run_experiment(cfg, StubPolicyWriter(cfg.seed), RUN))
    return out


def _same(a: Path, b: Path, names: tuple[str, ...]) -> None:
    for name in names:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


@pytest.mark.parametrize("name", ["C1", "C3", "C4"])
def test_services_evaluate_exactly_as_in_process(tmp_path: Path, name: str) -> None:
    cfg = resolve_config(name, overrides=[("rounds", 4), ("max_ticks", 200), ("seed", 7), ("eval_every", 2),
                                          ("eval_episodes", 2)])  # fmt: skip
    asyncio.run(run_in_memory(cfg, "mem", tmp_path / "bus"))
    write_run(tmp_path / "inproc", run_experiment(cfg, StubPolicyWriter(cfg.seed), "mem"))
    plain = cfg.model_copy(update={"eval_every": 0})
    write_run(tmp_path / "plain", run_experiment(plain, StubPolicyWriter(cfg.seed), "mem"))
    _same(tmp_path / "bus", tmp_path / "inproc", (*TRAINING, "llm_calls.jsonl", "evals.csv"))
    _same(tmp_path / "bus", tmp_path / "plain", (*TRAINING, "llm_calls.jsonl"))
    assert len((tmp_path / "bus" / "evals.csv").read_text().splitlines()) == 1 + 2 * 2 * 3
    verdict = check_run(tmp_path / "bus")
    assert not verdict.problems, verdict.text()
    assert verdict.checked["eval episodes"] == 12


def test_a_robot_killed_during_the_evaluation_has_its_round_replayed_then_the_evaluation(
    tmp_path: Path,
) -> None:
    """r2 dies after answering evaluation tick 3 of episode 1 (after round 2): it restores the
    checkpoint from before round 2, the world replays its round 2, then reruns the whole
    evaluation; every export equals the uninterrupted in-process run's."""
    reference = _reference(tmp_path, EVAL_CFG, "reference")

    async def body(h: Harness) -> None:
        answers = h.spy(keys.robot_eval_action(RUN, "r2"))
        await h.start_all()
        await until(
            answers, lambda a: isinstance(a, m.EvalAction) and (a.round, a.episode, a.tick) == (2, 1, 3)
        )
        await h.kill("r2")
        robot = await h.start_robot(1)
        assert robot.stage == ("policy", 2)
        assert await h.finish() == "done"
        assert h.world is not None and h.world.replays == 1

    h = run_scenario(tmp_path, body, cfg=EVAL_CFG)
    _same(h.out_dir, reference, (*TRAINING, "evals.csv"))
    assert h.calls("r2") == [[1, 2], [3]]  # policy 2 from its checkpoint, not from the LLM again
    assert not check_run(h.out_dir).problems


def test_a_world_killed_during_the_evaluation_resumes_from_the_last_commit(tmp_path: Path) -> None:
    reference = _reference(tmp_path, EVAL_CFG, "reference")

    async def body(h: Harness) -> None:
        answers = h.spy(keys.robot_eval_action(RUN, "r1"))
        await h.start_all()
        await until(answers, lambda a: isinstance(a, m.EvalAction) and (a.round, a.episode) == (2, 2))
        await h.kill("world")
        again = h.spy(keys.world_status(RUN))
        h.start_world()
        await until(again, running(2))  # round 1 was committed: round 2 and its evaluation again
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body, cfg=EVAL_CFG)
    _same(h.out_dir, reference, (*TRAINING, "evals.csv"))


class EvalsTwiceAndForged(MemoryBus):
    """The world's bus: every EvalBatch delivered twice, then a forged one with another outcome."""

    async def publish(self, key: str, message: m.Message) -> None:
        await super().publish(key, message)
        if isinstance(message, m.EvalBatch):
            await super().publish(key, message)
            first = message.rows[0]  # a valid row with another outcome
            other = {"success": True} if not first.success else {"finish_tick": first.finish_tick - 1}
            rows = [first.model_copy(update=other), *message.rows[1:]]
            await super().publish(key, message.model_copy(update={"rows": rows}))


def test_duplicated_and_conflicting_eval_batches_keep_the_first(tmp_path: Path) -> None:
    reference = _reference(tmp_path, EVAL_CFG, "reference")

    async def body(h: Harness) -> None:
        h.start_metrics()
        h.start_board()
        h.start_world(bus=EvalsTwiceAndForged(h.hub))
        for slot in range(3):
            await h.start_robot(slot)
        assert await h.finish() == "done"

    h = run_scenario(tmp_path, body, cfg=EVAL_CFG)
    _same(h.out_dir, reference, (*TRAINING, "evals.csv"))
    doc = json.loads((h.out_dir / "rejections.json").read_text())
    counts = {(c["key"], c["reason"]): c["count"] for c in doc["services"]["metrics"]["counts"]}
    assert counts.get(("world/evals", "conflict"), 0) >= 1  # the forged batch; the repeat is no-op
    assert ("world/evals", "duplicate") not in counts


def test_an_eval_step_out_of_sequence_is_rejected_without_touching_the_robot(tmp_path: Path) -> None:
    """An EvalStep for a round the robot is not between (its last tick, its RoundEnd) is counted
    and dropped: no EvalAction, and the run still equals the reference."""
    reference = _reference(tmp_path, EVAL_CFG, "reference")

    async def body(h: Harness) -> None:
        status = h.spy(keys.world_status(RUN))
        answers = h.spy(keys.robot_eval_action(RUN, "r1"))
        await h.start_all()
        await until(status, running(1))
        obs = m.ObservationMsg(x=0.0, y=0.0, heading=0.0, distance=10.0, angle_error=0.0)
        forged = h.bus()
        await forged.publish(keys.robot_eval_step(RUN, "r1"), m.EvalStep(round=2, episode=1, tick=0,
                                                                         observation=obs))  # fmt: skip
        await forged.publish(keys.robot_eval_step(RUN, "r1"), m.EvalStep(round=1, episode=1, tick=0,
                                                                         observation=obs))  # fmt: skip
        assert await h.finish() == "done"
        rejected = h.robots["r1"].rejections.counts
        assert rejected.get(("robot/*/eval_step", "out_of_sequence"), 0) >= 2
        first = await until(answers, lambda a: isinstance(a, m.EvalAction))
        assert isinstance(first, m.EvalAction) and first.round == 2 and first.episode == 1

    h = run_scenario(tmp_path, body, cfg=EVAL_CFG)
    _same(h.out_dir, reference, (*TRAINING, "evals.csv"))
