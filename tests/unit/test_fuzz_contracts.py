"""Fuzzing the wire edge (issue #9, item 2): `registry.decode` on every key pattern of the topic map.

Whatever the bytes on a key, decode returns a message of the key's model or raises InvalidMessage,
never anything else: arbitrary bytes, arbitrary JSON, NaN-like tokens, mutated valid messages (a
field dropped, a type changed, an extra field, another schema version). A payload over its topic's
byte cap (10 MB) and 10,000-deep nesting are rejected on every key before they are parsed. Every
valid message round-trips unchanged. The flood nemesis' never-valid payloads are checked here too.
"""

from __future__ import annotations

import json
import random
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contracts import messages as m
from contracts.registry import TOPICS, InvalidMessage, Topic, decode, decode_as, encode, topic_for
from crossllm.testing.nemesis import flood
from crossllm.testing.nemesis.flood import corruptions

MB = 1024 * 1024
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
ROBOTS = ("r1", "r2", "r3", "r99", "ghost")
REQUEST_TOPICS = [t for t in TOPICS if t.kind == "query"]

json_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
)
json_values = st.recursive(
    json_scalars,
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=12), children, max_size=5)
    ),
    max_leaves=25,
)
topics = st.sampled_from(TOPICS)


def _dumps(value: Any) -> bytes:
    """JSON of any value, big integers and lone surrogates included (as raw bytes: invalid UTF-8)."""
    return json.dumps(value, ensure_ascii=False).encode("utf-8", "surrogatepass")


def _key(topic: Topic, robot: str = "r1") -> str:
    return flood.key_of(topic, "fuzz", robot)


def _decodes_or_rejects(topic: Topic, key: str, payload: bytes) -> m.Message | None:
    """decode's only two outcomes: a message of the topic's model, or InvalidMessage (None)."""
    try:
        msg = decode(key, payload)
    except InvalidMessage as exc:
        assert str(exc), "a rejection says what is wrong"
        return None
    assert isinstance(msg, topic.model), (key, type(msg))
    return msg


def _example_doc(topic: Topic) -> dict[str, Any]:
    return flood.example(topic.model, "fuzz").model_dump(mode="json")


def _reason(exc: InvalidMessage) -> str | None:
    return getattr(exc, "reason", None)


# -- arbitrary input ----------------------------------------------------------------------------------
@FAST
@given(topic=topics, robot=st.sampled_from(ROBOTS), payload=st.binary(max_size=3000))
def test_arbitrary_bytes_decode_to_the_model_or_are_rejected(
    topic: Topic, robot: str, payload: bytes
) -> None:
    _decodes_or_rejects(topic, _key(topic, robot), payload)


@FAST
@given(topic=topics, value=json_values)
def test_arbitrary_json_decodes_to_the_model_or_is_rejected(topic: Topic, value: Any) -> None:
    _decodes_or_rejects(topic, _key(topic), _dumps(value))


@FAST
@given(topic=topics, value=json_values, fields=st.data())
def test_arbitrary_json_objects_shaped_like_the_model_decode_or_are_rejected(
    topic: Topic, value: Any, fields: st.DataObject
) -> None:
    """An object with the model's own field names and arbitrary values: the validation path itself."""
    names = sorted(topic.model.model_fields)
    chosen = fields.draw(st.lists(st.sampled_from(names), unique=True, max_size=len(names)))
    doc = {**_example_doc(topic), **{name: value for name in chosen}}
    _decodes_or_rejects(topic, _key(topic), _dumps(doc))


NAN_LIKE = [b"NaN", b"-NaN", b"Infinity", b"-Infinity", b"inf", b"nan", b"1e999", b"-1e400", b"+1", b"0x10",
            b"01", b".5", b"1.", b"undefined", b"None", b"True", b"'x'"]  # fmt: skip


@FAST
@given(topic=topics, token=st.sampled_from(NAN_LIKE), seed=st.integers(0, 2**32))
def test_nan_like_tokens_as_raw_bytes_are_rejected(topic: Topic, token: bytes, seed: int) -> None:
    doc = _example_doc(topic)
    rng = random.Random(seed)
    payload = corruptions._with_token(doc, rng, token)
    with pytest.raises(InvalidMessage):
        decode(_key(topic), payload)


@FAST
@given(topic=topics, seed=st.integers(0, 2**32), split=st.integers(0, 10_000))
def test_truncated_and_spliced_valid_messages_decode_or_are_rejected(
    topic: Topic, seed: int, split: int
) -> None:
    payload = encode(flood.example(topic.model, "fuzz"))
    cut = split % (len(payload) + 1)
    _decodes_or_rejects(topic, _key(topic), payload[:cut])
    rng = random.Random(seed)
    spliced = bytearray(payload)
    for _ in range(3):
        spliced[rng.randrange(len(spliced))] = rng.randrange(256)
    _decodes_or_rejects(topic, _key(topic), bytes(spliced))


# -- mutated valid messages ---------------------------------------------------------------------------
@FAST
@given(topic=topics, data=st.data())
def test_a_dropped_field_decodes_only_when_it_has_a_default(topic: Topic, data: st.DataObject) -> None:
    doc = _example_doc(topic)
    name = data.draw(st.sampled_from(sorted(doc)))
    del doc[name]
    msg = _decodes_or_rejects(topic, _key(topic), _dumps(doc))
    required = topic.model.model_fields[name].is_required()
    assert (msg is None) == required, (name, required)


@FAST
@given(topic=topics, data=st.data(), seed=st.integers(0, 2**32))
def test_a_field_of_an_incoercible_type_is_rejected(topic: Topic, data: st.DataObject, seed: int) -> None:
    doc = _example_doc(topic)
    name = data.draw(st.sampled_from(sorted(doc)))
    doc[name] = corruptions._incoercible(doc[name])
    with pytest.raises(InvalidMessage):
        decode(_key(topic), _dumps(doc))


@FAST
@given(topic=topics, data=st.data(), value=json_values)
def test_a_field_replaced_by_any_json_value_decodes_or_is_rejected(
    topic: Topic, data: st.DataObject, value: Any
) -> None:
    doc = _example_doc(topic)
    doc[data.draw(st.sampled_from(sorted(doc)))] = value
    _decodes_or_rejects(topic, _key(topic), _dumps(doc))


@FAST
@given(topic=topics, name=st.text(min_size=1, max_size=20), value=json_values)
def test_an_extra_field_is_rejected(topic: Topic, name: str, value: Any) -> None:
    doc = _example_doc(topic)
    if name in doc:
        name = f"{name}_extra"
    doc[name] = value
    with pytest.raises(InvalidMessage):
        decode(_key(topic), _dumps(doc))


@FAST
@given(
    topic=topics,
    version=st.integers(min_value=-(2**40), max_value=2**40).filter(lambda v: v != 1)
    | st.sampled_from(["1", "2", "v1", None, [], {}, 1.5]),
)
def test_another_schema_version_is_rejected(topic: Topic, version: Any) -> None:
    doc = {**_example_doc(topic), "schema_version": version}
    with pytest.raises(InvalidMessage) as rejected:
        decode(_key(topic), _dumps(doc))
    if version in (2, 99):
        assert _reason(rejected.value) in (None, "schema_version")


@settings(max_examples=120, deadline=None)
@given(topic=topics, kind=st.sampled_from([k for k in flood.INVALID_KINDS if k != flood.HUGE]),
       seed=st.integers(0, 2**32), real=st.booleans())  # fmt: skip
def test_the_flooders_never_valid_payloads_are_rejected_on_every_key(
    topic: Topic, kind: str, seed: int, real: bool
) -> None:
    """The flood nemesis counts these as rejections it expects: they must never decode."""
    doc = _example_doc(topic) if real else flood.generic(topic.model).model_dump(mode="json")
    payload = flood.corrupt(kind, doc, topic.model, random.Random(seed))
    with pytest.raises(InvalidMessage):
        decode(_key(topic), payload)


# -- round trips ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("topic", TOPICS, ids=lambda t: flood.pattern_name(t))
def test_a_valid_message_of_every_topic_round_trips_unchanged(topic: Topic) -> None:
    for robot in ("r1", "r2"):
        msg = flood.example(topic.model, "fuzz", robot, round_index=3)
        key = _key(topic, robot)
        assert topic_for(key) is topic
        decoded = decode(key, encode(msg))
        assert decoded == msg and type(decoded) is topic.model
        assert encode(decoded) == encode(msg)


@pytest.mark.parametrize("model", flood.message_models(), ids=lambda model: model.__name__)
def test_every_model_round_trips_unchanged(model: type[m.Message]) -> None:
    for msg in (flood.example(model, "fuzz"), flood.generic(model)):
        assert decode_as(model, encode(msg), "?", 64 * MB) == msg


@FAST
@given(topic=topics, data=st.data())
def test_valid_variants_round_trip_unchanged(topic: Topic, data: st.DataObject) -> None:
    """Whatever a valid document holds (here: any field replaced by a value that validates), the
    decoded message encodes back to a document that decodes to the same message."""
    doc = _example_doc(topic)
    doc[data.draw(st.sampled_from(sorted(doc)))] = data.draw(json_values)
    msg = _decodes_or_rejects(topic, _key(topic), _dumps(doc))
    if msg is not None:
        again = decode(_key(topic), encode(msg))
        assert again == msg and encode(again) == encode(msg)


# -- caps: size and depth ---------------------------------------------------------------------------------
def _cap(topic: Topic) -> int | None:
    return getattr(topic, "max_bytes", None)


@pytest.mark.parametrize("topic", TOPICS, ids=lambda t: flood.pattern_name(t))
def test_a_10_mb_payload_is_rejected_on_every_key(topic: Topic) -> None:
    key = _key(topic)
    valid = encode(flood.example(topic.model, "fuzz"))
    garbage = b'{"a": "' + b"x" * (10 * MB) + b'"}'
    with pytest.raises(InvalidMessage):
        decode(key, garbage)
    cap = _cap(topic)
    padded = valid + b" " * (10 * MB)  # a valid message, only too big (JSON allows the whitespace)
    if cap is not None and cap >= len(padded):  # a topic whose messages may be that large (a round's ticks)
        padded = valid + b" " * (cap + 1 - len(valid))
    with pytest.raises(InvalidMessage) as rejected:
        decode(key, padded)
    assert _reason(rejected.value) in (None, "too_large"), str(rejected.value)


@pytest.mark.parametrize("topic", TOPICS, ids=lambda t: flood.pattern_name(t))
def test_10000_deep_nesting_is_rejected_on_every_key(topic: Topic) -> None:
    key = _key(topic)
    depth = 10_000
    doc = _example_doc(topic)
    for payload in (
        b"[" * depth + b"]" * depth,
        b'{"a":' * depth + b"1" + b"}" * depth,
        corruptions._with_token(
            doc, random.Random(0), b"[" * depth + b"]" * depth
        ),  # inside a real-looking message
    ):
        with pytest.raises(InvalidMessage) as rejected:
            decode(key, payload)
        assert _reason(rejected.value) in (None, "too_deep", "too_large"), str(rejected.value)


def test_a_free_form_field_nested_deeper_than_its_cap_is_rejected() -> None:
    """ConfigReply.config and ExportsWritten.summary take any JSON: their depth is capped too."""
    topic = next(t for t in TOPICS if t.model is m.ExportsWritten)
    nested: Any = 1
    for _ in range(200):  # well under orjson's own 1,024, well over any real configuration
        nested = {"a": nested}
    doc = {**_example_doc(topic), "summary": nested}
    with pytest.raises(InvalidMessage):
        decode(_key(topic), _dumps(doc))


@pytest.mark.parametrize("topic", REQUEST_TOPICS, ids=lambda t: flood.pattern_name(t))
def test_query_requests_and_replies_are_held_to_the_same_rules(topic: Topic) -> None:
    from contracts import registry

    decode_request = getattr(registry, "decode_request", None)
    decode_reply = getattr(registry, "decode_reply", None)
    if decode_request is None or decode_reply is None:
        pytest.skip("the registry has no decode_request / decode_reply")
    key = _key(topic)
    assert topic.reply is not None
    rng = random.Random(7)
    for kind in (k for k in flood.INVALID_KINDS if k != flood.HUGE):
        with pytest.raises(InvalidMessage):
            decode_request(key, flood.corrupt(kind, _example_doc(topic), topic.model, rng))
        reply_doc = flood.example(topic.reply, "fuzz").model_dump(mode="json")
        with pytest.raises(InvalidMessage):
            decode_reply(key, flood.corrupt(kind, reply_doc, topic.reply, rng))
    reply = flood.example(topic.reply, "fuzz")
    assert decode_reply(key, encode(reply)) == reply
    with pytest.raises(InvalidMessage):
        decode_reply(key, b"[" * 10_000 + b"]" * 10_000)
