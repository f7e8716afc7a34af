"""Experiment tracking through the metrics service (issue #23 item 1), on the in-memory bus: the
committed rounds in TensorBoard's event files equal records.csv, a restarted metrics service logs
no step twice, a missing library is one clear error, and the round scalars by hand."""

from __future__ import annotations

import asyncio
import importlib.util
from pathlib import Path
from typing import Any

import pytest

from contracts import messages as m
from services.bus.memory import MemoryBus, MemoryHub
from services.in_memory import run_in_memory
from services.metrics import MetricsService, open_store
from services.run_dir import STORE_FILE
from services.tracking import RunTracking, TrackerMissing, check_available
from services.tracking.base import flat_params, round_scalars
from shared.config import resolve_config
from tests.tracking_readers import assert_series_match, expected_from_records, tensorboard_scalars


def _cfg(**over: Any) -> Any:
    return resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 30), ("track", ["tensorboard"]),
                                           *over.items()])  # fmt: skip


def test_the_committed_rounds_reach_tensorboard_once_even_after_a_restart(tmp_path: Path) -> None:
    cfg = _cfg()
    asyncio.run(run_in_memory(cfg, "tb", tmp_path))
    got, written = tensorboard_scalars(tmp_path)
    want = expected_from_records(tmp_path)
    assert_series_match(got, want, "tensorboard")
    assert written == sum(len(steps) for steps in got.values())  # each (tag, step) written once
    assert sorted(got["r1/success"]) == [1, 2, 3]

    async def restarted() -> None:  # metrics comes back over the same store: rounds 1..3 committed
        service = MetricsService(MemoryBus(MemoryHub()), "tb", cfg, tmp_path)
        service.store = open_store(tmp_path / STORE_FILE, "tb")
        service.tracking = await service.open_tracking()
        try:
            await service._advance()
            assert service.committed == 3
        finally:
            service.tracking.close()
            service.store.close()

    asyncio.run(restarted())
    again, written_again = tensorboard_scalars(tmp_path)
    assert again == got and written_again == written  # nothing logged a second time


def test_a_missing_tracker_library_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "wandb" else real(n, *a))
    check_available(["tensorboard"])
    with pytest.raises(TrackerMissing) as caught:
        check_available(["tensorboard", "wandb"])
    assert str(caught.value) == (
        "--track wandb needs the 'track' extra (wandb is not installed): pip install 'crossllm[track]'"
    )
    with pytest.raises(TrackerMissing, match="--track neptune: unknown tracker; trackers are tensorboard"):
        check_available(["neptune"])


def test_a_failing_tracker_is_dropped_and_the_others_go_on(tmp_path: Path) -> None:
    tracking = RunTracking([], tmp_path, "x")

    class Broken:
        name = "broken"

        def log_round(self, step: int, scalars: Any) -> None:
            raise OSError("disk gone")

    class Kept:
        name = "kept"

        def __init__(self) -> None:
            self.steps: list[int] = []

        def log_round(self, step: int, scalars: Any) -> None:
            self.steps.append(step)

    kept = Kept()
    tracking.trackers = [Broken(), kept]  # type: ignore[list-item]
    tracking.round(1, [], [])
    tracking.round(2, [], [])
    assert kept.steps == [1, 2] and tracking.trackers == [kept]


def _record(rid: str, k: int, arm: str | None, success: bool, **over: Any) -> m.RecordRow:
    base: dict[str, Any] = dict(
        run_id="x", config="C4", seed=0, robot_id=rid, model="Phi-4", round=k, success=success,
        finish_tick=40, start_distance=59.5, lower_bound=20, ucb_arm=arm, ucb_credit=None, next_arm=None,
        step_size=1.0, near_step_size=0.5, max_turn_deg=30.0, align_threshold_deg=10.0, near_distance=3.0,
        far_misaligned="TURN_ONLY", far_aligned="FORWARD", near_misaligned="TURN_ONLY",
        near_aligned="FORWARD", policy_source="llm", episode_reward=-1.5, epsilon_end=0.9, mean_loss=None,
    )  # fmt: skip
    return m.RecordRow(**{**base, **over})


def _call(rid: str, k: int, tick: int | None = None, **over: Any) -> m.LlmCallRow:
    base: dict[str, Any] = dict(
        robot_id=rid, model="Phi-4", round=k, stage="tick" if tick is not None else "refine", mode="",
        latency_ms=120.0, prompt_tokens=100, completion_tokens=20, http_status=200, retries=0, parsed=True,
        fallback="none", error=None, policy_source="llm", clamped=[], defaulted=[], messages=[], reply="{}",
        tick=tick, cost_usd=0.25,
    )  # fmt: skip
    return m.LlmCallRow(**{**base, **over})


def test_round_scalars_by_hand() -> None:
    counts: dict[str, dict[str, int]] = {}
    one = round_scalars([_record("r1", 1, None, True)], [_call("r1", 1)], counts)
    assert one["r1/success"] == 1.0 and one["r1/finish_tick"] == 40.0 and one["r1/return"] == -1.5
    assert "r1/loss" not in one and "r1/ucb_arm" not in one  # no loss, no arm in round 1
    assert (one["r1/llm/tokens"], one["r1/llm/cost_usd"], one["r1/llm/parsed"], one["r1/llm/fallback"]) == (
        120.0, 0.25, 1.0, 0.0,
    )  # fmt: skip
    records = [_record("r1", 2, "SMALL_MUTATION", False), _record("r2", 2, "KEEP_CURRENT", True)]
    calls = [_call("r1", 2, parsed=False, fallback="previous", cost_usd=0.5),
             _call("r1", 2, tick=3, cost_usd=0.125), _call("r2", 2)]  # fmt: skip
    two = round_scalars(records, calls, counts)
    assert two["r1/ucb_arm"] == 2.0  # SMALL_MUTATION is the third arm
    assert two["r1/ucb_count/SMALL_MUTATION"] == 1.0 and two["r1/ucb_count/KEEP_CURRENT"] == 0.0
    assert two["r1/llm/cost_usd"] == 0.625  # the boundary call 0.5 + the tick call 0.125
    assert (two["r1/llm/tick_calls"], two["r1/llm/tick_tokens"]) == (1.0, 120.0)
    assert (two["r1/llm/parsed"], two["r1/llm/fallback"]) == (0.0, 1.0)
    assert two["team/success_rate"] == 0.5 and two["team/llm_cost_usd"] == 0.875
    three = round_scalars([_record("r1", 3, "SMALL_MUTATION", True)], [], counts)
    assert three["r1/ucb_count/SMALL_MUTATION"] == 2.0  # counted across rounds


def test_flat_params() -> None:
    doc = {"seed": 3, "llm": {"backend": "stub", "endpoint": None}, "goal": [10, -5], "board": True}
    assert flat_params(doc) == {"seed": 3, "llm.backend": "stub", "llm.endpoint": "None", "goal": "[10, -5]",
                                "board": True}  # fmt: skip


@pytest.mark.parametrize("where", ["flag", "config file", "campaign"])
def test_a_tracker_not_installed_is_a_usage_error_before_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    """`crossllm run --track wandb` (or a config file's `track`, or `campaign --track`) without
    wandb: exit 2 and one line saying what to install, before any directory is made."""
    from click.testing import CliRunner

    from crossllm.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "wandb" else real(n, *a))
    out = tmp_path / "run"
    (tmp_path / "c.json").write_text('{"track": ["wandb"]}')
    args = {
        "flag": ["run", "--in-process", "--rounds", "1", "--out", str(out), "--track", "wandb"],
        "config file": ["run", "--in-process", "--rounds", "1", "--out", str(out), "--config-file",
                        str(tmp_path / "c.json")],
        "campaign": ["campaign", "--in-process", "--config", "C4", "--seeds", "0", "--rounds", "1", "--out",
                     str(out), "--track", "wandb"],
    }[where]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2, result.output
    missing = "--track wandb needs the 'track' extra (wandb is not installed): pip install 'crossllm[track]'"
    assert missing in result.output
    assert not out.exists()
