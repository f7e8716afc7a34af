"""The world with NetLogo semantics (SPEC section 1, section 10).

Coordinates are continuous; patches are integer centres; headings are degrees with 0 = north (+y),
90 = east (+x), clockwise. Everything here is a pure function of its arguments.

Obstacles (issue #11) are inclusive rectangles of patches. A point is *free* when it lies inside the
world (box: [lo, hi) on both axes) and its patch (round half up, `patch_of`) is in no obstacle.
`fd d` with obstacles: unit steps while the end point of each is free; the first blocked unit step
ends the move (nothing more is tried); if every unit step was taken, the fractional remainder is
tried once as a single jump, taken only if its end point is free. Only end points are tested, as
NetLogo's `patch-ahead` does: a diagonal step may clip the corner of an obstacle patch but never
ends inside one. At the box edge alone this is SPEC 10's rule (past a blocked unit step the longer
jump in the same direction is outside too). On a torus every end point is wrapped before the test.
Without obstacles the paper's code path runs unchanged (bit-identical, as fast).

Actuators (issue #11, heterogeneous platforms) are the per-robot limits and actuation noise the
world applies when it executes a move; they ride on the WorldSpec so every place that executes
motion (in-process, the world service, the gym adapters) applies the same physics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from shared.policy.schema import Action, Policy

Topology = Literal["box", "torus"]


@dataclass(frozen=True)
class Block:
    """An obstacle: patches (px, py) with x0 <= px <= x1 and y0 <= py <= y1 (inclusive)."""

    x0: int
    y0: int
    x1: int
    y1: int

    def holds(self, px: int, py: int) -> bool:
        return self.x0 <= px <= self.x1 and self.y0 <= py <= self.y1


@dataclass(frozen=True)
class Actuator:
    """One robot's platform as the world executes it: the commanded move is capped at
    max_step / max_turn_deg, then noise is added (relative sd on the translation, degrees sd on the
    rotation) from the stream of (seed, slot, round, tag..., tick). Defaults = the paper's robot."""

    slot: int
    max_step: float = 3.0
    max_turn_deg: float = 60.0
    step_noise: float = 0.0
    turn_noise_deg: float = 0.0

    @property
    def noisy(self) -> bool:
        return self.step_noise > 0.0 or self.turn_noise_deg > 0.0


@dataclass(frozen=True)
class WorldSpec:
    """Patches min..max on both axes; the world edge lies half a patch outside them.

    `obstacles` are blocked patch rectangles; `actuators` maps robot ids with a non-paper platform
    to their Actuator and `seed` is the run's master seed (the actuation noise streams derive from
    it). All three are empty / 0 in the paper's world."""

    min_pcor: int = -50
    max_pcor: int = 50
    topology: Topology = "box"
    obstacles: tuple[Block, ...] = ()
    actuators: tuple[tuple[str, Actuator], ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_pcor < self.min_pcor:
            raise ValueError(f"world max {self.max_pcor} is below world min {self.min_pcor}")
        if self.topology not in ("box", "torus"):
            raise ValueError(f"world topology must be 'box' or 'torus', got {self.topology!r}")

    def blocked_patch(self, px: int, py: int) -> bool:
        """Whether patch (px, py) lies in an obstacle."""
        return any(b.holds(px, py) for b in self.obstacles)

    def free(self, x: float, y: float) -> bool:
        """Inside the world and not on an obstacle patch (the end-point test of `fd`)."""
        if not self.contains(x, y):
            return False
        px, py = patch_of(x), patch_of(y)
        return not any(b.holds(px, py) for b in self.obstacles)

    @property
    def lo(self) -> float:
        return self.min_pcor - 0.5

    @property
    def hi(self) -> float:
        return self.max_pcor + 0.5

    @property
    def size(self) -> float:
        return self.hi - self.lo

    def contains(self, x: float, y: float) -> bool:
        """Inside the half-open box [lo, hi) on both axes."""
        return self.lo <= x < self.hi and self.lo <= y < self.hi

    def contains_patch(self, px: int, py: int) -> bool:
        return self.min_pcor <= px <= self.max_pcor and self.min_pcor <= py <= self.max_pcor


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    heading: float


def normalize_heading(h: float) -> float:
    """Heading kept in [0, 360); a tiny negative float must not become 360.0."""
    out = h % 360.0
    return 0.0 if out >= 360.0 else out


def patch_of(v: float) -> int:
    """NetLogo's patch rule: the patch whose centre is nearest, floor(v + 0.5)."""
    return math.floor(v + 0.5)


def subtract_headings(h1: float, h2: float) -> float:
    """NetLogo `subtract-headings`: the signed smallest turn from h2 to h1, in (-180, 180]."""
    diff = (h1 - h2) % 360.0
    if diff >= 360.0:
        diff = 0.0
    return diff - 360.0 if diff > 180.0 else diff


def _delta(world: WorldSpec, x: float, y: float, gx: float, gy: float) -> tuple[float, float]:
    dx, dy = gx - x, gy - y
    if world.topology == "torus":
        size = world.size
        dx -= size * round(dx / size)
        dy -= size * round(dy / size)
    return dx, dy


def distance_to(world: WorldSpec, x: float, y: float, gx: float, gy: float) -> float:
    """Euclidean distance to the goal patch centre (shortest wrapped distance on a torus)."""
    dx, dy = _delta(world, x, y, gx, gy)
    return math.hypot(dx, dy)


def towards(world: WorldSpec, x: float, y: float, gx: float, gy: float) -> float | None:
    """NetLogo `towards`: atan2(dx, dy) in degrees mod 360; None at the goal centre itself."""
    dx, dy = _delta(world, x, y, gx, gy)
    if dx == 0.0 and dy == 0.0:
        return None
    return normalize_heading(math.degrees(math.atan2(dx, dy)))


def angle_error(world: WorldSpec, pose: Pose, gx: float, gy: float) -> float:
    """Signed error e = subtract-headings(towards, heading); e = 0 at the goal centre (SPEC 10)."""
    target = towards(world, pose.x, pose.y, gx, gy)
    return 0.0 if target is None else subtract_headings(target, pose.heading)


def _wrap(world: WorldSpec, v: float) -> float:
    out = (v - world.lo) % world.size + world.lo
    return world.lo if out >= world.hi else out


def forward(world: WorldSpec, pose: Pose, dist: float) -> Pose:
    """NetLogo `fd` (SPEC section 10).

    Box: unit steps while each stays inside; a blocked unit step ends the loop; then the
    remaining distance is tried once as a single jump, taken only if it stays inside.
    Torus: the move always happens and both axes wrap.
    """
    rad = math.radians(pose.heading)
    sx, sy = math.sin(rad), math.cos(rad)
    if world.obstacles:
        return _forward_blocked(world, pose, dist, sx, sy)
    if world.topology == "torus":
        return Pose(_wrap(world, pose.x + dist * sx), _wrap(world, pose.y + dist * sy), pose.heading)
    x, y, remaining = pose.x, pose.y, dist
    while remaining >= 1.0:
        nx, ny = x + sx, y + sy
        if not world.contains(nx, ny):
            break
        x, y, remaining = nx, ny, remaining - 1.0
    if remaining > 0.0:
        nx, ny = x + remaining * sx, y + remaining * sy
        if world.contains(nx, ny):
            x, y = nx, ny
    return Pose(x, y, pose.heading)


def _forward_blocked(world: WorldSpec, pose: Pose, dist: float, sx: float, sy: float) -> Pose:
    """`fd` with obstacles (module docstring): unit steps while each end point is free; a blocked
    one ends the move; after all unit steps the fractional remainder is tried once as a jump."""
    torus = world.topology == "torus"
    x, y, remaining = pose.x, pose.y, dist
    while remaining >= 1.0:
        nx, ny = x + sx, y + sy
        if torus:
            nx, ny = _wrap(world, nx), _wrap(world, ny)
        if not world.free(nx, ny):
            return Pose(x, y, pose.heading)
        x, y, remaining = nx, ny, remaining - 1.0
    if remaining > 0.0:
        nx, ny = x + remaining * sx, y + remaining * sy
        if torus:
            nx, ny = _wrap(world, nx), _wrap(world, ny)
        if world.free(nx, ny):
            x, y = nx, ny
    return Pose(x, y, pose.heading)


@dataclass(frozen=True)
class Motion:
    """The commanded motion of one action: signed turn (+ = clockwise/right) and forward distance."""

    turn_deg: float
    forward: float


def action_motion(action: Action, policy: Policy, error: float) -> Motion:
    """Action -> motion with the active policy (SPEC section 2).

    TURN_* rotate toward the goal by min(omega, |e|), right when e > 0; e = 180 exactly is
    positive and so turns right. FORWARD(_SMALL) translate by delta (delta_near) without turning.
    """
    turns = action in (Action.TURN_ONLY, Action.TURN_AND_FORWARD, Action.TURN_AND_FORWARD_SMALL)
    turn = 0.0
    if turns:
        magnitude = min(policy.max_turn_deg, abs(error))
        turn = magnitude if error > 0 else -magnitude if magnitude > 0 else 0.0
    if action in (Action.FORWARD, Action.TURN_AND_FORWARD):
        dist = policy.step_size
    elif action in (Action.FORWARD_SMALL, Action.TURN_AND_FORWARD_SMALL):
        dist = policy.near_step_size
    else:
        dist = 0.0
    return Motion(turn, dist)


def cap_motion(motion: Motion, actuator: Actuator) -> Motion:
    """The commanded motion within the platform: |turn| <= max_turn_deg, forward <= max_step."""
    turn = motion.turn_deg
    if abs(turn) > actuator.max_turn_deg:
        turn = math.copysign(actuator.max_turn_deg, turn)
    return Motion(turn, min(motion.forward, actuator.max_step))


def noisy_motion(motion: Motion, actuator: Actuator, z_turn: float, z_step: float) -> Motion:
    """The executed motion of a noisy platform from two standard-normal draws.

    A component is perturbed only when it is commanded (non-zero): turn + turn_noise_deg * z_turn,
    forward * (1 + step_noise * z_step), the latter floored at 0 (a robot never moves backwards)."""
    turn = motion.turn_deg + actuator.turn_noise_deg * z_turn if motion.turn_deg != 0.0 else 0.0
    fwd = max(0.0, motion.forward * (1.0 + actuator.step_noise * z_step)) if motion.forward != 0.0 else 0.0
    return Motion(turn, fwd)


def execute(world: WorldSpec, pose: Pose, motion: Motion) -> Pose:
    """Rotate by the motion's turn, then `fd` its forward distance."""
    turned = Pose(pose.x, pose.y, normalize_heading(pose.heading + motion.turn_deg))
    if motion.forward == 0.0:
        return turned
    return forward(world, turned, motion.forward)


def on_patch(pose: Pose, px: int, py: int) -> bool:
    """Success test: the turtle's patch equals the goal patch."""
    return patch_of(pose.x) == px and patch_of(pose.y) == py
