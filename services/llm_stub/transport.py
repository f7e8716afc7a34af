"""Transport faults of the stub server: the ways an HTTP exchange with an LLM goes wrong.

[decision] The fault of one attempt is a pure function of (seed, model, messages, attempt): the
same request fails the same way every time, while its retry (`x-crossllm-attempt` + 1) draws
afresh, so a retrying client can get through. Probabilities are exact marginals when they sum to
at most 1 and are scaled down proportionally otherwise (then every attempt fails), as StubFaults.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Literal

TransportFault = Literal["http_429", "http_500", "timeout", "malformed"]
TRANSPORT_FAULTS: tuple[TransportFault, ...] = ("http_429", "http_500", "timeout", "malformed")


def _unit(tag: str, seed: int, model: str, messages: Sequence[Mapping[str, str]], attempt: int) -> float:
    """A uniform draw in [0, 1) from blake2b over the canonical JSON of the inputs."""
    text = json.dumps([tag, seed, model, list(messages), attempt], sort_keys=True, separators=(",", ":"))
    digest = hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2.0**64


def pick_transport_fault(
    probabilities: Mapping[TransportFault, float],
    seed: int,
    model: str,
    messages: Sequence[Mapping[str, str]],
    attempt: int,
) -> TransportFault | None:
    """The fault this attempt suffers, if any (one uniform draw against the cumulative sum)."""
    values = [max(0.0, float(probabilities.get(kind, 0.0))) for kind in TRANSPORT_FAULTS]
    total = sum(values)
    if total <= 0.0:
        return None
    draw = _unit("transport", seed, model, messages, attempt)
    scale = max(total, 1.0)
    cumulative = 0.0
    for kind, value in zip(TRANSPORT_FAULTS, values, strict=True):
        cumulative += value / scale
        if value > 0.0 and draw < cumulative:
            return kind
    if total >= 1.0:  # float round-off in the cumulative sum must not skip the fault
        return next(k for k, v in zip(reversed(TRANSPORT_FAULTS), reversed(values), strict=True) if v > 0)
    return None


def malformed_variant(seed: int, model: str, messages: Sequence[Mapping[str, str]], attempt: int) -> int:
    """Which malformed body (0: not JSON, 1: JSON without `choices`), from a second stream."""
    return int(_unit("malformed", seed, model, messages, attempt) * 2.0)
