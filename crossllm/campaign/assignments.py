"""LLM-to-start assignments (`--assignments all|K`, issue #11 item 5): which model runs on which
start. A campaign with assignments runs every configuration once per permutation (label
`<config>-a<perm>`, e.g. `C4-a102`); reports.py adds the model x start table."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from shared.config import ExperimentConfig

#
# [decision] An assignment is a permutation a of the roster's slots: slot i keeps its robot id,
# start, heading and platform (the robot's body) and runs the model of slot a[i], together with
# that slot's own LLM endpoint if it has one (the endpoint serves the model). `all` lists the N!
# permutations in lexicographic order (identity first); a count K lists the identity and then the
# first K-1 distinct non-identity permutations drawn by
# default_rng([ASSIGNMENTS_STREAM, N]).permutation(N), so the sample of K is a prefix of the sample
# of K+1 and does not depend on the seeds or configurations of the campaign.

ASSIGNMENTS_STREAM = 1201


def parse_assignments(text: str) -> str | int:
    """`--assignments`: `all`, or a positive count K."""
    value = text.strip().lower()
    if value == "all":
        return "all"
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"--assignments {text!r}: expected 'all' or a positive count K (e.g. 5)")
    return int(value)


def assignment_text(perm: Sequence[int]) -> str:
    """`(1, 0, 2)` -> `102` (N <= 10), else dot-separated (`10.0.1...`)."""
    return "".join(map(str, perm)) if len(perm) <= 10 else ".".join(map(str, perm))


def assignment_list(n: int, how: str | int) -> list[tuple[int, ...]]:
    """The permutations a campaign runs for a roster of N: every one (`all`), or K of them."""
    if n < 1:
        raise ValueError(f"a roster of {n} robots has no assignments")
    identity = tuple(range(n))
    if how == "all":
        if n > 8:
            raise ValueError(f"--assignments all for N = {n} is {math.factorial(n):,} cells: give a count K")
        return list(itertools.permutations(identity))
    if isinstance(how, bool) or not isinstance(how, int) or how < 1:
        raise ValueError(f"assignments must be 'all' or a positive count, got {how!r}")
    total = math.factorial(n)
    if how > total:
        raise ValueError(f"{how} assignments asked for, but a roster of {n} has only {total}")
    rng = np.random.default_rng([ASSIGNMENTS_STREAM, n])
    out, seen = [identity], {identity}
    while len(out) < how:
        perm = tuple(int(i) for i in rng.permutation(n))
        if perm not in seen:
            seen.add(perm)
            out.append(perm)
    return out


def assign_models(cfg: ExperimentConfig, perm: Sequence[int]) -> ExperimentConfig:
    """`cfg` with slot i running the model (and per-slot endpoint) of slot perm[i]."""
    robots = cfg.robots
    if sorted(perm) != list(range(len(robots))):
        raise ValueError(f"assignment {list(perm)} is not a permutation of the {len(robots)} roster slots")
    roster = []
    for slot, j in zip(robots, perm, strict=True):
        endpoint = robots[j].llm
        moved = {"model": robots[j].model, "llm": endpoint.model_dump(mode="json") if endpoint else None}
        roster.append({**slot.model_dump(mode="json"), **moved})
    return ExperimentConfig.model_validate({**cfg.model_dump(mode="json"), "roster": roster})
