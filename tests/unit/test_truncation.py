"""Replies cut at max_tokens (issue #23 item 8): detected from finish_reason, recorded on the call's
row, kept by a replay, counted in the report's accounting; and the local endpoint's max_tokens
sized from the reply schema."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import orjson

from crossllm.report.build import build_report
from services.llm_client.reading import parse_completion
from services.local_model import (
    ENDPOINT_MAX_TOKENS,
    ENDPOINT_TEXT_MAX_CHARS,
    local_endpoint,
    reply_token_bound,
)
from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.exports import llm_call_line
from shared.llm.recorded import RecordedPolicyWriter
from shared.llm.writers import LlmRequest, LlmResponse, StubPolicyWriter
from shared.metrics.report_data import account_llm_calls
from shared.robot.agent import RobotAgent
from shared.robot.boundary import install_reply


def _body(finish: str, content: str = '{"step_size": 2') -> bytes:
    choice = {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": finish}
    return orjson.dumps({"choices": [choice], "usage": {"prompt_tokens": 10, "completion_tokens": 300}})


def test_finish_reason_length_marks_a_reply_truncated() -> None:
    cut = parse_completion(200, _body("length"))
    whole = parse_completion(200, _body("stop"))
    assert LlmResponse(text="x", extra=cut.extra).truncated  # type: ignore[union-attr]
    assert not LlmResponse(text="x", extra=whole.extra).truncated  # type: ignore[union-attr]
    assert not LlmResponse(text=None).truncated  # no reply, nothing cut


def test_the_row_records_the_cut_and_a_replay_keeps_it() -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("max_ticks", 50)])
    agent = RobotAgent(cfg, 0)
    request = agent.init_request()
    cut = LlmResponse(text='{"step_size": 2.0, "mission": "go go go', completion_tokens=300,
                      extra={"finish_reason": "length"})  # fmt: skip
    row = install_reply(agent, request, cut).row
    assert row.truncated and llm_call_line(row)["truncated"] is True
    assert row.parsed is False and row.fallback == "default"  # cut mid-JSON: nothing to recover
    transcript = {"robot_id": "r1", "round": 1, "stage": "init", "messages": row.messages, "reply": row.reply}
    replayed = RecordedPolicyWriter.from_rows([transcript], [llm_call_line(row)]).complete(request)
    assert replayed.truncated
    assert not install_reply(agent, request, LlmResponse(text="{}")).row.truncated


def test_the_accounting_counts_truncated_replies() -> None:
    rows = [{"truncated": True}, {"truncated": False}, {"truncated": True}, {}]  # {}: a row from before
    assert account_llm_calls(rows).truncated == 2
    assert account_llm_calls([]).truncated == 0


def test_local_max_tokens_is_sized_from_the_reply_schema() -> None:
    # 230 structure tokens + 4 text fields x 64 characters at one token each + 48 of whitespace
    assert reply_token_bound(64) == 534
    assert reply_token_bound(120) == 758
    assert ENDPOINT_TEXT_MAX_CHARS == 64 and ENDPOINT_MAX_TOKENS == 534
    endpoint = local_endpoint("http://127.0.0.1:1/v1")
    assert (endpoint["max_tokens"], endpoint["schema_text_max_chars"]) == (534, 64)


class _CutsR1:
    """The stub's replies, r1's marked as cut at max_tokens (the text itself left whole)."""

    def __init__(self, seed: int) -> None:
        self.stub = StubPolicyWriter(seed)

    def complete(self, request: LlmRequest) -> LlmResponse:
        reply = self.stub.complete(request)
        if request.robot_id != "r1":
            return reply
        return dataclasses.replace(reply, extra={"finish_reason": "length"})


def test_the_report_s_accounting_shows_the_truncated_calls(tmp_path: Path) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("max_ticks", 60)])
    write_run(tmp_path / "run", run_experiment(cfg, _CutsR1(cfg.seed), "cut"))
    text = build_report([tmp_path / "run"], tmp_path / "report").markdown.read_text()
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if "Truncated at max_tokens" in line)
    column = [cell.strip() for cell in lines[at].split("|")].index("Truncated at max_tokens")
    table = lines[at + 2 : lines.index("", at)]  # the accounting table's rows, after its rule line
    cells = {row.split("|")[1].strip(): row.split("|")[column].strip() for row in table}
    assert [cells[name] for name in cells if name.startswith("Llama-3.3")] == ["2"]  # r1's two calls
    assert [cells[name] for name in cells if name.startswith("Phi-4")] == ["0"]
    assert "LLM: stub" in text  # the Runs table names the advisor
