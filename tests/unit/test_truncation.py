"""Replies cut at max_tokens (issue #23 item 8): detected from finish_reason, recorded on the call's
row, kept by a replay, counted in the report's accounting; and the local endpoint's max_tokens
sized from the reply schema."""

from __future__ import annotations

import orjson

from services.llm_client.reading import parse_completion
from services.local_model import (
    ENDPOINT_MAX_TOKENS,
    ENDPOINT_TEXT_MAX_CHARS,
    local_endpoint,
    reply_token_bound,
)
from shared.config import resolve_config
from shared.exports import llm_call_line
from shared.llm.recorded import RecordedPolicyWriter
from shared.llm.writers import LlmResponse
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
