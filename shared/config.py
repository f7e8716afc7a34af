"""Experiment configuration: named presets over independent factors (SPEC section 6).

A configuration is resolved in layers: the preset's factor values, then a config file (TOML or
JSON), then explicit overrides (CLI). Every factor is a field below with its paper default.
"""

from __future__ import annotations

import copy
import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.world.geometry import Actuator, Block, WorldSpec, distance_to, patch_of

PAPER_GOAL = (10, -5)
PAPER_STARTS: tuple[tuple[int, int], ...] = ((49, 40), (-29, 40), (-29, -50))
PAPER_MODELS: tuple[str, ...] = ("Llama-3.3-70B-Instruct", "Phi-4", "Llama-3.1-70B-Instruct")


MAX_BACKOFF_S = 30.0
"""Longest wait between two attempts of an LLM call (the launcher's run deadline assumes it)."""
_KEY_FIELD_NAMES = frozenset({"api_key", "apikey", "key", "token", "bearer", "secret", "password"})
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_USERINFO = re.compile(r"^https?://[^/?#]*@")


MAX_SEED = 2**63 - 1
"""The largest seed: numpy's generators take non-negative seeds, and run ids and exports carry it
as a signed 64-bit integer."""


class ConfigError(ValueError):
    """A configuration that cannot run; the message says what and where."""


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)
    """Frozen, no unknown key, no NaN or infinity in any number (a `beta=inf` got through every
    bound and failed deep in a run); a field's attribute docstring is its description (the help of
    the command-line option that sets it, crossllm/cli/options.py)."""


class Obstacle(_Frozen):
    """A rectangle of patches, inclusive on both axes: patches (px, py) with x0 <= px <= x1 and
    y0 <= py <= y1 are blocked (issue #11; semantics of a move into one: see the README)."""

    x0: int
    y0: int
    x1: int
    y1: int

    @model_validator(mode="after")
    def _check_corners(self) -> Obstacle:
        if self.x1 < self.x0 or self.y1 < self.y0:
            raise ValueError(
                f"obstacle [{self.x0}, {self.y0}]..[{self.x1}, {self.y1}]: x1 must be >= x0 and y1 >= y0"
            )
        return self


class WorldConfig(_Frozen):
    """The patch span and edge rule of the world, and its obstacles."""

    min: int = -50
    """Lowest patch coordinate on both axes."""
    max: int = 50
    """Highest patch coordinate on both axes."""
    topology: Literal["box", "torus"] = "box"
    """`box` stops at the edge with NetLogo `fd` semantics; `torus` wraps both axes."""
    obstacles: tuple[Obstacle, ...] = ()
    """Blocked rectangles of patches; empty = the paper's open world."""

    @model_validator(mode="after")
    def _check_span(self) -> WorldConfig:
        if self.max < self.min:
            raise ValueError(f"world.max ({self.max}) is below world.min ({self.min})")
        for i, o in enumerate(self.obstacles):
            if not (self.min <= o.x0 and o.x1 <= self.max and self.min <= o.y0 and o.y1 <= self.max):
                raise ValueError(
                    f"world.obstacles[{i}] [{o.x0}, {o.y0}]..[{o.x1}, {o.y1}] reaches outside the world "
                    f"[{self.min}, {self.max}]"
                )
        return self

    def obstacle_at(self, px: int, py: int) -> int | None:
        """The index of the first obstacle holding patch (px, py), or None."""
        for i, o in enumerate(self.obstacles):
            if o.x0 <= px <= o.x1 and o.y0 <= py <= o.y1:
                return i
        return None

    def spec(self) -> WorldSpec:
        blocks = tuple(Block(o.x0, o.y0, o.x1, o.y1) for o in self.obstacles)
        return WorldSpec(self.min, self.max, self.topology, blocks)


class LlmEndpoint(_Frozen):
    """An OpenAI-compatible chat-completions endpoint (a real LLM server or the HTTP stub).

    The API key itself is never part of a configuration: it comes from an environment variable
    (`api_key_env`) or a file (`api_key_file`), read when the client is built."""

    base_url: str = Field(pattern=r"^https?://")
    """Base URL including the API prefix, e.g. http://127.0.0.1:8000/v1."""
    api_key_env: str | None = None
    """Name of the environment variable holding the API key (the key itself is never stored)."""
    api_key_file: str | None = None
    """Path of a file holding the API key (e.g. a Docker secret under /run/secrets); only the
    path is stored. At most one of api_key_env and api_key_file."""
    response_format: Literal["json_schema", "json_object", "none"] = "json_schema"
    """Structured output request: the policy JSON schema, plain JSON mode, or nothing."""
    timeout_s: float = Field(default=60.0, gt=0.0)
    """Per-attempt time cap on the whole exchange (connect, send, headers and body together: a
    server dribbling bytes is cut off at it), and httpx's per-operation timeout."""
    max_response_bytes: int = Field(default=1 << 20, ge=1024)
    """Cap on one response body (after decompression): a longer one is cut off unread (1 MiB)."""
    max_retries: int = Field(default=3, ge=0, le=10)
    """Retries on 429, 5xx, timeouts and connection errors, with exponential backoff."""
    backoff_s: float = Field(default=0.5, ge=0.0)
    """First backoff delay; doubles per retry."""
    max_backoff_s: float = Field(default=MAX_BACKOFF_S, ge=0.0, le=MAX_BACKOFF_S)
    """Cap on one wait between attempts, whether from the backoff or from a server's Retry-After
    (seconds or an HTTP date, honoured on 429 and 503). At most 30 s."""
    unreachable_s: float = Field(default=60.0, ge=0.0)
    """Connection errors (nothing listening: a server restarting) are retried past `max_retries`
    until this long after the call's first attempt, so a restarted LLM server costs no fallback."""
    temperature: float | None = Field(default=None, ge=0.0, le=2.0)
    max_tokens: int | None = Field(default=800, ge=1)
    schema_text_max_chars: int = Field(default=600, ge=1, le=600)
    """maxLength of the reply's text fields in the JSON schema (600 = the sanitizer's own cap)."""
    schema_integer_fields: tuple[str, ...] = ()
    """Numeric policy fields declared `integer` in the JSON schema: llama.cpp's grammar enforces an
    integer's range but not a number's (the sanitizer clamps the rest either way)."""

    @model_validator(mode="before")
    @classmethod
    def _no_key_in_config(cls, data: Any) -> Any:
        # Raised as a value error, so the message never echoes the value (see _format_validation).
        if isinstance(data, Mapping):
            for name in data:
                if str(name).lower().replace("-", "_") in _KEY_FIELD_NAMES:
                    raise ValueError(
                        f"{name!r} is not a field: an API key never goes into a configuration; "
                        "name its environment variable (api_key_env) or its file (api_key_file)"
                    )
        return data

    @model_validator(mode="after")
    def _check_key_source(self) -> LlmEndpoint:
        if self.api_key_env is not None and not _ENV_NAME.fullmatch(self.api_key_env):
            raise ValueError(
                "api_key_env must be the name of an environment variable (letters, digits, '_'), "
                "not the key itself"
            )
        if self.api_key_env and self.api_key_file:
            raise ValueError("give api_key_env or api_key_file, not both")
        if self.api_key_file is not None and not self.api_key_file.strip():
            raise ValueError("api_key_file is empty: give the path of the file that holds the key")
        if _USERINFO.match(self.base_url):
            raise ValueError(
                "base_url carries credentials (user:password@): put the key in api_key_env or api_key_file"
            )
        return self


class Platform(_Frozen):
    """A robot's physical limits (issue #11, heterogeneous platforms). The sanitizer clamps the
    robot's policy to them and its prompts state them; the noise is drawn by the world from its
    own seeded stream. The defaults are the paper's platform: the policy ranges, no noise."""

    max_step: float = Field(default=3.0, ge=0.5, le=3.0)
    """Largest translation per tick (caps step_size and near_step_size; at least the schema's
    smallest step_size, 0.5)."""
    max_turn_deg: float = Field(default=60.0, ge=3.0, le=60.0)
    """Largest rotation per tick (caps max_turn_deg; at least the schema's smallest, 3)."""
    step_noise: float = Field(default=0.0, ge=0.0, le=1.0)
    """Standard deviation of the executed translation, relative to the commanded one."""
    turn_noise_deg: float = Field(default=0.0, ge=0.0, le=45.0)
    """Standard deviation, in degrees, of the executed rotation around the commanded one."""

    def actuator(self, slot: int) -> Actuator:
        """This platform as the world executes it for roster slot `slot`."""
        return Actuator(slot, self.max_step, self.max_turn_deg, self.step_noise, self.turn_noise_deg)


class RobotSlot(_Frozen):
    """One roster slot: the robot's identity, start pose and LLM backend."""

    robot_id: str = Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")
    """Stable id used in exports and key expressions."""
    start: tuple[float, float]
    """Start position (x, y); the robot starts facing the goal unless `heading` is given."""
    model: str = Field(min_length=1)
    """Model name sent to the LLM backend (and the stub's personality)."""
    heading: float | None = None
    """Initial heading in degrees (0 = north, clockwise); None = facing the goal."""
    llm: LlmEndpoint | None = None
    """This robot's own endpoint when `llm.backend = "http"`; None = `llm.endpoint`."""
    platform: Platform | None = None
    """This robot's physical limits; None = the paper's platform."""


class LlmConfig(_Frozen):
    """How policies are written. `stub` is the deterministic in-process policy writer."""

    backend: Literal["stub", "http", "none", "rule"] = "stub"
    """`stub`: the deterministic stub; `http`: an OpenAI-compatible endpoint; `none`: no LLM at
    all, every robot runs DEFAULT_POLICY (the RL-only baseline); `rule`: the rule-based advisor
    (shared/llm/rule.py), a scripted policy writer reading the prompt's data in the LLM's place."""
    endpoint: LlmEndpoint | None = None
    """Default endpoint of every robot for the `http` backend (a slot's `llm` overrides it)."""
    stub_faults: str = ""
    """Stub fault mix, e.g. `garbage=0.1,python_dict=0.1` or `all=0.05`; empty = no faults."""
    stub_latency_ms: float = Field(default=0.0, ge=0.0)
    """Latency the stub reports (deterministic; not slept in-process)."""
    tick_call_cap: int = Field(default=2000, ge=0)
    """Per-robot cap on tick-level LLM calls (controller `llm_tick`); past it the regional rule acts."""
    token_budget: int | None = Field(default=None, ge=0)
    """Per-run budget of prompt + completion tokens over all robots. A boundary's calls are made
    only while the calls before it spent less; after that every robot falls back (SPEC 2)."""
    prompt_history: Literal["full", "table"] = "full"
    """How a refinement prompt writes the robot's complete history H_i^k: `full` = one JSON object
    per round (~195 SmolLM2 tokens a round), `table` = the same values, none rounded, as one
    columnar table (policies flattened, action and advice names coded; ~97 a round) with the static
    part of the prompt first and the per-round state last, and the board B^k written once, as a
    second such table (the full form writes it as prose and as JSON), so a K = 30 prompt of three
    robots fits an 8,192-token context (6,036 tokens against 9,440), an eight-robot round-10 prompt
    does too (6,272 against 9,720), and a server's prefix cache serves all but the newest row.
    Either form gives the stub the same reply text (its token counts, and the HTTP stub's injected
    faults, follow the prompt's own text); `crossllm run --llm local` sets `table`."""


class BoardDelivery(_Frozen):
    """How the board reaches each robot (issue #11, communication quality). Every robot draws from
    its own seeded stream, so robots see different boards; the refinement prompt and the
    best-shared rule use what the robot received (the UCB credit is the robot's own outcome, which
    it always knows). The defaults are the paper's perfect board."""

    loss: float = Field(default=0.0, ge=0.0, lt=1.0)
    """Probability that one entry of the board (another robot's summary) is lost for this robot."""
    delay_rounds: int = Field(default=0, ge=0)
    """The board a robot reads after round k is B^(k - delay_rounds) (none while k <= delay)."""
    tick_noise: float = Field(default=0.0, ge=0.0)
    """Standard deviation, in ticks, of Gaussian noise on the finish ticks of received entries."""

    @property
    def perfect(self) -> bool:
        return self.loss == 0.0 and self.delay_rounds == 0 and self.tick_noise == 0.0


class ExperimentConfig(_Frozen):
    """The fully resolved configuration of one run."""

    config: str = "C4"
    """Preset name this configuration was built from (C1-C4 or a variant)."""
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    """Master seed; every robot's generator derives from (seed, slot index). 0 to 2^63 - 1."""
    rounds: int = Field(default=30, ge=1)
    """K: rounds per experiment (= LLM calls per robot)."""
    max_ticks: int = Field(default=1000, ge=1, le=40_000)
    """T_max: control ticks per round before a timeout (at most 40,000: a round's ticks travel
    as one message, held to the bus's 32 MiB cap)."""
    goal: tuple[int, int] = PAPER_GOAL
    """Goal patch (x, y)."""
    world: WorldConfig = WorldConfig()
    roster: tuple[RobotSlot, ...] = ()
    """Robots in slot order; empty = the paper's three robots."""
    board: bool = True
    """Shared board on: refinement prompts carry B^k and the best shared policy."""
    ucb: bool = True
    """UCB1 refinement-mode advice on."""
    ucb_c: float = Field(default=1.4, ge=0.0)
    """UCB exploration coefficient c."""
    controller: Literal["rule", "dqn", "double_dqn", "llm_tick"] = "double_dqn"
    """Tick-level control: regional rule (C3), vanilla DQN (C1/C2), Double DQN (C4), or the LLM
    itself at every tick (the per-tick-LLM baseline)."""
    state_dim: Literal[5, 15] = 15
    """DQN input: 5 = navigation only, 15 = navigation + policy + prior."""
    gamma: float = Field(default=0.99, gt=0.0, le=1.0)
    loss: Literal["smooth_l1", "mse"] = "smooth_l1"
    epsilon_decay: float = Field(default=0.997, gt=0.0, le=1.0)
    reward: Literal["c4", "progress"] = "c4"
    """Tick reward: paper Table I (`c4`) or the C1/C2 distance-progress reward."""
    beta: float = Field(default=0.05, ge=0.0)
    """Additive LLM-prior bias in action selection and in the Double DQN target's argmax."""
    learner_backend: Literal["fast", "reference", "torch"] = "fast"
    """`fast` = hand-written numpy MLP; `reference` = plain torch autograd; `torch` = hand-written
    backward and Adam in torch ops, the reference's updates bit for bit (same updates)."""
    llm: LlmConfig = LlmConfig()
    board_delivery: BoardDelivery = BoardDelivery()
    """Communication quality of the board; the default is the paper's lossless, timely board."""
    refine_rounds: int | None = Field(default=None, ge=0)
    """Advice timing M: the policy writer refines only after rounds 1..M; from then on every robot
    keeps its policy, with no call (0 = the initial policy only; None = every boundary, the paper)."""
    eval_every: int = Field(default=0, ge=0)
    """E: after every E-th round each robot runs greedy evaluation episodes (0 = none)."""
    eval_episodes: int = Field(default=1, ge=1, le=100)
    """Evaluation episodes per evaluation point and robot."""

    @model_validator(mode="after")
    def _check_task(self) -> ExperimentConfig:
        if self.eval_every > 0 and self.controller == "llm_tick":
            raise ValueError(
                f"eval_every = {self.eval_every}: evaluation rollouts need a controller that acts greedily "
                "without an LLM (rule, dqn, double_dqn); controller 'llm_tick' calls its LLM every tick "
                "and an evaluation makes no LLM call (set eval_every = 0)"
            )
        if self.refine_rounds is not None:
            if self.refine_rounds > self.rounds:
                raise ValueError(
                    f"refine_rounds = {self.refine_rounds} exceeds rounds (K = {self.rounds}): the advice "
                    f"timing M refines after rounds 1..M, so M may be at most K"
                )
            if self.llm.backend == "none":
                raise ValueError(
                    f"refine_rounds = {self.refine_rounds} with llm.backend 'none': there is no policy "
                    "writer whose advice could be timed (drop refine_rounds or choose a backend)"
                )
        if self.llm.backend == "rule" and self.controller == "llm_tick":
            raise ValueError(
                "llm.backend 'rule' with controller 'llm_tick': the rule-based advisor writes round "
                "policies, not per-tick actions (choose controller rule, dqn or double_dqn)"
            )
        world = self.world.spec()
        gx, gy = self.goal
        if not world.contains_patch(gx, gy):
            raise ValueError(
                f"goal {list(self.goal)} lies outside the world [{world.min_pcor}, {world.max_pcor}]"
            )
        blocked = self.world.obstacle_at(gx, gy)
        if blocked is not None:
            o = self.world.obstacles[blocked]
            raise ValueError(
                f"goal {list(self.goal)} lies inside world.obstacles[{blocked}] "
                f"[{o.x0}, {o.y0}]..[{o.x1}, {o.y1}]"
            )
        if "roster" in self.model_fields_set and not self.roster:
            raise ValueError("roster is empty (N = 0): give at least one robot, or omit it for the paper's")
        ids = [slot.robot_id for slot in self.roster]
        if len(set(ids)) != len(ids):
            raise ValueError(f"roster robot_ids must be unique, got {ids}")
        # no roster given: the paper's starts must fit this world and goal too
        where = "roster[{i}]" if self.roster else "the paper's roster (no roster given), robot {i}"
        for i, slot in enumerate(self.robots):
            x, y = slot.start
            if not (math.isfinite(x) and math.isfinite(y)) or not world.contains(x, y):
                raise ValueError(
                    f"{where.format(i=i)} ({slot.robot_id}): start {list(slot.start)} lies outside the world"
                    f" [{world.min_pcor}, {world.max_pcor}]"
                )
            if (patch_of(x), patch_of(y)) == (gx, gy):
                raise ValueError(
                    f"{where.format(i=i)} ({slot.robot_id}): start {list(slot.start)} is on the goal patch"
                )
            blocked = self.world.obstacle_at(patch_of(x), patch_of(y))
            if blocked is not None:
                o = self.world.obstacles[blocked]
                raise ValueError(
                    f"{where.format(i=i)} ({slot.robot_id}): start {list(slot.start)} lies inside "
                    f"world.obstacles[{blocked}] [{o.x0}, {o.y0}]..[{o.x1}, {o.y1}]"
                )
        if self.llm.backend == "http":
            missing = [slot.robot_id for slot in self.robots if self.endpoint_for(slot) is None]
            if missing:
                raise ValueError(
                    f"llm.backend is 'http' but robots {missing} have no endpoint: "
                    "set llm.endpoint.base_url or a roster slot's llm.base_url"
                )
        return self

    def endpoint_for(self, slot: RobotSlot) -> LlmEndpoint | None:
        """The endpoint a robot's LLM calls go to: its slot's own, else the default."""
        return slot.llm or self.llm.endpoint

    @property
    def world_spec(self) -> WorldSpec:
        """The world as it executes motion: its obstacles, and the platforms of the robots that
        have one (with the seed of their actuation noise); the paper's world has neither."""
        spec = self.world.spec()
        actuators = tuple(
            (slot.robot_id, slot.platform.actuator(i))
            for i, slot in enumerate(self.robots)
            if slot.platform is not None
        )
        return replace(spec, actuators=actuators, seed=self.seed) if actuators else spec

    @property
    def robots(self) -> tuple[RobotSlot, ...]:
        return self.roster or paper_roster()

    def start_distance(self, slot: RobotSlot) -> float:
        return distance_to(self.world_spec, slot.start[0], slot.start[1], *self.goal)


def paper_roster() -> tuple[RobotSlot, ...]:
    """The paper's three robots: fixed starts, each paired with its model."""
    return tuple(
        RobotSlot(robot_id=f"r{i + 1}", start=(float(x), float(y)), model=model)
        for i, ((x, y), model) in enumerate(zip(PAPER_STARTS, PAPER_MODELS, strict=True))
    )


def generated_roster(
    n: int,
    goal: tuple[int, int] = PAPER_GOAL,
    world: WorldConfig | None = None,
    models: Sequence[str] = PAPER_MODELS,
) -> tuple[RobotSlot, ...]:
    """N robots at the paper's start distance around the goal, models cycled (N = 3: the paper's).

    Starts are spread evenly, by arc length, over the part of the circle that lies inside the
    world, so every robot has the paper's start distance and lower bound L.
    """
    if n < 1:
        raise ConfigError(f"the roster needs at least one robot, got N = {n}")
    if n == len(PAPER_STARTS) and goal == PAPER_GOAL and world is None:
        return paper_roster()
    w = world or WorldConfig()
    radius = math.hypot(PAPER_STARTS[0][0] - PAPER_GOAL[0], PAPER_STARTS[0][1] - PAPER_GOAL[1])
    steps = 36000
    feasible = []
    for i in range(steps):
        theta = math.radians(i * 360.0 / steps)
        x, y = goal[0] + radius * math.sin(theta), goal[1] + radius * math.cos(theta)
        if w.min <= x <= w.max and w.min <= y <= w.max:
            feasible.append((round(x, 3), round(y, 3)))
    if len(feasible) < n:
        raise ConfigError(
            f"the world has no room for {n} starts at distance {radius:.2f} from goal {list(goal)}"
        )
    picks = [feasible[int((i + 0.5) * len(feasible) / n)] for i in range(n)]
    return tuple(
        RobotSlot(robot_id=f"r{i + 1}", start=start, model=models[i % len(models)])
        for i, start in enumerate(picks)
    )


# SPEC section 6 / paper Table "Controller Configurations": each preset's factor values.
_C4: dict[str, Any] = dict(board=True, ucb=True, controller="double_dqn", state_dim=15, gamma=0.99,
                           loss="smooth_l1", epsilon_decay=0.997, reward="c4", beta=0.05)  # fmt: skip
PRESETS: Mapping[str, Mapping[str, Any]] = {
    "C1": dict(board=False, ucb=False, controller="dqn", state_dim=5, gamma=0.95, loss="mse",
               epsilon_decay=0.9995, reward="progress", beta=0.0),
    "C2": dict(board=True, ucb=True, controller="dqn", state_dim=5, gamma=0.95, loss="mse",
               epsilon_decay=0.9995, reward="progress", beta=0.0),
    "C3": dict(board=True, ucb=True, controller="rule"),
    "C4": _C4,
    # Single-factor ablations of C4 (the paper's Future Work): exactly one factor differs.
    "C4-no-board": {**_C4, "board": False},
    "C4-no-ucb": {**_C4, "ucb": False},
    "C4-state5": {**_C4, "state_dim": 5},
    "C4-vanilla-dqn": {**_C4, "controller": "dqn"},
    "C4-beta0": {**_C4, "beta": 0.0},
    "C4-ucb-c0.5": {**_C4, "ucb_c": 0.5},
    "C4-ucb-c1.4": {**_C4, "ucb_c": 1.4},
    "C4-ucb-c2.8": {**_C4, "ucb_c": 2.8},
    # Baselines: C4's Double DQN under a fixed DEFAULT_POLICY with no LLM call at all.
    "RL-only": {**_C4, "board": False, "ucb": False, "llm": {"backend": "none"}},
    # C4 with the rule-based advisor in the LLM's place (issue #23): same data, same boundaries.
    "C4-rule": {**_C4, "llm": {"backend": "rule"}},
    # Advice timing (issue #23): C4 whose LLM refines only after the first M rounds, then keeps.
    "C4-M5": {**_C4, "refine_rounds": 5},
    "C4-M10": {**_C4, "refine_rounds": 10},
    "C4-M15": {**_C4, "refine_rounds": 15},
    # C3 with the LLM instead of the regional rule at every tick: what the paper's design avoids.
    "LLM-per-tick": {"board": True, "ucb": True, "controller": "llm_tick"},
    # Issue #11 communication quality: C4 with each robot's board lossy (30 % of the other robots'
    # entries lost), one round late and with noisy finish ticks (sd 25 ticks).
    "C4-lossy-board": {**_C4, "board_delivery": {"loss": 0.3, "delay_rounds": 1, "tick_noise": 25.0}},
    # Issue #11 obstacles: a 5 x 5 block 8 patches along each paper robot's straight line to the
    # goal, and each robot starting 90 deg clockwise of the goal direction (facing the goal, the
    # paper's goal-seeking actions walk the blocked line and stay stuck: only a curved path passes).
    "C4-obstacles": {**_C4, "world": {"obstacles": [
        {"x0": 42, "y0": 32, "x1": 46, "y1": 36}, {"x0": -26, "y0": 32, "x1": -22, "y1": 36},
        {"x0": -26, "y0": -46, "x1": -22, "y1": -42}]},
        "roster": [{"robot_id": f"r{i + 1}", "start": list(xy), "model": model, "heading": h}
                   for i, (xy, model, h) in enumerate(
                       zip(PAPER_STARTS, PAPER_MODELS, (310.9, 229.1, 130.9), strict=True))]},
    # Issue #11 heterogeneous platforms: the paper's robots on three platforms (r1 the paper's
    # unconstrained one, stated; r2 slow and stiff; r3 noisy actuation).
    "C4-hetero": {**_C4, "roster": [
        {"robot_id": f"r{i + 1}", "start": list(xy), "model": model, "platform": platform}
        for i, (xy, model, platform) in enumerate(zip(PAPER_STARTS, PAPER_MODELS, (
            {"max_step": 3.0, "max_turn_deg": 60.0},
            {"max_step": 1.0, "max_turn_deg": 30.0},
            {"step_noise": 0.1, "turn_noise_deg": 5.0}), strict=True))]},
}  # fmt: skip
VARIANTS: tuple[str, ...] = ("C4-obstacles", "C4-lossy-board", "C4-hetero")
"""The Future Work's task variants (issue #11): C4 on a changed task, not a changed method."""
BASELINES: tuple[str, ...] = ("RL-only", "LLM-per-tick", "C4-rule")
TIMING: tuple[str, ...] = ("C4-M5", "C4-M10", "C4-M15")
"""The advice-timing sweep (issue #23): refine only after the first M of K = 30 rounds, then keep."""
ABLATIONS: tuple[str, ...] = tuple(
    n for n in PRESETS if n.startswith("C4-") and n not in (*VARIANTS, *BASELINES, *TIMING)
)


def preset_names(spec: str) -> list[str]:
    """`all` = C1-C4, `ablations` = the C4 single-factor variants and the baselines, `variants` =
    C4 and its task variants (obstacles, lossy board, heterogeneous platforms), `timing` = C4 and
    its advice-timing sweep (C4-M5, C4-M10, C4-M15), or a comma-separated list of preset names."""
    if spec == "all":
        return list(PAPER_CONFIGS)
    if spec == "timing":
        return ["C4", *TIMING]
    if spec == "variants":
        return ["C4", *VARIANTS]
    if spec == "ablations":
        return ["C4", *ABLATIONS, *BASELINES]
    names = [name.strip() for name in spec.split(",") if name.strip()]
    unknown = [name for name in names if name not in PRESETS]
    if not names or unknown:
        raise ConfigError(
            f"unknown configuration {', '.join(unknown) or spec!r}; presets are {', '.join(PRESETS)}"
        )
    return names


PAPER_CONFIGS: tuple[str, ...] = ("C1", "C2", "C3", "C4")


def _set_dotted(target: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = target
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {dotted!r}: {part!r} is not a section")
        node = child
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """`key=value` with a dotted key; the value is JSON when it parses (numbers, lists, bools)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {text!r} must look like key=value (e.g. ucb_c=2.8)")
    try:
        value: Any = json.loads(raw)
    except ValueError:
        value = raw
    check_numbers(value, f"override {text!r}")
    return key.strip(), value


MAX_INT = MAX_SEED
"""The largest whole number a configuration value may be (a seed's bound too): every export and
spec is JSON, and a wider integer would not survive it (orjson, SQLite: 64 bits)."""


def check_numbers(value: Any, where: str) -> None:
    """ConfigError when `value` (a parsed override or file, walked whole) holds a whole number past
    64 bits: caught here, where it was written, not when a spec or an export is rendered."""
    if isinstance(value, bool):
        return
    if isinstance(value, int) and not -MAX_INT - 1 <= value <= MAX_INT:
        raise ConfigError(f"{where}: the number {value} does not fit in 64 bits (at most {MAX_INT})")
    if isinstance(value, dict):
        for item in value.values():
            check_numbers(item, where)
    elif isinstance(value, list):
        for item in value:
            check_numbers(item, where)


def load_config_file(path: Path) -> dict[str, Any]:
    """A TOML or JSON file of factor values (same keys as ExperimentConfig)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"config file {path}: cannot read it ({exc.strerror})") from exc
    try:
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(
            f"config file {path}: not valid {path.suffix.lstrip('.') or 'TOML'}: {exc}"
        ) from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: the top level must be a table/object")
    check_numbers(data, f"config file {path}")
    return data


def _format_validation(exc: ValidationError, where: str) -> str:
    lines = [f"{where}: invalid configuration"]
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"  {loc}: {msg}" + (f" (got {err['input']!r})" if err["type"] != "value_error" else ""))
    return "\n".join(lines)


def resolve_config(
    preset: str | None = None,
    file_values: Mapping[str, Any] | None = None,
    overrides: Sequence[tuple[str, Any]] = (),
    where: str = "configuration",
) -> ExperimentConfig:
    """preset factors <- config file <- overrides, validated once at the end.

    The preset is the CLI's, else the file's `preset`, else the file's `config` when that names
    a preset, else C4. The file's `config` may also be a free label for a variant.
    """
    values = dict(file_values or {})
    file_preset = values.pop("preset", None)
    label = values.get("config")
    if not isinstance(file_preset, str | None):
        raise ConfigError(f"{where}: preset must be a preset name, got {file_preset!r}")
    name = preset or file_preset or (label if isinstance(label, str) and label in PRESETS else None) or "C4"
    if name not in PRESETS:
        raise ConfigError(f"{where}: unknown preset {name!r}; presets are {', '.join(PRESETS)}")
    layered: dict[str, Any] = {**copy.deepcopy(dict(PRESETS[name])), "config": name}
    for key, value in values.items():
        _set_dotted(layered, key, value)
    for key, value in overrides:
        _set_dotted(layered, key, value)
    try:
        return ExperimentConfig.model_validate(layered)
    except ValidationError as exc:
        raise ConfigError(_format_validation(exc, where)) from exc
