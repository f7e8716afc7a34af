"""The world's NetLogo rules, re-derived from SPEC sections 1, 2 and 10 (not from shared/world).

Coordinates are continuous; a turtle's patch is (floor(x + 0.5), floor(y + 0.5)); headings are
degrees, 0 = north (+y), 90 = east (+x), clockwise, in [0, 360). The box world's edge is half a
patch outside the outermost patch centres, inside = [lo, hi) on both axes; a torus wraps both axes.

Issue #11 (the README's obstacle and platform rules, re-implemented here from their text):
- obstacles are inclusive patch rectangles; `fd` with obstacles walks unit steps while the end
  point of each (wrapped first on a torus) is inside and on no obstacle patch; a blocked unit
  step ends the move; after all unit steps the fractional remainder is tried once as a jump.
- a platform caps the commanded |turn| at max_turn_deg and the forward distance at max_step; a
  noisy one executes turn + turn_noise_deg * z1 (only if the turn is non-zero) and
  forward * (1 + step_noise * z2) floored at 0 (only if the forward is non-zero), where (z1, z2) is
  `numpy.random.default_rng([seed, slot, round, 1101, tick]).standard_normal(2)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy

NOISE_TAG = 1101
"""The stream tag of the training rounds' actuation noise (the README)."""

TURNING = ("TURN_ONLY", "TURN_AND_FORWARD", "TURN_AND_FORWARD_SMALL")
FULL_STEP = ("FORWARD", "TURN_AND_FORWARD")
SMALL_STEP = ("FORWARD_SMALL", "TURN_AND_FORWARD_SMALL")


@dataclass(frozen=True)
class Grid:
    """Patches min_pcor..max_pcor on both axes; `torus` wraps, else the box stops `fd`."""

    min_pcor: int = -50
    max_pcor: int = 50
    torus: bool = False
    blocks: tuple[tuple[int, int, int, int], ...] = ()
    """Obstacles (x0, y0, x1, y1), inclusive patch rectangles."""

    @property
    def lo(self) -> float:
        return self.min_pcor - 0.5

    @property
    def hi(self) -> float:
        return self.max_pcor + 0.5

    @property
    def size(self) -> float:
        return float(self.max_pcor - self.min_pcor + 1)

    def inside(self, x: float, y: float) -> bool:
        return self.lo <= x < self.hi and self.lo <= y < self.hi

    def on_obstacle(self, x: float, y: float) -> bool:
        px, py = patch(x), patch(y)
        return any(x0 <= px <= x1 and y0 <= py <= y1 for x0, y0, x1, y1 in self.blocks)


def patch(v: float) -> int:
    """SPEC 1: the patch whose centre is nearest, floor(v + 0.5) (so -4.5 -> -4, 4.5 -> 5)."""
    return math.floor(v + 0.5)


def heading_mod(h: float) -> float:
    """A heading in [0, 360): -1e-17 % 360 gives 360.0 in floats, which is 0."""
    out = math.fmod(h, 360.0)
    if out < 0.0:
        out += 360.0
    return 0.0 if out >= 360.0 else out


def offset(grid: Grid, x: float, y: float, gx: float, gy: float) -> tuple[float, float]:
    """(dx, dy) from (x, y) to (gx, gy); on a torus the shortest wrapped offset on each axis."""
    dx, dy = gx - x, gy - y
    if grid.torus:
        half = grid.size / 2.0
        dx = (dx + half) % grid.size - half
        dy = (dy + half) % grid.size - half
    return dx, dy


def distance(grid: Grid, x: float, y: float, gx: float, gy: float) -> float:
    """SPEC 1: Euclidean distance to the goal patch centre."""
    dx, dy = offset(grid, x, y, gx, gy)
    return math.sqrt(dx * dx + dy * dy)


def towards(grid: Grid, x: float, y: float, gx: float, gy: float) -> float | None:
    """SPEC 1: atan2(dx, dy) in degrees mod 360 (0 = north, clockwise); None at the goal centre."""
    dx, dy = offset(grid, x, y, gx, gy)
    if dx == 0.0 and dy == 0.0:
        return None
    return heading_mod(math.atan2(dx, dy) * 180.0 / math.pi)


def subtract_headings(h1: float, h2: float) -> float:
    """NetLogo `subtract-headings`: the turn from h2 to h1, in (-180, 180]."""
    d = heading_mod(h1 - h2)
    return d - 360.0 if d > 180.0 else d


def angle_error(grid: Grid, x: float, y: float, heading: float, gx: float, gy: float) -> float:
    """e = subtract-headings(towards(goal), heading); 0 at the goal centre (SPEC 10)."""
    target = towards(grid, x, y, gx, gy)
    return 0.0 if target is None else subtract_headings(target, heading)


def fd(grid: Grid, x: float, y: float, heading: float, dist: float) -> tuple[float, float]:
    """NetLogo `fd` (SPEC 1 and 10).

    Torus: the whole move, both axes wrapped into [lo, hi). Box: unit steps while each lands
    inside [lo, hi); the first blocked unit step ends them; the remaining distance (the blocked
    step included) is then tried once as one jump, taken only if it lands inside.
    """
    sx = math.sin(math.radians(heading))
    sy = math.cos(math.radians(heading))
    if grid.blocks:
        return _fd_obstacles(grid, x, y, sx, sy, dist)
    if grid.torus:
        nx = (x + dist * sx - grid.lo) % grid.size + grid.lo
        ny = (y + dist * sy - grid.lo) % grid.size + grid.lo
        return (grid.lo if nx >= grid.hi else nx), (grid.lo if ny >= grid.hi else ny)
    taken = 0
    while dist - taken >= 1.0:
        if not grid.inside(x + sx, y + sy):
            break
        x, y = x + sx, y + sy
        taken += 1
    rest = dist - taken
    if rest > 0.0 and grid.inside(x + rest * sx, y + rest * sy):
        x, y = x + rest * sx, y + rest * sy
    return x, y


def _wrap(grid: Grid, v: float) -> float:
    out = (v - grid.lo) % grid.size + grid.lo
    return grid.lo if out >= grid.hi else out


def _fd_obstacles(grid: Grid, x: float, y: float, sx: float, sy: float, dist: float) -> tuple[float, float]:
    """Issue #11's `fd`: a unit step or the final jump is taken only onto a free end point."""

    def target(length: float) -> tuple[float, float] | None:
        nx, ny = x + length * sx, y + length * sy
        if grid.torus:
            nx, ny = _wrap(grid, nx), _wrap(grid, ny)
        elif not grid.inside(nx, ny):
            return None
        return None if grid.on_obstacle(nx, ny) else (nx, ny)

    units = 0
    while dist - units >= 1.0:
        step = target(1.0)
        if step is None:
            return x, y  # a blocked unit step ends the move: no jump is tried
        x, y = step
        units += 1
    rest = dist - units
    if rest > 0.0:
        jump = target(rest)
        if jump is not None:
            x, y = jump
    return x, y


@dataclass(frozen=True)
class Platform:
    """A robot's platform: the caps of a commanded move and its actuation noise."""

    slot: int
    max_step: float = 3.0
    max_turn_deg: float = 60.0
    step_noise: float = 0.0
    turn_noise_deg: float = 0.0


def noise(seed: int, slot: int, round_index: int, tick: int) -> tuple[float, float]:
    """(z1, z2) of one executed action on a noisy platform (the README's stream)."""
    z = numpy.random.default_rng([seed, slot, round_index, NOISE_TAG, tick]).standard_normal(2)
    return float(z[0]), float(z[1])


@dataclass(frozen=True)
class Move:
    """One executed action: the signed turn (+ = right/clockwise), the commanded forward distance
    and the resulting pose."""

    turn_deg: float
    forward: float
    x: float
    y: float
    heading: float


def execute(
    grid: Grid,
    x: float,
    y: float,
    heading: float,
    error: float,
    action: str,
    step: float,
    near_step: float,
    max_turn: float,
    platform: Platform | None = None,
    z: tuple[float, float] | None = None,
) -> Move:
    """SPEC 2 motion: TURN_* rotate toward the goal by min(omega, |e|), right when e > 0 (e = 180
    turns right), then FORWARD / TURN_AND_FORWARD go fd delta, the *_SMALL ones fd delta_near."""
    if action not in (*TURNING, *FULL_STEP, *SMALL_STEP):
        raise ValueError(f"unknown action {action!r}")
    turn = 0.0
    if action in TURNING and error != 0.0:
        turn = min(max_turn, abs(error)) * (1.0 if error > 0.0 else -1.0)
    forward = step if action in FULL_STEP else near_step if action in SMALL_STEP else 0.0
    done_turn, done_forward = turn, forward
    if platform is not None:
        if abs(turn) > platform.max_turn_deg:
            turn = platform.max_turn_deg if turn > 0.0 else -platform.max_turn_deg
        forward = min(forward, platform.max_step)
        done_turn, done_forward = turn, forward
        if z is not None:
            if turn != 0.0:
                done_turn = turn + platform.turn_noise_deg * z[0]
            if forward != 0.0:
                done_forward = max(0.0, forward * (1.0 + platform.step_noise * z[1]))
    new_heading = heading_mod(heading + done_turn)
    nx, ny = (x, y) if done_forward == 0.0 else fd(grid, x, y, new_heading, done_forward)
    return Move(turn, forward, nx, ny, new_heading)
