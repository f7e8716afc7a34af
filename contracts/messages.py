"""Every message on the bus: pydantic v2 models, frozen, extra fields rejected, versioned.

These are the only shared vocabulary of the services. Field names follow the exports (SPEC
section 9) so a row travels unchanged from the robot that computed it to the metrics store.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

SCHEMA_VERSION: Literal[1] = 1
ActionName = Literal["FORWARD", "FORWARD_SMALL", "TURN_ONLY", "TURN_AND_FORWARD", "TURN_AND_FORWARD_SMALL"]
ArmName = Literal["KEEP_CURRENT", "ADOPT_BEST_SHARED", "SMALL_MUTATION", "EXPLORE_NEW", "HYBRID_WITH_BEST"]
MAX_TURN_DEG = 60.0
"""The largest turn a robot may command in one tick: the upper bound of a policy's max_turn_deg
(shared/policy/schema.py POLICY_RANGES; tests/contract holds the two equal)."""
MAX_FORWARD = 3.0
"""The largest forward distance a robot may command in one tick: the upper bound of a policy's
step_size (POLICY_RANGES, held equal by the same test)."""


class Message(BaseModel):
    """Base of every wire message."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)

    schema_version: Literal[1] = SCHEMA_VERSION
    """Wire schema version; a receiver rejects versions it does not know."""


class PolicyFields(Message):
    """theta = (m, rho): the five numeric motion fields and four regional actions."""

    step_size: float
    near_step_size: float
    max_turn_deg: float
    align_threshold_deg: float
    near_distance: float
    far_misaligned: ActionName
    far_aligned: ActionName
    near_misaligned: ActionName
    near_aligned: ActionName


# -- world ---------------------------------------------------------------------------------
class ConfigQuery(Message):
    """Ask the world for the experiment configuration."""

    requester: str
    """Who asks (a service instance id), for the world's log."""


class ConfigReply(Message):
    """The fully resolved configuration, as `crossllm config` prints it."""

    run_id: str
    config: dict[str, Any]
    restore: Restore | None = None
    """The answering world's restore point (its epoch grows with every world start): a robot
    rolls back only to what the world itself says here, never to a Restore message alone."""


class SlotClaim(Message):
    """A robot instance asks for a roster slot (a pinned one, or any free one)."""

    instance_id: str
    """Unique per process (e.g. host name + pid + random suffix)."""
    slot: int | None = None
    """Pinned slot index (ROBOT_SLOT); None = any free slot."""


class SlotAssignment(Message):
    """The world's answer to a claim."""

    instance_id: str
    granted: bool
    slot: int | None = None
    robot_id: str | None = None
    reason: str = ""
    """Why a claim was refused (slot taken, out of range, roster full)."""
    restore: Restore | None = None
    """The checkpoint the robot restores before it joins (None: start fresh)."""


Stage = Literal["fresh", "policy", "round"]


def stage_index(stage: str, round_index: int) -> int:
    """The order of checkpoint stages: fresh < policy-1 < round-1 < policy-2 < ... as 0, 1, 2, 3, ..."""
    if stage == "fresh":
        return 0
    return 2 * round_index - 1 if stage == "policy" else 2 * round_index


class RunStatus(Message):
    """The world's phase, for people and for the launcher (`stopped`: on request, at a commit;
    resumable with `crossllm run --resume`)."""

    phase: Literal["waiting", "running", "done", "failed", "stopped"]
    round: int = 0
    message: str = ""


class BoundaryStart(Message):
    """A boundary writing the policy of `policy_round`: round 1's starts every robot's
    initialisation call; the world repeats it while it waits, and a robot that already
    installed that policy answers again with its PolicyReady (idempotent)."""

    policy_round: int = Field(ge=1)
    stage: Literal["init", "refine"] = "init"
    tokens_spent: int = Field(default=0, ge=0)
    """LLM tokens spent by every call so far (against `llm.token_budget`)."""


class Restore(Message):
    """The world's restore point: every robot loads its latest checkpoint not past
    (`stage`, `round`) in the order fresh < policy-1 < round-1 < policy-2 < ... and drops
    anything newer (the rounds after it are replayed exactly)."""

    stage: Literal["policy", "round"]
    round: int = Field(ge=1)
    epoch: int = Field(ge=0)
    """Increases with every world start; a robot applies each epoch once."""


class RobotJoined(Message):
    """A robot process (re)joined: the checkpoint stage it restored, so the world replays what
    it lost (a robot restored to `policy` k mid-round k runs round k again)."""

    robot_id: str
    instance_id: str
    stage: Stage
    round: int = Field(ge=0)
    """The round of the stage (0 with `fresh`)."""
    epoch: int = Field(default=-1, ge=-1)
    """The epoch of the world's restore point it applied (-1: none yet): after the world rolls the
    run back, only announcements of the new epoch count."""
    unusable: list[str] = Field(default_factory=list, max_length=16)
    """Its checkpoint files that failed to load and were set aside (`round-0010.ckpt.bad`): the
    world names them when no usable checkpoint is left."""


class StopRequest(Message):
    """Ask the world to stop the run cleanly at the next round commit."""

    requester: str
    reason: str = ""


class StopReply(Message):
    """The world's answer to a StopRequest (refused when the run is not running)."""

    accepted: bool
    message: str


class ObservationMsg(Message):
    """What a robot senses before acting at `tick`."""

    x: float
    y: float
    heading: float
    distance: float
    angle_error: float


class TransitionMsg(Message):
    """The result of the robot's previous action."""

    action: ActionName
    turn_deg: float
    forward: float
    x_next: float
    y_next: float
    heading_next: float
    distance_next: float
    angle_error_next: float
    on_goal_next: bool
    timeout_next: bool


class Step(Message):
    """Lock-step tick message: learn from `previous`, then act on `observation` (if any).

    `observation` is None once the robot is terminal: the reply is then an acknowledgement.
    """

    round: int = Field(ge=1)
    tick: int = Field(ge=0)
    observation: ObservationMsg | None
    previous: TransitionMsg | None


class ActionMsg(Message):
    """A robot's reply to a Step: the chosen action and the motion it commands for it (SPEC 2: from
    its own policy and the observed angle error); all three None = acknowledgement only. The world
    caps the motion at the robot's platform, adds the platform's noise and executes it."""

    round: int = Field(ge=1)
    tick: int = Field(ge=0)
    action: ActionName | None
    turn_deg: float | None = Field(ge=-MAX_TURN_DEG, le=MAX_TURN_DEG)
    """Commanded signed rotation in degrees, + = clockwise (right); null with no action."""
    forward: float | None = Field(ge=0.0, le=MAX_FORWARD)
    """Commanded forward distance in patches; null with no action."""
    llm_action: ActionName | None = None
    epsilon: float | None = None

    @model_validator(mode="after")
    def _motion_with_action(self) -> ActionMsg:
        if not ((self.action is None) == (self.turn_deg is None) == (self.forward is None)):
            raise ValueError("an action carries turn_deg and forward, an acknowledgement neither")
        return self


class OutcomeMsg(Message):
    """y_i^k, T_i^k and the final state of one robot-round."""

    robot_id: str
    success: bool
    finish_tick: int
    final_x: float
    final_y: float
    final_heading: float
    final_distance: float


class RoundEnd(Message):
    """All robots are terminal: round `round` is over."""

    round: int = Field(ge=1)
    outcomes: list[OutcomeMsg]
    tokens_spent: int = Field(default=0, ge=0)
    """LLM tokens spent by every call so far; the next boundary calls only below the budget."""


class EvalStep(Message):
    """An evaluation episode's tick (issue #11 item 1): act greedily on `observation` with the
    policy and learner state at the end of round `round` (epsilon = 0, nothing learned, no LLM).
    The answer is a pure function of the observation: a re-sent EvalStep gets the same one."""

    round: int = Field(ge=1)
    """The round the evaluation follows (evals.csv `after_round`)."""
    episode: int = Field(ge=1)
    tick: int = Field(ge=0)
    observation: ObservationMsg


class EvalAction(Message):
    """A robot's greedy action for an EvalStep and the motion it commands (as in ActionMsg)."""

    round: int = Field(ge=1)
    episode: int = Field(ge=1)
    tick: int = Field(ge=0)
    action: ActionName
    turn_deg: float = Field(ge=-MAX_TURN_DEG, le=MAX_TURN_DEG)
    forward: float = Field(ge=0.0, le=MAX_FORWARD)


class EvalRow(Message):
    """One row of evals.csv: one robot's evaluation episode."""

    run_id: str
    config: str
    seed: int
    robot_id: str
    after_round: int = Field(ge=1)
    episode: int = Field(ge=1)
    success: bool
    finish_tick: int = Field(ge=0)
    start_distance: float
    lower_bound: int = Field(ge=1)


class EvalBatch(Message):
    """Every evaluation episode after round `round`, by episode then roster slot: the world sends
    it before the round's RoundEnd (and repeats it with it); metrics commits round `round` only
    once it holds it (the first batch of a round is kept)."""

    round: int = Field(ge=1)
    rows: list[EvalRow]


class PolicyReady(Message):
    """A robot installed the sanitized policy it will run in `round`: the boundary's barrier (the
    world starts the round once every robot sent one). The policy itself stays with the robot,
    which commands the motion of every action (ActionMsg turn_deg, forward)."""

    robot_id: str
    round: int = Field(ge=1)
    source: Literal["llm", "default", "fallback_default", "fallback_previous"]
    tokens: int = Field(default=0, ge=0)
    """Prompt + completion tokens the call behind this policy spent."""


# -- board ---------------------------------------------------------------------------------
class BestRecordMsg(Message):
    """A robot's best-so-far successful round (`best-tick`, `best-policy`); also the board's best shared."""

    robot_id: str
    round: int
    finish_tick: int
    policy: PolicyFields


class RoundSummaryMsg(Message):
    """One robot's completed round as it goes onto the board (SPEC section 3)."""

    slot: int = Field(ge=0)
    robot_id: str
    model: str
    round: int = Field(ge=1)
    success: bool
    finish_tick: int
    final_x: float
    final_y: float
    final_heading: float
    final_distance: float
    policy: PolicyFields
    policy_source: str
    mission: str
    rationale: str
    expected_dqn_improvement: str
    cross_llm_summary: str
    current_arm: ArmName | None
    next_arm: ArmName | None
    ucb_credit: float | None
    episode_reward: float | None
    epsilon: float | None
    action_counts: dict[ActionName, int]
    mean_loss: float | None
    best: BestRecordMsg | None


class BoardMsg(Message):
    """B^k: every robot's summary of round k (roster order) and the best shared policy."""

    round: int = Field(ge=1)
    entries: list[RoundSummaryMsg]
    best_shared: BestRecordMsg | None


class BoardQuery(Message):
    """Ask the board for B^k (`round`), or for every board so far (None)."""

    round: int | None = None


class BoardHistory(Message):
    """The board's reply to a BoardQuery: the requested boards, in round order."""

    boards: list[BoardMsg]


# -- telemetry and exports -----------------------------------------------------------------
class TickRow(Message):
    """One row of ticks.csv (SPEC section 9)."""

    run_id: str
    robot_id: str
    round: int
    tick: int
    x: float
    y: float
    heading: float
    action: ActionName
    turn_deg: float
    forward: float
    x_next: float
    y_next: float
    heading_next: float
    distance: float
    angle_error: float
    distance_next: float
    angle_error_next: float
    on_goal_next: bool
    timeout_next: bool
    reward: float | None
    epsilon: float | None
    llm_action: ActionName


class TickBatch(Message):
    """A robot's executed actions of one round, sent at the round's end."""

    robot_id: str
    round: int
    rows: list[TickRow]
    llm_calls: int = Field(default=0, ge=0)
    """Tick-level LLM calls the robot made in this round (each sent as an LlmCallRow)."""


class RecordRow(Message):
    """One row of records.csv (SPEC section 9)."""

    run_id: str
    config: str
    seed: int
    robot_id: str
    model: str
    round: int
    success: bool
    finish_tick: int
    start_distance: float
    lower_bound: int
    ucb_arm: ArmName | None
    ucb_credit: float | None
    next_arm: ArmName | None
    step_size: float
    near_step_size: float
    max_turn_deg: float
    align_threshold_deg: float
    near_distance: float
    far_misaligned: ActionName
    far_aligned: ActionName
    near_misaligned: ActionName
    near_aligned: ActionName
    policy_source: str
    episode_reward: float | None
    epsilon_end: float | None
    mean_loss: float | None


class LlmCallRow(Message):
    """One line of llm_calls.jsonl plus the transcript (request messages, raw reply)."""

    robot_id: str
    model: str
    round: int
    """Policy round a boundary call produces; the current round for a tick call."""
    stage: Literal["init", "refine", "tick"]
    mode: str
    latency_ms: float
    prompt_tokens: int | None
    completion_tokens: int | None
    http_status: int | None
    retries: int
    parsed: bool
    fallback: Literal["none", "default", "previous", "rule"]
    """`rule`: a tick call without a usable action; the regional rule acted instead."""
    error: str | None
    policy_source: str
    clamped: list[str]
    defaulted: list[str]
    messages: list[dict[str, str]]
    reply: str | None
    truncated: bool = False
    """The server stopped the reply at max_tokens (finish_reason `length`): a cut reply, whether or
    not a policy could still be recovered from it."""
    tick: int | None = None
    """The tick of a tick-level call (per-tick-LLM baseline); None for boundary calls."""


class RobotProgress(Message):
    """One robot's position in a TickProgress snapshot."""

    robot_id: str
    x: float
    y: float
    distance: float
    action: ActionName | None
    done: bool
    heading: float | None = None
    """Heading in degrees (0 = north, clockwise), for live views; None from older worlds."""


class TickProgress(Message):
    """Live per-tick view of the world (may be dropped under load; not used for exports)."""

    round: int
    tick: int
    robots: list[RobotProgress]


# -- delivery ------------------------------------------------------------------------------
class RejectionCount(Message):
    """How many messages on one key pattern a service rejected for one reason."""

    key: str
    """The topic pattern after `crossllm/<run_id>/`, e.g. `robot/*/step` (or `(unregistered)`)."""
    reason: str
    count: int = Field(ge=0)


class RejectionReport(Message):
    """A service's rejected messages so far: invalid at the edge (too_large, not_json, too_deep,
    schema_version, invalid, unregistered_key) or out of protocol (stale, future, duplicate, ...)."""

    service: str
    """`world`, `board`, `metrics` or `robot.<robot id>`."""
    total: int = Field(ge=0)
    counts: list[RejectionCount]


class RowsAck(Message):
    """Metrics committed these rows of `robot_id` (ids from `contracts.rows.row_id`): the
    robot stops re-sending them."""

    robot_id: str
    ids: list[str]


class RoundCommitted(Message):
    """Metrics holds every row of rounds 1..`round`."""

    round: int = Field(ge=0)


class MetricsStateQuery(Message):
    """Ask metrics where its store stands (the world's commit check and recovery point)."""

    requester: str
    tokens_through: int | None = Field(default=None, ge=0)
    """Also report the tokens of the boundary calls of policies 1..tokens_through (a world rolling
    the run back to an earlier round)."""


class MetricsState(Message):
    """Where the metrics store stands: the world's commit check and its recovery point."""

    run_id: str
    committed: int = Field(ge=0)
    """The last round r such that rounds 1..r are complete in the store."""
    tokens_through_committed: int = Field(ge=0)
    """Tokens of the boundary calls producing policies 1..committed (the world's budget count)."""
    missing: list[str]
    """What round committed+1 still lacks, e.g. `r2: ticks, record` (empty once complete)."""
    exports_written: bool
    tokens_through: int | None = Field(default=None, ge=0)
    """Tokens of the boundary calls producing policies 1..the query's `tokens_through` (when asked)."""


class SummariesQuery(Message):
    """Ask metrics for every round summary it stores (a restarted board rebuilds from them)."""

    requester: str


class SummariesReply(Message):
    """The stored round summaries, by round then roster slot."""

    summaries: list[RoundSummaryMsg]


class ExportsWritten(Message):
    """The metrics service wrote the run directory."""

    out_dir: str
    records: int
    ticks: int
    llm_calls: int
    summary: dict[str, Any]
