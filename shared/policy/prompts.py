"""Prompts for the initialisation and refinement calls (SPEC section 3, paper section III-B).

Initialisation: environment description, the robot's start state, goal, action vocabulary, output
schema. Refinement: the robot's complete local history H_i^k, its current policy, the board B^k
(absent in C1) and its next UCB advice z_i^{k+1} (absent when UCB is off).

The static part (system message) comes first and the per-round state last, so a server's prefix
cache helps. The state is given twice: as short prose and as a machine-readable JSON block between
<context> tags that any model (and the deterministic stub) can read.

The history H_i^k takes one of two forms (`llm.prompt_history`). `full` (the default) writes one
JSON object per round inside a sorted-key context block after the per-round prose. `table` writes
the same values as a columnar table (`history_table`; `history_entries` reads it back to the very
same entries) and orders the user message static -> history -> per-round: the robot's identity
and the run's constants, then the history, whose rows only ever grow at the end, then the current
policy, best records, board and advice. Consecutive prompts of one robot then share every token up
to the newest row, which is what a server's prefix cache can reuse. The table form also writes the
board B^k once, as a second table (`board_table`, read back by `board_entries`), where the full form
writes it twice, as prose lines and as JSON; `as_full_form` turns a table prompt back into the full
prompt, byte for byte.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any, Literal

from contracts import messages as m
from shared.policy.context import effective_ranges, init_context, refine_context
from shared.policy.schema import (
    ACTIONS,
    NUMERIC_FIELDS,
    POLICY_FIELDS,
    POLICY_RANGES,
    REGION_FIELDS,
    TEXT_FIELDS,
)
from shared.robot.board import Board
from shared.robot.ucb import Arm

Message = dict[str, str]
HistoryForm = Literal["full", "table"]
HISTORY_FORMS: tuple[HistoryForm, ...] = ("full", "table")

MODE_INSTRUCTIONS: Mapping[Arm | None, str] = {
    Arm.KEEP_CURRENT: "KEEP_CURRENT: retain the current policy; change nothing unless a field is invalid.",
    Arm.ADOPT_BEST_SHARED: (
        "ADOPT_BEST_SHARED: adopt useful components from the best shared policy on the board."
    ),
    Arm.SMALL_MUTATION: "SMALL_MUTATION: apply a small numerical mutation to the current policy.",
    Arm.EXPLORE_NEW: "EXPLORE_NEW: explore a substantially different policy.",
    Arm.HYBRID_WITH_BEST: (
        "HYBRID_WITH_BEST: combine stable components of the current policy with useful "
        "components of the best shared policy."
    ),
    None: "Refine the current policy using your own history of completed rounds.",
}

_FIELD_DOCS = {
    "step_size": "delta, forward distance of FORWARD and TURN_AND_FORWARD",
    "near_step_size": "delta_near, forward distance of FORWARD_SMALL and TURN_AND_FORWARD_SMALL",
    "max_turn_deg": "omega, largest rotation toward the goal per tick, degrees",
    "align_threshold_deg": "alpha, |angle error| <= alpha counts as aligned, degrees",
    "near_distance": "d_near, distance <= d_near counts as near",
    "far_misaligned": "action when far and misaligned",
    "far_aligned": "action when far and aligned",
    "near_misaligned": "action when near and misaligned",
    "near_aligned": "action when near and aligned",
}


def policy_json_schema(integer_fields: Sequence[str] = (), text_max_chars: int = 600) -> dict[str, Any]:
    """JSON schema of the reply, for backends that accept a structured response format.

    `integer_fields` (numeric field names) are declared `integer` with whole-number bounds: some
    constrained decoders (llama.cpp's) enforce the range of an integer but not of a number. The
    default output declares every numeric field a `number`. `text_max_chars` caps the four text
    fields: a small model that loops inside free text otherwise hits max_tokens mid-JSON."""
    unknown = sorted(set(integer_fields) - set(NUMERIC_FIELDS))
    if unknown:
        raise ValueError(f"integer_fields {unknown} are not numeric policy fields {list(NUMERIC_FIELDS)}")
    props: dict[str, Any] = {}
    for name in NUMERIC_FIELDS:
        lo, hi = POLICY_RANGES[name]
        if name in integer_fields:
            props[name] = {
                "type": "integer", "minimum": math.ceil(lo), "maximum": math.floor(hi),
                "description": _FIELD_DOCS[name],
            }  # fmt: skip
            continue
        props[name] = {"type": "number", "minimum": lo, "maximum": hi, "description": _FIELD_DOCS[name]}
    for name in REGION_FIELDS:
        props[name] = {"type": "string", "enum": [a.value for a in ACTIONS], "description": _FIELD_DOCS[name]}
    for name in TEXT_FIELDS:
        props[name] = {"type": "string", "maxLength": text_max_chars}
    return {
        "type": "object",
        "properties": props,
        "required": list(POLICY_FIELDS + TEXT_FIELDS),
        "additionalProperties": False,
    }


def _obstacle_text(world: Mapping[str, Any]) -> str:
    obstacles = world.get("obstacles") or ()
    if not obstacles:
        return ""
    rects = "; ".join(f"x {o['x0']}..{o['x1']}, y {o['y0']}..{o['y1']}" for o in obstacles)
    return (
        f"Obstacles (rectangles of patches, inclusive): {rects}. A move stops before a unit step that "
        "would end on an obstacle patch, as it stops at the world's edge, and the robot keeps its "
        "heading: a robot facing an obstacle that lies toward the goal stays stuck until the "
        "controller moves it on a heading off the goal direction (FORWARD while misaligned).\n"
    )


def _platform_text(platform: Mapping[str, Any] | None) -> str:
    if platform is None:
        return ""
    noise = ""
    if platform.get("step_noise") or platform.get("turn_noise_deg"):
        noise = (
            f" Actuation is noisy: the executed step deviates by a relative sd of {platform['step_noise']}, "
            f"the executed turn by an sd of {platform['turn_noise_deg']} deg."
        )
    return (
        f"Your robot's platform moves at most {platform['max_step']} per tick and turns at most "
        f"{platform['max_turn_deg']} deg per tick: step_size and near_step_size above "
        f"{platform['max_step']}, and max_turn_deg above {platform['max_turn_deg']}, are clamped to "
        f"them.{noise}\n"
    )


def system_prompt(
    goal: tuple[int, int],
    world: Mapping[str, Any],
    max_ticks: int,
    platform: Mapping[str, Any] | None = None,
) -> str:
    """The static part: task, motion rules, action vocabulary, ranges and output schema; the world's
    obstacles and the robot's platform limits only when there are some (the paper's text otherwise)."""
    bounds = effective_ranges(platform)
    ranges = "\n".join(
        f"- {name} in [{bounds[name][0]}, {bounds[name][1]}]: {_FIELD_DOCS[name]}" for name in NUMERIC_FIELDS
    )
    regions = "\n".join(f"- {name}: {_FIELD_DOCS[name]}" for name in REGION_FIELDS)
    return (
        "You write the navigation policy of one mobile robot in a 2-D grid world. "
        f"The world spans patches {world['min']}..{world['max']} on x and y ({world['topology']} edges). "
        f"The goal is the patch ({goal[0]}, {goal[1]}); a round succeeds when the robot's patch "
        f"equals the goal patch and times out after {max_ticks} ticks. Headings are degrees, "
        "0 = north (+y), 90 = east (+x), clockwise; the angle error e is the signed turn from the "
        "heading to the goal direction, in (-180, 180].\n"
        f"Actions (the local controller picks one per tick): {', '.join(a.value for a in ACTIONS)}. "
        "FORWARD moves step_size; FORWARD_SMALL moves near_step_size; TURN_ONLY rotates toward the "
        "goal by min(max_turn_deg, |e|); TURN_AND_FORWARD(_SMALL) rotates the same way, then moves.\n"
        "Your policy recommends an action per region: near = distance <= near_distance, aligned = "
        "|e| <= align_threshold_deg. A learned controller uses it as a prior and may deviate.\n"
        f"{_obstacle_text(world)}{_platform_text(platform)}"
        f"Numeric fields (values outside the range are clamped):\n{ranges}\n"
        f"Regional actions (one of the action names):\n{regions}\n"
        "Also write four short texts for the other robots: mission, rationale, "
        "expected_dqn_improvement, cross_llm_summary.\n"
        "Reply with ONE JSON object with exactly these keys: "
        f"{', '.join(POLICY_FIELDS + TEXT_FIELDS)}. No other text."
    )


def _context_block(context: Mapping[str, Any]) -> str:
    return "<context>\n" + json.dumps(context, sort_keys=True, separators=(",", ":")) + "\n</context>"


def _ordered_context_block(context: Mapping[str, Any]) -> str:
    """The context block with its top-level keys in the given order (static first) and every nested
    object's keys sorted, as in `_context_block`."""
    items = (
        json.dumps(key) + ":" + json.dumps(value, sort_keys=True, separators=(",", ":"))
        for key, value in context.items()
    )
    return "<context>\n{" + ",".join(items) + "}\n</context>"


# ---- the history H_i^k as a table ------------------------------------------------------------
HISTORY_COLUMNS: tuple[str, ...] = (
    "round", "success", "finish_tick", "final_distance", "episode_reward", "source", "arm", "credit",
)  # fmt: skip
"""The leading columns of the table, in this order (the agent writes exactly these and `policy`);
any other key of an entry follows them, sorted, and the policy's fields come last as `policy.*`."""
POLICY_PREFIX = "policy."
HISTORY_CODES: Mapping[str, str] = {
    "F": "FORWARD",
    "FS": "FORWARD_SMALL",
    "T": "TURN_ONLY",
    "TF": "TURN_AND_FORWARD",
    "TFS": "TURN_AND_FORWARD_SMALL",
    "KC": "KEEP_CURRENT",
    "ABS": "ADOPT_BEST_SHARED",
    "SM": "SMALL_MUTATION",
    "EN": "EXPLORE_NEW",
    "HWB": "HYBRID_WITH_BEST",
}
"""Short codes of the action and advice names (each 5-13 SmolLM2 tokens spelled out). No code is
itself an action, advice, or policy-source name, so decoding is exact."""
_ENCODE = {name: code for code, name in HISTORY_CODES.items()}
_CODED_COLUMNS = frozenset({"arm", *(POLICY_PREFIX + name for name in REGION_FIELDS)})


def _table_columns(history: Sequence[Mapping[str, Any]]) -> list[str]:
    keys = {key for entry in history for key in entry if key != "policy"}
    lead = [name for name in HISTORY_COLUMNS if name in keys]
    extra = sorted(keys - set(lead))
    policy_keys = {
        key for entry in history if isinstance(entry.get("policy"), Mapping) for key in entry["policy"]
    }
    fields = [name for name in POLICY_FIELDS if name in policy_keys]
    fields += sorted(policy_keys - set(fields))
    return lead + extra + [POLICY_PREFIX + name for name in fields]


def history_table(history: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """H_i^k as {"codes", "columns", "rows"}: one row per round, oldest first, every value of every
    entry kept as it is stored (floats exactly as JSON writes them, nothing rounded); the policy is
    flattened into `policy.<field>` columns and action and advice names are written as their
    HISTORY_CODES. A missing key (or policy) reads as null, as the agent never omits one."""
    columns = _table_columns(history)
    rows = []
    for entry in history:
        policy = entry.get("policy")
        row = []
        for column in columns:
            if column.startswith(POLICY_PREFIX):
                value = policy.get(column[len(POLICY_PREFIX) :]) if isinstance(policy, Mapping) else None
            else:
                value = entry.get(column)
            if column in _CODED_COLUMNS and isinstance(value, str):
                value = _ENCODE.get(value, value)
            row.append(value)
        rows.append(row)
    return {"codes": dict(HISTORY_CODES), "columns": columns, "rows": rows}


def history_entries(table: Any) -> list[dict[str, Any]]:
    """The entries of a `history_table` again (its exact inverse on the agent's entries); a row whose
    policy cells are all null gets `policy: None`. Read defensively: a malformed table gives [] and a
    malformed row is skipped, so the deterministic stub can read whatever a prompt carries."""
    if not isinstance(table, Mapping):
        return []
    columns, rows, codes = table.get("columns"), table.get("rows"), table.get("codes")
    if not isinstance(columns, list) or not all(isinstance(c, str) for c in columns):
        return []
    if not isinstance(rows, list):
        return []
    decode = dict(codes) if isinstance(codes, Mapping) else dict(HISTORY_CODES)
    entries = []
    for row in rows:
        if not isinstance(row, list) or len(row) != len(columns):
            continue
        entry: dict[str, Any] = {}
        policy: dict[str, Any] = {}
        for column, value in zip(columns, row, strict=True):
            if column in _CODED_COLUMNS and isinstance(value, str):
                value = decode.get(value, value)
            if column.startswith(POLICY_PREFIX):
                policy[column[len(POLICY_PREFIX) :]] = value
            else:
                entry[column] = value
        if policy:
            entry["policy"] = policy if any(v is not None for v in policy.values()) else None
        entries.append(entry)
    return entries


# ---- the board B^k as a table (the `table` form) ---------------------------------------------
BOARD_COLUMNS: tuple[str, ...] = ("robot_id", "model", "success", "finish_tick", "current_arm", "next_arm")
"""The leading columns of the board table; every other key of a RoundSummaryMsg follows, sorted, a
nested object (policy, action_counts, best, best.policy) flattened to dotted columns."""
_BOARD_ARMS = frozenset({"current_arm", "next_arm"})
_LEADS = frozenset((name,) for name in BOARD_COLUMNS)


def _flatten(value: Mapping[str, Any], prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    out: dict[tuple[str, ...], Any] = {}
    for key, item in value.items():
        path = (*prefix, str(key))
        if isinstance(item, Mapping):
            out.update(_flatten(item, path))
        else:
            out[path] = item
    return out


def _board_coded(path: Sequence[str]) -> bool:
    """An advice column, or a region field of a policy (the entry's own or its best's)."""
    return (len(path) == 1 and path[0] in _BOARD_ARMS) or (
        len(path) > 1 and path[-2] == "policy" and path[-1] in REGION_FIELDS
    )


def board_table(entries: Sequence[Mapping[str, Any]]) -> dict[str, Any] | list[dict[str, Any]]:
    """B^k's entries as {"columns", "rows"}: one row per robot in roster order, every value kept as
    stored (nothing rounded); nested objects flattened to dotted columns (`policy.step_size`,
    `action_counts.FORWARD`, `best.policy.step_size`), a null nested object (a robot with no best
    yet) written as nulls; action and advice names as their HISTORY_CODES. The table is checked
    to read back (`board_entries`) to exactly `entries`; entries whose shape a table cannot carry
    (a key that is an object in one entry and a value in another, an empty object, a dotted key)
    are returned as they are, a list, which `board_entries` passes through."""
    given = [dict(entry) for entry in entries]
    flat = [_flatten(entry) for entry in given]
    paths = {path for row in flat for path in row}
    prefixes = {path[:i] for path in paths for i in range(1, len(path))}
    leaves = sorted(paths - prefixes, key=lambda p: (BOARD_COLUMNS.index(p[0]) if p in _LEADS else 99, p))
    rows = []
    for row in flat:
        cells = []
        for path in leaves:
            value = row.get(path)
            if _board_coded(path) and isinstance(value, str):
                value = _ENCODE.get(value, value)
            cells.append(value)
        rows.append(cells)
    table = {"columns": [".".join(path) for path in leaves], "rows": rows}
    return table if board_entries(table) == given else given


def _prune(value: dict[str, Any]) -> dict[str, Any] | None:
    """A nested object read back from dotted columns: null cells dropped, nothing left -> null."""
    kept = {}
    for key, item in value.items():
        item = _prune(item) if isinstance(item, dict) else item
        if item is not None:
            kept[key] = item
    return kept or None


def board_entries(table: Any) -> Any:
    """The entries of a `board_table` again (its exact inverse on B^k's entries); a list (or
    anything that is not a table) is returned as it is. Read defensively, like `history_entries`."""
    if not isinstance(table, Mapping):
        return table
    columns, rows = table.get("columns"), table.get("rows")
    if (
        not isinstance(columns, list)
        or not all(isinstance(c, str) for c in columns)
        or not isinstance(rows, list)
    ):
        return []
    entries = []
    for row in rows:
        if not isinstance(row, list) or len(row) != len(columns):
            continue
        entry: dict[str, Any] = {}
        for column, value in zip(columns, row, strict=True):
            path = column.split(".")
            if _board_coded(path) and isinstance(value, str):
                value = HISTORY_CODES.get(value, value)
            node: Any = entry
            for part in path[:-1]:
                node = node.setdefault(part, {}) if isinstance(node, dict) else None
            if isinstance(node, dict):  # else a column both a value and an object: not ours, skipped
                node[path[-1]] = value
        entries.append({k: _prune(v) if isinstance(v, dict) else v for k, v in entry.items()})
    return entries


def init_messages(
    *,
    robot_id: str,
    model: str,
    rounds_total: int,
    goal: tuple[int, int],
    world: Mapping[str, Any],
    max_ticks: int,
    start: Mapping[str, float],
    platform: Mapping[str, Any] | None = None,
) -> list[Message]:
    """Before round 1: the environment, the robot's start state, goal, vocabulary, schema."""
    context = init_context(robot_id=robot_id, model=model, rounds_total=rounds_total, goal=goal,
                           world=world, start=start, platform=platform)  # fmt: skip
    user = (
        f"You are robot {robot_id}. Start: x={start['x']:.2f}, y={start['y']:.2f}, heading "
        f"{start['heading']:.1f} deg, distance to goal {start['distance']:.2f}. "
        f"Write the initial policy for round 1 of {rounds_total}.\n" + _context_block(context)
    )
    return [
        {"role": "system", "content": system_prompt(goal, world, max_ticks, platform)},
        {"role": "user", "content": user},
    ]


def _board_lines(entries: Sequence[Mapping[str, Any]]) -> str:
    """The board's entries as prose, one line each (the `full` form's; the `table` form points at
    its table instead)."""
    lines = []
    for e in entries:
        tick = e.get("finish_tick")
        outcome = f"reached the goal at tick {tick}" if e.get("success") else f"timed out ({tick})"
        lines.append(
            f"- {e.get('robot_id')} ({e.get('model')}): {outcome}; advice {e.get('current_arm') or '-'} -> "
            f"{e.get('next_arm') or '-'}; mission: {e.get('mission') or '-'}; "
            f"summary: {e.get('cross_llm_summary') or '-'}"
        )
    return "\n".join(lines)


BOARD_POINTER = 'the table "board" at the end of the context block, one row per robot'
"""What the `table` form writes after "Shared board after round k:" instead of the board's lines."""


def refine_messages(
    *,
    robot_id: str,
    model: str,
    policy_round: int,
    rounds_total: int,
    goal: tuple[int, int],
    world: Mapping[str, Any],
    max_ticks: int,
    start: Mapping[str, float],
    current_policy: Mapping[str, Any],
    history: Sequence[Mapping[str, Any]],
    best_own: m.BestRecordMsg | None,
    board: Board | None,
    mode: Arm | None,
    platform: Mapping[str, Any] | None = None,
    history_form: HistoryForm = "full",
) -> list[Message]:
    """theta^{k+1} = S[F_M(H^k, theta^k, B^k, z^{k+1})]: one robot's refinement prompt.

    `history_form` (`llm.prompt_history`): `full` writes each round of H^k as an object in a
    sorted-key context block after the prose; `table` writes H^k as `history_table` and puts the
    static part first and the per-round state last (module docstring)."""
    if history_form not in HISTORY_FORMS:
        raise ValueError(f"history_form must be one of {list(HISTORY_FORMS)}, got {history_form!r}")
    last = history[-1] if history else None
    context = refine_context(
        robot_id=robot_id, model=model, policy_round=policy_round, rounds_total=rounds_total,
        goal=goal, world=world, start=start, current_policy=current_policy, history=history,
        best_own=best_own, board=board, mode=mode, platform=platform,
    )  # fmt: skip
    entries = context["board"]
    task = f"Write the policy for round {policy_round} of {rounds_total}."
    table = history_form == "table"
    board_block = board_table(entries) if table and entries is not None else None
    as_table = isinstance(board_block, dict)  # else (a shape no table carries) its lines stay in the prose
    prose = [task, *_round_lines(last, best_own, board, entries, mode, board_lines=not as_table)]
    if table:  # static -> history -> per-round, in the prose and in the block; the board once
        ordered = {key: context[key] for key in _TABLE_ORDER if key in context}
        ordered["history"] = history_table(history)
        if board_block is not None:
            ordered["board"] = board_block
        block = _ordered_context_block(ordered)
        user = f"You are robot {robot_id}. {TABLE_PREAMBLE}\n{block}\n" + "\n".join(prose)
    else:
        user = f"You are robot {robot_id}. " + "\n".join(prose) + "\n" + _context_block(context)
    return [
        {"role": "system", "content": system_prompt(goal, world, max_ticks, platform)},
        {"role": "user", "content": user},
    ]


_TABLE_ORDER = (
    "stage", "robot_id", "model", "rounds_total", "goal", "start", "world", "ranges", "actions",
    "platform", "history", "policy_round", "mode", "current_policy", "best_own", "best_shared", "board",
)  # fmt: skip
"""The table form's context keys: the run's constants, then the history (rows only grow at its
end), then the per-round state; the full form's keys, in this order."""


def _round_lines(
    last: Mapping[str, Any] | None, best_own: m.BestRecordMsg | None, board: Board | None,
    entries: Sequence[Mapping[str, Any]] | None, mode: Arm | None, *, board_lines: bool,
) -> list[str]:  # fmt: skip
    """The per-round prose: the last outcome, the best so far, the board (its lines, or with
    `board_lines` off a pointer to its table) and the advice."""
    parts = []
    if last is not None:
        result = f"reached the goal at tick {last['finish_tick']}" if last["success"] else "timed out"
        parts.append(f"Last round ({last['round']}) you {result}.")
    if best_own is not None:
        parts.append(f"Your best so far: tick {best_own.finish_tick} in round {best_own.round}.")
    if board is not None:
        listed = f"\n{_board_lines(entries or ())}" if board_lines else f" {BOARD_POINTER}."
        parts.append(f"Shared board after round {board.round}:{listed}")
        if board.best_shared is not None:
            parts.append(
                f"Best shared policy: {board.best_shared.robot_id}, tick {board.best_shared.finish_tick}."
            )
    parts.append(f"Refinement advice: {MODE_INSTRUCTIONS[mode]}")
    return parts


TABLE_PREAMBLE = (
    'Your complete history so far is the table "history" in the context block below: one row '
    'per completed round, oldest first; "columns" names each cell, policy.* is the policy that '
    'ran in that round, arm the advice that produced it, and "codes" expands the short action '
    'and advice names. The shared board, when there is one, is the table "board" written the '
    "same way: one row per robot."
)


_TABLE_USER = re.compile(
    r"\AYou are robot (?P<robot>[^\n]*?)\. " + re.escape(TABLE_PREAMBLE)
    + r"\n<context>\n(?P<block>[^\n]*)\n</context>\n(?P<tail>.*)\Z",
    re.DOTALL,
)  # fmt: skip


_BOARD_POINTER_LINE = re.compile(
    r"^(Shared board after round \d+): " + re.escape(BOARD_POINTER) + r"\.$", re.M
)


def as_full_form(messages: Sequence[Mapping[str, str]]) -> list[dict[str, str]]:
    """A `table`-form refinement prompt rewritten, byte for byte, as the `full` form of the same
    prompt (any other prompt is returned as it is): the table read back with `history_entries`,
    the context block sorted, the per-round prose first. The deterministic stub seeds itself from
    this, so both forms of a prompt give the same reply."""
    out = [dict(m) for m in messages]
    for i in range(len(out) - 1, -1, -1):
        if out[i].get("role") != "user":
            continue
        match = _TABLE_USER.match(str(out[i].get("content") or ""))
        if match is None:
            return out
        try:
            context = json.loads(match["block"])
        except ValueError:
            return out
        if not isinstance(context, dict) or not isinstance(context.get("history"), Mapping):
            return out
        context["history"] = history_entries(context["history"])
        tail = match["tail"]
        if "board" in context:
            context["board"] = board_entries(context["board"])
            entries = context["board"] if isinstance(context["board"], list) else []
            lines = _board_lines([e for e in entries if isinstance(e, Mapping)])
            pointer = _BOARD_POINTER_LINE.search(tail)
            if pointer is not None:
                tail = f"{tail[: pointer.start()]}{pointer[1]}:\n{lines}{tail[pointer.end() :]}"
        full = f"You are robot {match['robot']}. {tail}\n{_context_block(context)}"
        out[i] = {**out[i], "content": full}
        return out
    return out
