"""The seam every experiment tracker sits behind (issue #23 item 1), and what it is sent.

BenchMARL, CleanRL, SB3 and RLlib log to TensorBoard, W&B or MLflow; a run here logs its committed
rows to whichever of them `track` names, through one small protocol: the run's configuration and
provenance once (`log_params`), then one step per committed round (`log_round`) of scalars per
robot. What a round's scalars are is a pure function of its committed rows (`round_scalars`), so
the metrics service (the one consumer of committed rows: a distributed run logs once) and the
in-process runner log the same values, and a test can compare them with records.csv.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Protocol

from contracts import messages as m
from shared.robot.ucb import Arm

ARMS: tuple[str, ...] = tuple(arm.value for arm in Arm)
"""The UCB arms in their fixed order: `ucb_arm` is logged as the arm's index in it."""


class Tracker(Protocol):
    """One backend: takes the hyperparameters once and a step per committed round."""

    name: str

    def log_params(self, params: Mapping[str, str | int | float | bool]) -> None: ...

    def log_round(self, step: int, scalars: Mapping[str, float]) -> None: ...

    def close(self) -> None: ...


def flat_params(doc: Mapping[str, Any], prefix: str = "") -> dict[str, str | int | float | bool]:
    """A nested document (config.json with its provenance) as dotted keys of scalar values;
    a list becomes its JSON-ish text (the roster, the obstacles), None the string `None`."""
    out: dict[str, str | int | float | bool] = {}
    for key, value in doc.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flat_params(value, f"{name}."))
        elif isinstance(value, bool | int | float | str):
            out[name] = value
        else:
            out[name] = str(value)
    return out


def _number(value: float | int | bool | None) -> float | None:
    if value is None:
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def round_scalars(
    records: Sequence[m.RecordRow], calls: Iterable[m.LlmCallRow], arm_counts: dict[str, dict[str, int]]
) -> dict[str, float]:
    """One committed round's scalars: per robot `<robot>/<name>` for success, completion tick,
    return, ε, loss, the UCB arm (its index in ARMS) and how often each arm was advised so far
    (`arm_counts`, updated here: the caller keeps it across rounds), and the LLM calls of the
    round (latency, tokens, cost, parsed, fallback; tick calls summed); then the team's success
    rate and cost. A value the round has not (no loss under the rule controller) is left out."""
    out: dict[str, float] = {}
    by_robot: dict[str, list[m.LlmCallRow]] = {}
    for call in calls:
        by_robot.setdefault(call.robot_id, []).append(call)
    for r in records:
        rid = r.robot_id
        values: dict[str, float | None] = {
            "success": _number(r.success),
            "finish_tick": _number(r.finish_tick),
            "return": _number(r.episode_reward),
            "epsilon": _number(r.epsilon_end),
            "loss": _number(r.mean_loss),
            "ucb_arm": None if r.ucb_arm is None else float(ARMS.index(r.ucb_arm)),
        }
        if r.ucb_arm is not None:
            counts = arm_counts.setdefault(rid, dict.fromkeys(ARMS, 0))
            counts[r.ucb_arm] += 1
        for arm, n in arm_counts.get(rid, {}).items():
            values[f"ucb_count/{arm}"] = float(n)
        robot_calls = by_robot.get(rid, [])
        boundary = [c for c in robot_calls if c.tick is None]
        if boundary:
            call = boundary[0]
            values["llm/latency_ms"] = _number(call.latency_ms)
            values["llm/tokens"] = float((call.prompt_tokens or 0) + (call.completion_tokens or 0))
            values["llm/parsed"] = float(call.parsed)
            values["llm/fallback"] = float(call.fallback != "none")
        if robot_calls:
            values["llm/cost_usd"] = math.fsum(c.cost_usd for c in robot_calls)
            ticks = [c for c in robot_calls if c.tick is not None]
            if ticks:
                values["llm/tick_calls"] = float(len(ticks))
                values["llm/tick_tokens"] = float(sum((c.prompt_tokens or 0) + (c.completion_tokens or 0)
                                                      for c in ticks))  # fmt: skip
        out.update({f"{rid}/{name}": v for name, v in values.items() if v is not None})
    if records:
        out["team/success_rate"] = sum(r.success for r in records) / len(records)
        costs = [v for k, v in out.items() if k.endswith("/llm/cost_usd")]
        out["team/llm_cost_usd"] = math.fsum(costs)
    return out
