"""The deterministic stub LLM: determinism, mode semantics, parseability and fault modes."""

from __future__ import annotations

import ast
import json
from collections.abc import Iterator
from typing import Any

import pytest

from shared.llm.stub import (
    FAULT_KINDS,
    NO_FAULTS,
    PAPER_PERSONALITIES,
    StubFaults,
    derived_personality,
    estimate_tokens,
    personality_for,
    read_context,
    stub_reply,
)
from shared.llm.stub.context import find_context
from shared.policy.parsing import parse_policy_reply
from shared.policy.schema import (
    DEFAULT_POLICY,
    NUMERIC_FIELDS,
    POLICY_FIELDS,
    POLICY_RANGES,
    TEXT_FIELDS,
    sanitize_policy,
)
from tests.helpers import FAST_POLICY, MIDDLE_POLICY, context_messages, init_context, refine_context

MODELS = (*PAPER_PERSONALITIES, "some-other-model-7B")
MODES = (
    None,
    "KEEP_CURRENT",
    "ADOPT_BEST_SHARED",
    "SMALL_MUTATION",
    "EXPLORE_NEW",
    "HYBRID_WITH_BEST",
)


def reply_obj(text: str) -> dict[str, Any]:
    """Local extraction: strip fences and prose, json.loads the outermost object."""
    start, end = text.find("{"), text.rfind("}")
    assert start != -1 and end > start, text
    value = json.loads(text[start : end + 1])
    assert isinstance(value, dict)
    return value


def write(seed: int, model: str, ctx: dict[str, Any] | None, faults: StubFaults = NO_FAULTS) -> str:
    return stub_reply(seed, model, context_messages(ctx), faults)


def policy_fields(text: str) -> dict[str, Any]:
    obj = reply_obj(text)
    return {name: obj[name] for name in POLICY_FIELDS}


def width(name: str) -> float:
    lo, hi = POLICY_RANGES[name]
    return hi - lo


def spans(text: str) -> Iterator[str]:
    for i, ch in enumerate(text):
        if ch == "{":
            for j in range(i + 1, len(text)):
                if text[j] == "}":
                    yield text[i : j + 1]


def any_dict_recoverable(text: str) -> bool:
    for span in spans(text):
        for load in (json.loads, ast.literal_eval):
            try:
                if isinstance(load(span), dict):
                    return True
            except (ValueError, SyntaxError):
                pass
    return False


# --- determinism ---------------------------------------------------------------------------------


def test_same_inputs_same_text() -> None:
    faults = StubFaults.parse("all=0.3")
    for model in MODELS:
        for ctx in (
            init_context(),
            refine_context("EXPLORE_NEW"),
            refine_context(None, board=False),
        ):
            assert write(7, model, ctx, faults) == write(7, model, ctx, faults)


def test_different_seed_or_model_differs() -> None:
    for ctx in (init_context(), refine_context("SMALL_MUTATION")):
        assert write(1, "Phi-4", ctx) != write(2, "Phi-4", ctx)
        assert policy_fields(write(1, "Phi-4", ctx)) != policy_fields(write(2, "Phi-4", ctx))
        replies = {write(1, model, ctx) for model in MODELS}
        assert len(replies) == len(MODELS)


# --- modes ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", MODELS)
def test_keep_current_returns_current_exactly(model: str) -> None:
    for seed in range(5):
        assert policy_fields(write(seed, model, refine_context("KEEP_CURRENT"))) == MIDDLE_POLICY


@pytest.mark.parametrize("model", MODELS)
def test_adopt_best_shared(model: str) -> None:
    assert policy_fields(write(3, model, refine_context("ADOPT_BEST_SHARED"))) == FAST_POLICY
    # No best shared policy yet: keep the current one.
    ctx = refine_context("ADOPT_BEST_SHARED", best_shared=None)
    assert policy_fields(write(3, model, ctx)) == MIDDLE_POLICY


def mean_normalised_move(model: str, mode: str, seeds: range) -> float:
    total = 0.0
    for seed in seeds:
        new = policy_fields(write(seed, model, refine_context(mode)))
        total += sum(abs(new[n] - MIDDLE_POLICY[n]) / width(n) for n in NUMERIC_FIELDS)
    return total / (len(seeds) * len(NUMERIC_FIELDS))


@pytest.mark.parametrize("model", MODELS)
def test_small_mutation_is_bounded_and_explore_moves_farther(model: str) -> None:
    seeds = range(40)
    for seed in seeds:
        new = policy_fields(write(seed, model, refine_context("SMALL_MUTATION")))
        for name in NUMERIC_FIELDS:
            assert abs(new[name] - MIDDLE_POLICY[name]) <= 0.12 * width(name) + 1e-3, (seed, name)
    small = mean_normalised_move(model, "SMALL_MUTATION", seeds)
    far = mean_normalised_move(model, "EXPLORE_NEW", seeds)
    assert 0.005 < small < 0.08
    assert far > 3 * small


@pytest.mark.parametrize("model", MODELS)
def test_hybrid_mixes_current_and_best(model: str) -> None:
    took_own = took_best = False
    for seed in range(20):
        new = policy_fields(write(seed, model, refine_context("HYBRID_WITH_BEST")))
        for name in NUMERIC_FIELDS:
            lo, hi = sorted((MIDDLE_POLICY[name], FAST_POLICY[name]))
            assert lo - 1e-3 <= new[name] <= hi + 1e-3
            took_own |= new[name] == MIDDLE_POLICY[name]
            took_best |= new[name] == FAST_POLICY[name]
        for name in ("far_misaligned", "far_aligned"):
            assert new[name] == FAST_POLICY[name]
        for name in ("near_misaligned", "near_aligned"):
            assert new[name] == MIDDLE_POLICY[name]
        assert new != MIDDLE_POLICY and new != FAST_POLICY
    assert took_own and took_best


def test_hybrid_without_best_is_a_small_mutation() -> None:
    for seed in range(10):
        new = policy_fields(write(seed, "Phi-4", refine_context("HYBRID_WITH_BEST", best_shared=None)))
        for name in NUMERIC_FIELDS:
            assert abs(new[name] - MIDDLE_POLICY[name]) <= 0.12 * width(name) + 1e-3


def test_local_history_moves_back_toward_best_own() -> None:
    """C1 (mode null, no board): a slower last round pulls the policy back toward best_own."""
    history = [
        {"round": 1, "policy": FAST_POLICY, "success": True, "finish_tick": 45},
        {"round": 2, "policy": MIDDLE_POLICY, "success": True, "finish_tick": 90},
    ]
    ctx = refine_context(
        None,
        board=False,
        history=history,
        best_own={"round": 1, "finish_tick": 45, "policy": FAST_POLICY},
    )
    for seed in range(10):
        new = policy_fields(write(seed, "Llama-3.1-70B-Instruct", ctx))
        before = sum(abs(MIDDLE_POLICY[n] - FAST_POLICY[n]) / width(n) for n in NUMERIC_FIELDS)
        after = sum(abs(new[n] - FAST_POLICY[n]) / width(n) for n in NUMERIC_FIELDS)
        assert after < 0.6 * before
        regions = [n for n in POLICY_FIELDS if n not in NUMERIC_FIELDS]
        assert sum(new[n] != FAST_POLICY[n] for n in regions) <= 1  # best's actions, rarely one mutated
    text = write(0, "Llama-3.1-70B-Instruct", ctx)
    assert "best own" in reply_obj(text)["rationale"]


def test_init_follows_the_personality() -> None:
    for model in MODELS:
        preferred = personality_for(model).preferred.as_dict()
        new = policy_fields(write(0, model, init_context()))
        for name in NUMERIC_FIELDS:
            assert abs(new[name] - preferred[name]) <= 0.25 * width(name)


# --- parseability under NO_FAULTS ----------------------------------------------------------------


def all_contexts() -> Iterator[dict[str, Any] | None]:
    yield None
    yield init_context()
    for mode in MODES:
        yield refine_context(mode)
        yield refine_context(mode, board=False)
    yield refine_context(None, board=False, history=[], best_own=None)
    yield refine_context("SMALL_MUTATION", current_policy=None)


@pytest.mark.parametrize("model", MODELS)
def test_every_clean_reply_parses_and_sanitizes_cleanly(model: str) -> None:
    for ctx in all_contexts():
        for seed in range(4):
            text = write(seed, model, ctx)
            obj = reply_obj(text)
            assert parse_policy_reply(text) == obj
            _, report = sanitize_policy(obj)
            assert report.clamped == () and report.defaulted == (), (ctx, text)
            assert set(obj) == set(POLICY_FIELDS) | set(TEXT_FIELDS)
            for name in TEXT_FIELDS:
                assert 0 < len(obj[name]) < 300
            assert "{" not in "".join(obj[n] for n in TEXT_FIELDS)


def test_text_mentions_the_mode() -> None:
    for mode in MODES[1:]:
        obj = reply_obj(write(0, "Phi-4", refine_context(mode)))
        assert mode in obj["rationale"]


def test_output_styles_differ() -> None:
    ctx = refine_context("SMALL_MUTATION")
    llama33 = write(0, "Llama-3.3-70B-Instruct", ctx)
    phi = write(0, "Phi-4", ctx)
    llama31 = write(0, "Llama-3.1-70B-Instruct", ctx)
    assert "```json" in llama33 and not llama33.startswith("{")
    assert phi.startswith("{") and phi.endswith("}")
    assert llama31.startswith("Here is the refined policy:")


def test_missing_or_broken_context_is_an_init_call() -> None:
    assert read_context(context_messages(None)).stage == "init"
    broken = [{"role": "user", "content": "<context>\n{not json\n</context>"}]
    assert read_context(broken).stage == "init"
    assert read_context([]).stage == "init"
    text = stub_reply(0, "Phi-4", broken)
    assert sanitize_policy(reply_obj(text))[1].defaulted == ()


def test_context_is_read_from_the_last_user_message() -> None:
    msgs = context_messages(refine_context("KEEP_CURRENT"))
    msgs.insert(1, {"role": "user", "content": f"<context>{json.dumps(init_context())}</context>"})
    assert read_context(msgs).mode == "KEEP_CURRENT"


def test_the_last_parseable_block_of_the_message_is_the_context() -> None:
    """Blocks end at the first closing tag after their opening one; whitespace around a block's
    JSON does not matter; an unclosed block is no block."""
    say = lambda text: [{"role": "user", "content": text}]  # noqa: E731
    assert find_context(
        say('<context> \n{"stage":"init"}\t\n</context> and <context>{"stage":"refine"}')
    ) == {"stage": "init"}
    two = '<context>{"mode":"A"}</context> x <context>\n{"mode":"B"}\n</context> <context>{bad</context>'
    assert find_context(say(two)) == {"mode": "B"}  # the last one that parses
    nested = '<context><context>{"a":1}</context></context>'
    assert find_context(say(nested)) is None  # "<context>{..." up to the first closing tag is not JSON
    assert find_context(say('<context>[1, 2]</context><context>{"a":1}</context>')) == {"a": 1}
    assert find_context(say('<context>{"a":1}</context><context>[1]</context>')) == {"a": 1}
    assert find_context(say("no block at all")) is None and find_context([]) is None


# --- faults --------------------------------------------------------------------------------------


def faulted(kind: str, seed: int, model: str = "Llama-3.3-70B-Instruct") -> str:
    return write(seed, model, refine_context("SMALL_MUTATION"), StubFaults.parse(f"{kind}=1.0"))


@pytest.mark.parametrize("model", MODELS)
def test_prose_fault_keeps_the_same_policy(model: str) -> None:
    for seed in range(5):
        text = faulted("prose", seed, model)
        clean = write(seed, model, refine_context("SMALL_MUTATION"))
        assert text != clean and clean in text
        assert parse_policy_reply(text) == reply_obj(clean)


@pytest.mark.parametrize("model", MODELS)
def test_python_dict_fault(model: str) -> None:
    for seed in range(5):
        text = faulted("python_dict", seed, model)
        literal = text[text.find("{") : text.rfind("}") + 1]
        value = ast.literal_eval(literal)
        assert isinstance(value, dict) and value["notes"] is None and value["within_ranges"] is True
        with pytest.raises(json.JSONDecodeError):
            json.loads(literal)
        recovered = parse_policy_reply(text)
        assert recovered is not None
        assert sanitize_policy(recovered)[1].defaulted == ()


@pytest.mark.parametrize("model", MODELS)
def test_missing_fields_fault(model: str) -> None:
    for seed in range(10):
        obj = reply_obj(faulted("missing_fields", seed, model))
        missing = set(POLICY_FIELDS) - set(obj)
        assert 1 <= len(missing) <= 4
        assert set(sanitize_policy(obj)[1].defaulted) == missing


@pytest.mark.parametrize("model", MODELS)
def test_out_of_range_fault(model: str) -> None:
    for seed in range(10):
        obj = reply_obj(faulted("out_of_range", seed, model))
        _, report = sanitize_policy(obj)
        assert report.clamped and report.defaulted == ()
        for name in report.clamped:
            lo, hi = POLICY_RANGES[name]
            assert not lo <= obj[name] <= hi


@pytest.mark.parametrize("model", MODELS)
def test_garbage_fault(model: str) -> None:
    for seed in range(12):
        text = faulted("garbage", seed, model)
        assert text.strip()
        assert parse_policy_reply(text) is None, text
        assert not any_dict_recoverable(text), text


def test_fault_rates_follow_the_probabilities() -> None:
    faults = StubFaults.parse("garbage=0.3,prose=0.2")
    n = 300
    garbage = prose = 0
    for seed in range(n):
        text = write(seed, "Phi-4", refine_context("SMALL_MUTATION"), faults)
        garbage += parse_policy_reply(text) is None
        prose += text.startswith("Sure!")
    assert abs(garbage / n - 0.3) < 0.08
    assert abs(prose / n - 0.2) < 0.08


def test_no_faults_pick_nothing_and_full_faults_always_pick() -> None:
    import numpy as np

    rng = np.random.default_rng(0)
    assert all(NO_FAULTS.pick(rng) is None for _ in range(50))
    every = StubFaults.parse("all=1")
    assert all(every.pick(rng) in FAULT_KINDS for _ in range(200))


def test_fault_spec_parsing() -> None:
    assert StubFaults.parse("") == NO_FAULTS
    assert StubFaults.parse("none") == NO_FAULTS
    assert StubFaults.parse(" garbage=0.2 , python_dict=0.1 ") == StubFaults(garbage=0.2, python_dict=0.1)
    assert StubFaults.parse("all=0.1") == StubFaults(*(0.1,) * len(FAULT_KINDS))
    assert StubFaults.parse("garbage=0.5,all=0.1").garbage == 0.5
    assert StubFaults.parse("all=0.1,garbage=0.5").garbage == 0.5
    spec = "prose=0.25,garbage=0.5"
    assert StubFaults.parse(StubFaults.parse(spec).to_spec()) == StubFaults.parse(spec)
    assert NO_FAULTS.to_spec() == "none" and not NO_FAULTS.any


@pytest.mark.parametrize(
    ("spec", "names"),
    [
        ("garbage", "'garbage'"),
        ("junk=0.1", "'junk'"),
        ("garbage=lots", "'lots'"),
        ("garbage=1.5", "'1.5'"),
        ("garbage=-0.1", "'-0.1'"),
        ("garbage=nan", "'nan'"),
        ("garbage=0.1,,prose=0.1", "empty part"),
        ("garbage=0.1,garbage=0.2", "'garbage'"),
    ],
)
def test_fault_spec_errors_name_the_bad_part(spec: str, names: str) -> None:
    with pytest.raises(ValueError, match=names):
        StubFaults.parse(spec)


def test_fault_probabilities_are_validated() -> None:
    with pytest.raises(ValueError, match="garbage"):
        StubFaults(garbage=2.0)


# --- personalities and tokens --------------------------------------------------------------------


def test_personalities_are_distinct_and_derived_ones_stable() -> None:
    personas = [personality_for(m) for m in PAPER_PERSONALITIES]
    assert len({p.preferred for p in personas}) == 3
    assert len({p.style for p in personas}) == 3
    steps = sorted(p.preferred.step_size for p in personas)
    assert steps[-1] - steps[0] >= 1.0  # aggressive vs cautious
    assert derived_personality("x-model") == derived_personality("x-model")
    assert personality_for("x-model") != personality_for("y-model")
    for persona in [*personas, personality_for("x-model")]:
        _, report = sanitize_policy(persona.preferred.as_dict())
        assert report.clamped == ()
        assert persona.preferred.near_step_size < persona.preferred.step_size


def test_estimate_tokens() -> None:
    assert estimate_tokens("") == 0
    assert estimate_tokens("a") == 1
    assert estimate_tokens("abcd" * 25) == 25
    assert estimate_tokens("x" * 401) == 101
    assert DEFAULT_POLICY.step_size == 1.5  # the policy module stays untouched by the stub


def test_prompt_ranges_and_actions_are_respected() -> None:
    ranges = {name: list(bounds) for name, bounds in POLICY_RANGES.items()}
    ranges["step_size"] = [0.8, 1.2]
    allowed = ["FORWARD", "FORWARD_SMALL", "TURN_AND_FORWARD"]
    for mode in ("SMALL_MUTATION", "EXPLORE_NEW"):
        for seed in range(10):
            for ctx in (
                init_context(ranges=ranges, actions=allowed),
                refine_context(mode, ranges=ranges, actions=allowed, current_policy=DEFAULT_POLICY.as_dict()),
            ):
                new = policy_fields(write(seed, "Phi-4", ctx))
                assert 0.8 <= new["step_size"] <= 1.2
                if ctx["stage"] == "init" or mode == "EXPLORE_NEW":
                    for name in ("far_misaligned", "far_aligned", "near_misaligned"):
                        assert new[name] in allowed or new[name] == DEFAULT_POLICY.as_dict()[name]


@pytest.mark.parametrize(
    "junk",
    [
        {"stage": "refine", "history": "lots", "best_own": [1], "best_shared": {"policy": 3}},
        {"stage": 5, "mode": "WHATEVER", "current_policy": {"step_size": "2.5"}, "goal": "here"},
        {"history": [None, {"round": "x", "policy": {"far_aligned": "FORWARD"}}], "ranges": 7},
        {"stage": "refine", "mode": "HYBRID_WITH_BEST", "robot_id": "r{1}", "policy_round": 1e9},
    ],
)
def test_junk_context_never_breaks_the_stub(junk: dict[str, Any]) -> None:
    text = write(0, "Llama-3.1-70B-Instruct", junk)
    _, report = sanitize_policy(reply_obj(text))
    assert report.clamped == () and report.defaulted == ()
