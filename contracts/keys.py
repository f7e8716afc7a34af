"""Key expressions of the bus, all under one experiment prefix `crossllm/@v1/<run_id>/...`.

`@v1` is the wire version, a Zenoh verbatim chunk: it matches only itself (neither `*` nor `**`
matches a chunk that starts with `@`), so a service of another wire version neither hears nor is
heard by this one's subscriptions, not even by `crossllm/**` (rmw_zenoh changed its wire format
once in a backport: a version in every key makes such a change a clean refusal, not garbage). The
one version-independent place is `crossllm/@wire/<run_id>/<version>/<service>`: every service
declares a liveliness token there and refuses to join a run that holds a token of another
version (`wire_token`, `wire_version_of`; services/bus/zenoh_tap.py checks it).

Services build keys only through these functions, and read the ids back out of a key only through
the parsers at the end (`run_of`, `robot_of`, `alive_of`), so several experiments can share one
Zenoh network without crosstalk and the topic map (README) is generated from one place. The
`*_all` builders are subscription patterns: the same key of every robot of one run (`*` chunk);
`every_run(builder)` widens a run-level key or pattern to every run on the network.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable
from typing import NamedTuple

ROOT = "crossllm"
WIRE_VERSION = 1
"""Bump on a change of the key layout or of the messages' meaning that old services cannot read."""
VERSION = f"@v{WIRE_VERSION}"  # a verbatim chunk: no wildcard matches it
SPACE = f"{ROOT}/{VERSION}"
"""Every key of this wire version lives under it: `crossllm/@v1`."""
WIRE = f"{ROOT}/@wire"
"""The version-independent discovery space: `crossllm/@wire/<run_id>/v<N>/<service>` tokens."""
ANY = "*"  # one key chunk, whatever it is (Zenoh wildcard)
_CHUNK = ID_CHUNK = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def check_chunk(value: str, what: str) -> str:
    """A run id or robot id must be one key chunk: no '/', '*', '$', '?', '#' or spaces."""
    # fullmatch, not match with `$`: `$` also matches before a trailing newline
    if not _CHUNK.fullmatch(value):
        raise ValueError(f"{what} {value!r} must be 1-64 characters of letters, digits, '_', '-', '.'")
    return value


def prefix(run_id: str) -> str:
    return f"{SPACE}/{check_chunk(run_id, 'run id')}"


# -- world ---------------------------------------------------------------------------------
def world_config(run_id: str) -> str:
    """Queryable: the fully resolved experiment configuration."""
    return f"{prefix(run_id)}/world/config"


def world_claim(run_id: str) -> str:
    """Queryable: a robot instance claims a roster slot."""
    return f"{prefix(run_id)}/world/claim"


def world_status(run_id: str) -> str:
    return f"{prefix(run_id)}/world/status"


def world_boundary(run_id: str) -> str:
    return f"{prefix(run_id)}/world/boundary"


def world_round_end(run_id: str) -> str:
    return f"{prefix(run_id)}/world/round_end"


def world_restore(run_id: str) -> str:
    """The world's restore point: robots load the latest checkpoint not past it (world restart, resume)."""
    return f"{prefix(run_id)}/world/restore"


def world_evals(run_id: str) -> str:
    """The evaluation episodes after a round (part of that round's transaction: metrics stores them)."""
    return f"{prefix(run_id)}/world/evals"


def world_stop(run_id: str) -> str:
    """Queryable: stop the run cleanly at the next round commit (`crossllm stop`, Ctrl-C)."""
    return f"{prefix(run_id)}/world/stop"


# -- per robot -----------------------------------------------------------------------------
def robot_step(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/step"


def robot_action(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/action"


def robot_policy(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/policy"


def robot_eval_step(run_id: str, robot_id: str) -> str:
    """An evaluation episode's tick: the robot answers greedily (issue #11 item 1)."""
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/eval_step"


def robot_eval_action(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/eval_action"


def robot_joined(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/robot/{check_chunk(robot_id, 'robot id')}/joined"


def robot_joined_all(run_id: str) -> str:
    return f"{prefix(run_id)}/robot/{ANY}/joined"


def robot_step_all(run_id: str) -> str:
    return f"{prefix(run_id)}/robot/{ANY}/step"


def robot_action_all(run_id: str) -> str:
    return f"{prefix(run_id)}/robot/{ANY}/action"


def robot_policy_all(run_id: str) -> str:
    return f"{prefix(run_id)}/robot/{ANY}/policy"


# -- board ---------------------------------------------------------------------------------
def board_summary(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/board/summary/{check_chunk(robot_id, 'robot id')}"


def board_summary_all(run_id: str) -> str:
    return f"{prefix(run_id)}/board/summary/{ANY}"


def board_round(run_id: str) -> str:
    return f"{prefix(run_id)}/board/round"


def board_history(run_id: str) -> str:
    """Queryable: B^k by round (`?round=k`), or every board so far."""
    return f"{prefix(run_id)}/board/history"


# -- telemetry -----------------------------------------------------------------------------
def telemetry_ticks(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/ticks/{check_chunk(robot_id, 'robot id')}"


def telemetry_record(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/record/{check_chunk(robot_id, 'robot id')}"


def telemetry_llm(run_id: str, robot_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/llm/{check_chunk(robot_id, 'robot id')}"


def telemetry_ticks_all(run_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/ticks/{ANY}"


def telemetry_record_all(run_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/record/{ANY}"


def telemetry_llm_all(run_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/llm/{ANY}"


def telemetry_progress(run_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/progress"


def telemetry_rejections(run_id: str, service: str) -> str:
    """A service's rejection counts (`service`: world, board, metrics, robot.<id>)."""
    return f"{prefix(run_id)}/telemetry/rejections/{check_chunk(service, 'service')}"


def telemetry_rejections_any(run_id: str) -> str:
    return f"{prefix(run_id)}/telemetry/rejections/{ANY}"


def metrics_done(run_id: str) -> str:
    return f"{prefix(run_id)}/metrics/done"


def metrics_ack(run_id: str, robot_id: str) -> str:
    """Metrics acknowledges a robot's rows once they are committed to its store."""
    return f"{prefix(run_id)}/metrics/ack/{check_chunk(robot_id, 'robot id')}"


def metrics_ack_all(run_id: str) -> str:
    return f"{prefix(run_id)}/metrics/ack/{ANY}"


def metrics_committed(run_id: str) -> str:
    """Round k committed: metrics holds every row of rounds 1..k."""
    return f"{prefix(run_id)}/metrics/committed"


def metrics_state(run_id: str) -> str:
    """Queryable: the last committed round, what is missing, whether the exports are written."""
    return f"{prefix(run_id)}/metrics/state"


def metrics_summaries(run_id: str) -> str:
    """Queryable: the stored round summaries (the board rebuilds its history from them)."""
    return f"{prefix(run_id)}/metrics/summaries"


# -- presence ------------------------------------------------------------------------------
def alive(run_id: str, role: str, name: str | None = None) -> str:
    """Liveliness token of one service instance (robots use their robot id as name)."""
    tail = f"/{check_chunk(name, 'name')}" if name else ""
    return f"{prefix(run_id)}/alive/{check_chunk(role, 'role')}{tail}"


def alive_all(run_id: str) -> str:
    return f"{prefix(run_id)}/alive/**"


def everything(run_id: str | None = None) -> str:
    """Subscribe to all of one experiment, or of every experiment on the network."""
    return f"{prefix(run_id)}/**" if run_id else f"{SPACE}/**"


# -- the wire version (version-independent) -------------------------------------------------
def wire_token(run_id: str, service: str, version: int = WIRE_VERSION) -> str:
    """The liveliness token a service of wire version `version` declares in run `run_id`."""
    return f"{WIRE}/{check_chunk(run_id, 'run id')}/v{version}/{check_chunk(service, 'service')}"


def wire_tokens(run_id: str) -> str:
    """Every wire-version token of one run, whatever its version."""
    return f"{WIRE}/{check_chunk(run_id, 'run id')}/**"


def legacy_tokens(run_id: str) -> str:
    """The liveliness tokens of a service from before versioned keys (`crossllm/<run>/alive/**`):
    such a run speaks wire version 0."""
    return f"{ROOT}/{check_chunk(run_id, 'run id')}/alive/**"


def wire_version_of(key: str) -> int:
    """The version of a `wire_token` key (a `legacy_tokens` key: 0)."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == ROOT and parts[2] == "alive":
        return 0
    if len(parts) < 4 or "/".join(parts[:2]) != WIRE or not re.fullmatch(r"v[0-9]{1,6}", parts[3]):
        raise ValueError(f"{key!r} is not a wire-version token ({WIRE}/<run_id>/v<N>/<service>)")
    return int(parts[3][1:])


_PLACEHOLDER_RUN = "_"


def every_run(builder: Callable[[str], str]) -> str:
    """The pattern of a run-level key (or `*_all` pattern) across every run on the network:
    `every_run(world_status)` is `crossllm/*/world/status`."""
    one = prefix(_PLACEHOLDER_RUN)
    key = builder(_PLACEHOLDER_RUN)
    if not key.startswith(f"{one}/"):
        raise ValueError(f"{builder.__name__} does not build a key under {one}/")
    return f"{SPACE}/{ANY}{key[len(one) :]}"


@functools.lru_cache(maxsize=4096)
def matches(pattern: str, key: str) -> bool:
    """Zenoh-style matching: `*` is one chunk, `**` any number of chunks (including none); a
    verbatim chunk (`@v1`) is matched only by itself."""
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":  # any run of chunks, none of them verbatim
        return any(
            _match(p[1:], k[i:]) for i in range(len(k) + 1) if not any(c.startswith("@") for c in k[:i])
        )
    if not k:
        return False
    # a key chunk is never empty, so `*` does not match one (as in Zenoh), nor a verbatim one
    wild = p[0] == "*" and k[0] != "" and not k[0].startswith("@")
    return (p[0] == k[0] or wild) and _match(p[1:], k[1:])


# -- parsers -------------------------------------------------------------------------------
# The per-robot keys after `crossllm/@v1/<run_id>/`; _ROBOT marks the robot id's chunk.
_ROBOT = None
_PER_ROBOT: tuple[tuple[str | None, ...], ...] = (
    ("robot", _ROBOT, "step"),
    ("robot", _ROBOT, "action"),
    ("robot", _ROBOT, "policy"),
    ("robot", _ROBOT, "joined"),
    ("robot", _ROBOT, "eval_step"),
    ("robot", _ROBOT, "eval_action"),
    ("board", "summary", _ROBOT),
    ("metrics", "ack", _ROBOT),
    ("telemetry", "ticks", _ROBOT),
    ("telemetry", "record", _ROBOT),
    ("telemetry", "llm", _ROBOT),
)


def _run_chunks(key: str) -> tuple[str, list[str]]:
    """The run id of a key under `crossllm/@v1/<run_id>/` and the chunks after it."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[0] == ROOT and parts[1].startswith("@v") and parts[1] != VERSION:
        raise ValueError(
            f"{key!r} is a key of wire version {parts[1][1:]}; this crossllm speaks {VERSION[1:]}"
        )
    if len(parts) < 4 or parts[0] != ROOT or parts[1] != VERSION:
        raise ValueError(f"{key!r} is not a key under {SPACE}/<run_id>/")
    return check_chunk(parts[2], f"run id in {key!r}:"), parts[3:]


def tail_of(key: str) -> str:
    """What follows the run id: `robot/r1/step` of `crossllm/@v1/<run>/robot/r1/step`."""
    return "/".join(_run_chunks(key)[1])


def with_run(key: str, run_id: str) -> str:
    """The same key in another run (a replay republishes a recording under a fresh run id)."""
    return f"{prefix(run_id)}/{tail_of(key)}"


def run_of(key: str) -> str:
    """The run id of any key of one experiment (`crossllm/@v1/<run_id>/...`)."""
    return _run_chunks(key)[0]


def robot_of(key: str) -> str:
    """The robot id of a per-robot key (step, action, policy, joined, summary, ack, ticks, record, llm)."""
    _, rest = _run_chunks(key)
    for shape in _PER_ROBOT:
        fits = len(rest) == len(shape) and all(w in (_ROBOT, c) for w, c in zip(shape, rest, strict=True))
        if fits:
            return check_chunk(rest[shape.index(_ROBOT)], f"robot id in {key!r}:")
    raise ValueError(f"{key!r} is not a per-robot key")


class Alive(NamedTuple):
    """What a liveliness key says: whose token it is."""

    run_id: str
    role: str
    name: str | None = None

    @property
    def who(self) -> str:
        """`role` or `role/name`, as the key spells it (`robot/r2`, `board`)."""
        return f"{self.role}/{self.name}" if self.name else self.role


def alive_of(key: str) -> Alive:
    """The run, role and name of a liveliness key built by `alive`."""
    run_id, rest = _run_chunks(key)
    if rest[0] != "alive" or len(rest) not in (2, 3):
        raise ValueError(f"{key!r} is not a liveliness key ({SPACE}/<run_id>/alive/<role>[/<name>])")
    role = check_chunk(rest[1], f"role in {key!r}:")
    name = check_chunk(rest[2], f"name in {key!r}:") if len(rest) == 3 else None
    return Alive(run_id, role, name)
