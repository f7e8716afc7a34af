"""The oracle: every row and metric of one run directory re-derived from its exports and its
resolved config.json, with the rules of SPEC sections 1-7 and 10 as tests/oracle re-implements them.

`check_run(path)` returns a `Verdict`: the problems found (each names the file, the robot-round or
row, the column, what was exported and what the rules give) and how many of each thing were
checked, so a test can assert both "no problem" and "something was checked".

Inputs are the exported values; derived continuous values (poses, distances, errors, rewards,
epsilon, metrics) are compared within a tolerance (1e-9), discrete ones (actions, flags, ticks,
arms, counts) exactly. Each row's rules are applied to that row's exported inputs, so a tolerance
never accumulates along a trajectory, and the rows are chained exactly (x of a row == x_next of
the row before).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tests.oracle import metrics, netlogo, rules
from tests.oracle.exports import OracleInputError, RunFiles, read_run

TOL = 1e-9
BUDGET_ERROR = "token budget exhausted"
CAP_ERROR = "tick call cap reached"
SOURCE_OF_FALLBACK = {"none": "llm", "default": "fallback_default", "previous": "fallback_previous"}
LEARNERS = ("dqn", "double_dqn")


@dataclass
class Verdict:
    """What the oracle found in one run directory."""

    path: Path
    problems: list[str] = field(default_factory=list)
    checked: Counter[str] = field(default_factory=Counter)
    summary: dict[str, Any] = field(default_factory=dict)
    """The oracle's own SPEC 7 metrics of the run."""

    def text(self, limit: int = 25) -> str:
        head = [f"{self.path}: {len(self.problems)} problem(s); checked {dict(self.checked)}"]
        more = [f"... and {len(self.problems) - limit} more"] if len(self.problems) > limit else []
        return "\n".join(head + [f"  - {p}" for p in self.problems[:limit]] + more)


def near(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=TOL, abs_tol=TOL)


def near_angle(a: float, b: float) -> bool:
    """Angles equal up to TOL on the circle (359.9999999999 and 0.0 are one heading)."""
    return abs((a - b + 180.0) % 360.0 - 180.0) <= TOL * max(1.0, abs(a), abs(b))


def _f(cell: str) -> float:
    return float(cell)


def _flag(cell: str, where: str) -> bool:
    if cell not in ("0", "1"):
        raise OracleInputError(f"{where}: {cell!r} is not a 0/1 flag")
    return cell == "1"


@dataclass(frozen=True)
class Slot:
    robot_id: str
    model: str
    x: float
    y: float
    heading: float | None


class RunOracle:
    """The checks of one run; `run()` fills a Verdict."""

    def __init__(self, files: RunFiles) -> None:
        self.files = files
        cfg = files.config
        self.v = Verdict(files.path)
        try:
            self.name = str(cfg["config"])
            self.seed = int(cfg["seed"])
            self.run_id = str(cfg.get("run_id", ""))
            self.rounds = int(cfg["rounds"])
            self.max_ticks = int(cfg["max_ticks"])
            self.goal = (int(cfg["goal"][0]), int(cfg["goal"][1]))
            world = cfg["world"]
            blocks = tuple(
                (int(o["x0"]), int(o["y0"]), int(o["x1"]), int(o["y1"])) for o in world.get("obstacles") or ()
            )  # issue #11: obstacles (absent or empty in the paper's world)
            self.grid = netlogo.Grid(
                int(world["min"]), int(world["max"]), world["topology"] == "torus", blocks
            )
            self.platforms = {
                str(s["robot_id"]): netlogo.Platform(i, **{k: float(v) for k, v in s["platform"].items()})
                for i, s in enumerate(cfg["roster"])
                if s.get("platform")
            }  # issue #11: robots with their own platform
            self.slots = [
                Slot(str(s["robot_id"]), str(s["model"]), float(s["start"][0]), float(s["start"][1]),
                     None if s.get("heading") is None else float(s["heading"]))
                for s in cfg["roster"]
            ]  # fmt: skip
            self.ucb = bool(cfg["ucb"])
            self.ucb_c = float(cfg["ucb_c"])
            self.controller = str(cfg["controller"])
            self.reward_kind = str(cfg["reward"])
            self.decay = float(cfg["epsilon_decay"])
            llm = cfg["llm"]
            self.backend = str(llm["backend"])
            self.budget = None if llm.get("token_budget") is None else int(llm["token_budget"])
            self.tick_cap = int(llm.get("tick_call_cap", 0))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise OracleInputError(
                f"{files.path / 'config.json'}: not a resolved configuration ({exc!r})"
            ) from exc
        self.ids = [s.robot_id for s in self.slots]
        self.records: dict[tuple[str, int], dict[str, str]] = {}
        self.policies: dict[tuple[str, int], rules.Policy] = {}
        self.ticks: dict[tuple[str, int], list[dict[str, str]]] = defaultdict(list)

    def bad(self, text: str) -> None:
        self.v.problems.append(text)

    # ------------------------------------------------------------------ records.csv

    def index_records(self) -> None:
        for i, row in enumerate(self.files.records, start=2):
            key = (row["robot_id"], int(row["round"]))
            if key in self.records:
                self.bad(f"records.csv line {i}: robot-round {key} appears twice")
            self.records[key] = row
            self.policies[key] = rules.Policy.from_cells(row, f"records.csv line {i}")
        expected = {(rid, k) for rid in self.ids for k in range(1, self.rounds + 1)}
        if set(self.records) != expected:
            missing = sorted(expected - set(self.records))[:5]
            extra = sorted(set(self.records) - expected)[:5]
            self.bad(f"records.csv: robot-rounds differ from N x K (missing {missing}, unexpected {extra})")
        for i, row in enumerate(self.files.ticks, start=2):
            self.ticks[(row["robot_id"], int(row["round"]))].append({**row, "_line": str(i)})
        stray = sorted(set(self.ticks) - expected)[:5]
        if stray:
            self.bad(f"ticks.csv: rows for robot-rounds outside N x K: {stray}")

    def check_record_identity(self) -> None:
        by_id = {s.robot_id: s for s in self.slots}
        for (rid, k), row in sorted(self.records.items()):
            slot = by_id.get(rid)
            where = f"records.csv {rid} round {k}"
            if slot is None:
                self.bad(f"{where}: robot not in the roster")
                continue
            want = {"config": self.name, "seed": str(self.seed), "model": slot.model}
            if self.run_id:
                want["run_id"] = self.run_id
            for col, value in want.items():
                if row[col] != value:
                    self.bad(f"{where}: {col} = {row[col]!r}, expected {value!r}")
            d0 = netlogo.distance(self.grid, slot.x, slot.y, *self.goal)
            if not near(_f(row["start_distance"]), d0):
                self.bad(f"{where}: start_distance = {row['start_distance']}, oracle {d0!r}")
            platform = self.platforms.get(rid)
            bound = rules.lower_bound(d0) if platform is None else max(1, math.ceil(d0 / platform.max_step))
            if row["lower_bound"] != str(bound):
                self.bad(f"{where}: lower_bound = {row['lower_bound']}, oracle L = {bound}")
            self.v.checked["records"] += 1

    def check_policies(self) -> None:
        """SPEC 2 and 10: what each policy_source allows the exported policy to be."""
        for (rid, k), row in sorted(self.records.items()):
            where = f"records.csv {rid} round {k}"
            policy, source = self.policies[(rid, k)], row["policy_source"]
            if self.backend == "none" and source != "default":
                self.bad(f"{where}: policy_source {source!r} without an LLM (expected 'default')")
            platform = self.platforms.get(rid)
            if platform is not None:  # issue #11: every policy lies within the robot's platform
                for name, cap in (("step_size", platform.max_step), ("near_step_size", platform.max_step),
                                  ("max_turn_deg", platform.max_turn_deg)):  # fmt: skip
                    if getattr(policy, name) > cap:
                        self.bad(f"{where}: {name} = {getattr(policy, name)} beyond its platform's {cap}")
            default = rules.DEFAULT if platform is None else dataclasses.replace(
                rules.DEFAULT, step_size=min(rules.DEFAULT.step_size, platform.max_step),
                near_step_size=min(rules.DEFAULT.near_step_size, platform.max_step),
                max_turn_deg=min(rules.DEFAULT.max_turn_deg, platform.max_turn_deg))  # fmt: skip
            if source in ("default", "fallback_default") and policy != default:
                self.bad(f"{where}: policy_source {source} but the policy is not DEFAULT_POLICY")
            elif source == "fallback_previous":
                before = self.policies.get((rid, k - 1))
                if before is None or policy != before:
                    self.bad(f"{where}: fallback_previous but the policy differs from round {k - 1}'s")
            elif source == "llm":
                self.bad_all(where, policy.problems())
            elif source not in ("default", "fallback_default"):
                self.bad(f"{where}: policy_source {source!r} is not one of SPEC 10's")
            self.v.checked["policies"] += 1

    def bad_all(self, where: str, problems: Sequence[str]) -> None:
        for p in problems:
            self.bad(f"{where}: {p}")

    # ------------------------------------------------------------------ ticks.csv

    def start_heading(self, slot: Slot) -> float:
        if slot.heading is not None:
            return netlogo.heading_mod(slot.heading)
        return netlogo.towards(self.grid, slot.x, slot.y, *self.goal) or 0.0

    def check_round(self, slot: Slot, k: int, eps: rules.Epsilon | None) -> None:
        """Motion, tick accounting, rewards and epsilon of one robot-round, row by row."""
        rows = self.ticks.get((slot.robot_id, k), [])
        rec = self.records.get((slot.robot_id, k))
        policy = self.policies.get((slot.robot_id, k))
        if rec is None or policy is None:
            return
        tag = f"{slot.robot_id} round {k}"
        x0, y0, h0 = slot.x, slot.y, self.start_heading(slot)
        before: tuple[str, str, str] | None = None  # the previous row's next pose, as exported
        rewards: list[float] = []
        updated = False
        for i, row in enumerate(rows):
            where = f"ticks.csv line {row['_line']} ({tag} tick {row['tick']})"
            if row["run_id"] != self.run_id and self.run_id:
                self.bad(f"{where}: run_id {row['run_id']!r}")
            if int(row["tick"]) != i:
                self.bad(f"{where}: tick {row['tick']} but it is action {i} of the round (one per tick)")
            rx, ry, rh = _f(row["x"]), _f(row["y"]), _f(row["heading"])
            if before is None:  # every round starts at the slot's start pose (paper V-D)
                if not (near(rx, x0) and near(ry, y0) and near_angle(rh, h0)):
                    self.bad(f"{where}: starts at ({rx}, {ry}, {rh}), the start pose is ({x0}, {y0}, {h0})")
            elif (row["x"], row["y"], row["heading"]) != before:
                self.bad(f"{where}: pose ({rx}, {ry}, {rh}) is not the row before's next {before}")
            self.check_step(row, where, policy)
            goal_next, timeout_next = _flag(row["on_goal_next"], where), _flag(row["timeout_next"], where)
            if i < len(rows) - 1 and (goal_next or timeout_next):
                self.bad(
                    f"{where}: terminal (goal {goal_next}, timeout {timeout_next}) but the round goes on"
                )
            reward = self.check_reward(row, where, policy, goal_next, timeout_next)
            if reward is not None:
                rewards.append(reward)
            if eps is not None:
                if row["epsilon"] == "" or not near(_f(row["epsilon"]), eps.value):
                    self.bad(
                        f"{where}: epsilon = {row['epsilon']!r}, oracle {eps.value!r} (before its update)"
                    )
                updated = eps.after_transition() or updated
            elif row["epsilon"] != "":
                self.bad(f"{where}: epsilon {row['epsilon']!r} without a learner")
            before = (row["x_next"], row["y_next"], row["heading_next"])
            self.v.checked["tick rows"] += 1
        self.check_outcome(slot, k, rows, rec)
        self.check_round_stats(tag, rec, rewards, eps, updated)

    def check_step(self, row: Mapping[str, str], where: str, policy: rules.Policy) -> None:
        """One executed action: d and e of the pose, the regional action, the motion, the next pose."""
        g = self.grid
        rx, ry, rh = _f(row["x"]), _f(row["y"]), _f(row["heading"])
        d, e = _f(row["distance"]), _f(row["angle_error"])
        d_o, e_o = netlogo.distance(g, rx, ry, *self.goal), netlogo.angle_error(g, rx, ry, rh, *self.goal)
        if not near(d, d_o):
            self.bad(f"{where}: distance = {d!r}, oracle {d_o!r}")
        if not near_angle(e, e_o):
            self.bad(f"{where}: angle_error = {e!r}, oracle {e_o!r}")
        action = row["action"]
        if action not in rules.ACTIONS:
            self.bad(f"{where}: action {action!r} is not in A")
            return
        rule = rules.regional_action(policy, d, e)
        if row["llm_action"] != rule:
            self.bad(f"{where}: llm_action = {row['llm_action']}, the regional rule gives {rule}")
        if self.controller == "rule" and action != rule:
            self.bad(f"{where}: the rule controller executed {action}, the regional rule gives {rule}")
        platform = self.platforms.get(row["robot_id"])
        z = None  # issue #11: a noisy platform's draws for this row
        if platform is not None and (platform.step_noise > 0.0 or platform.turn_noise_deg > 0.0):
            z = netlogo.noise(self.seed, platform.slot, int(row["round"]), int(row["tick"]))
        move = netlogo.execute(
            g, rx, ry, rh, e, action, policy.step_size, policy.near_step_size, policy.max_turn_deg,
            platform, z,
        )  # fmt: skip
        if not near(_f(row["turn_deg"]), move.turn_deg):
            self.bad(f"{where}: turn_deg = {row['turn_deg']}, oracle {move.turn_deg!r} ({action}, e = {e})")
        if _f(row["forward"]) != move.forward:
            self.bad(f"{where}: forward = {row['forward']}, oracle {move.forward!r} ({action})")
        nx, ny, nh = _f(row["x_next"]), _f(row["y_next"]), _f(row["heading_next"])
        if not (near(nx, move.x) and near(ny, move.y) and near_angle(nh, move.heading)):
            self.bad(
                f"{where}: next pose ({nx}, {ny}, {nh}), oracle ({move.x!r}, {move.y!r}, {move.heading!r})"
            )
        if not g.inside(nx, ny):
            self.bad(f"{where}: next pose ({nx}, {ny}) lies outside the world")
        d1 = netlogo.distance(g, nx, ny, *self.goal)
        e1 = netlogo.angle_error(g, nx, ny, nh, *self.goal)
        if not near(_f(row["distance_next"]), d1):
            self.bad(f"{where}: distance_next = {row['distance_next']}, oracle {d1!r}")
        if not near_angle(_f(row["angle_error_next"]), e1):
            self.bad(f"{where}: angle_error_next = {row['angle_error_next']}, oracle {e1!r}")
        on_goal = (netlogo.patch(nx), netlogo.patch(ny)) == self.goal
        if row["on_goal_next"] != ("1" if on_goal else "0"):
            self.bad(f"{where}: on_goal_next = {row['on_goal_next']}, patch of ({nx}, {ny}) is "
                     f"({netlogo.patch(nx)}, {netlogo.patch(ny)}), goal {self.goal}")  # fmt: skip
        timeout = int(row["tick"]) + 1 >= self.max_ticks
        if row["timeout_next"] != ("1" if timeout else "0"):
            self.bad(
                f"{where}: timeout_next = {row['timeout_next']}, "
                f"phi = 1[t + 1 >= {self.max_ticks}] = {timeout}"
            )

    def check_reward(
        self, row: Mapping[str, str], where: str, policy: rules.Policy, goal: bool, timeout: bool
    ) -> float | None:
        if self.controller not in LEARNERS:
            if row["reward"] != "":
                self.bad(f"{where}: reward {row['reward']!r} without a learner (SPEC 10)")
            return None
        d0, e0 = _f(row["distance"]), _f(row["angle_error"])
        d1, e1 = _f(row["distance_next"]), _f(row["angle_error_next"])
        if self.reward_kind == "c4":
            r = rules.c4_reward(policy, row["action"], d0, e0, d1, e1, goal, timeout)
        else:
            r = rules.progress_reward(d0, d1, goal, timeout)
        if row["reward"] == "" or not math.isclose(_f(row["reward"]), r, rel_tol=0.0, abs_tol=1e-12):
            self.bad(f"{where}: reward = {row['reward']!r}, oracle ({self.reward_kind}) {r!r}")
        self.v.checked["rewards"] += 1
        return r

    def check_outcome(
        self, slot: Slot, k: int, rows: Sequence[Mapping[str, str]], rec: Mapping[str, str]
    ) -> None:
        """SPEC 1: arrival after an action -> ticks + 1; timeout -> y = 0, T = T_max."""
        where = f"records.csv {slot.robot_id} round {k}"
        if not rows:
            on_goal = (netlogo.patch(slot.x), netlogo.patch(slot.y)) == self.goal
            want = ("1", "0") if on_goal else None
            if want is None or (rec["success"], rec["finish_tick"]) != want:
                self.bad(f"{where}: no tick rows, yet the robot does not start on the goal patch")
            return
        last = rows[-1]
        if len(rows) > self.max_ticks:
            self.bad(f"{where}: {len(rows)} actions in a round of at most T_max = {self.max_ticks}")
        if last["on_goal_next"] == "1":
            want = ("1", str(int(last["tick"]) + 1))
        elif last["timeout_next"] == "1":
            want = ("0", str(self.max_ticks))
        else:
            self.bad(f"{where}: the last action (tick {last['tick']}) is neither an arrival nor a timeout")
            return
        if (rec["success"], rec["finish_tick"]) != want:
            self.bad(
                f"{where}: success, finish_tick = {rec['success']}, {rec['finish_tick']}; "
                f"ticks.csv gives {want}"
            )
        self.v.checked["robot-rounds"] += 1

    def check_round_stats(
        self,
        tag: str,
        rec: Mapping[str, str],
        rewards: Sequence[float],
        eps: rules.Epsilon | None,
        updated: bool,
    ) -> None:
        where = f"records.csv {tag}"
        if eps is None:
            for col in ("episode_reward", "epsilon_end", "mean_loss"):
                if rec[col] != "":
                    self.bad(f"{where}: {col} = {rec[col]!r} without a learner (SPEC 10)")
            return
        total = math.fsum(rewards)
        if rec["episode_reward"] == "" or not math.isclose(_f(rec["episode_reward"]), total, abs_tol=1e-9):
            self.bad(f"{where}: episode_reward = {rec['episode_reward']!r}, oracle sum {total!r}")
        if rec["epsilon_end"] == "" or not near(_f(rec["epsilon_end"]), eps.value):
            self.bad(f"{where}: epsilon_end = {rec['epsilon_end']!r}, oracle {eps.value!r}")
        if (rec["mean_loss"] != "") != updated:
            self.bad(
                f"{where}: mean_loss = {rec['mean_loss']!r} but the round had "
                f"{'an' if updated else 'no'} update"
            )

    def check_ticks(self) -> None:
        for slot in self.slots:
            eps = rules.Epsilon(self.decay) if self.controller in LEARNERS else None
            for k in range(1, self.rounds + 1):
                self.check_round(slot, k, eps)

    # ------------------------------------------------------------------ UCB

    def check_ucb(self) -> None:
        """SPEC 4 and 10: credits, and every next_arm given the credits so far."""
        for rid in self.ids:
            bandit = rules.Bandit(self.ucb_c)
            previous_next = ""
            for k in range(1, self.rounds + 1):
                rec = self.records.get((rid, k))
                if rec is None:
                    break
                where = f"records.csv {rid} round {k}"
                if not self.ucb:
                    if (rec["ucb_arm"], rec["ucb_credit"], rec["next_arm"]) != ("", "", ""):
                        self.bad(f"{where}: UCB is off but ucb_arm/ucb_credit/next_arm are set")
                    continue
                arm = rec["ucb_arm"]
                if arm != previous_next:
                    self.bad(f"{where}: ucb_arm = {arm!r}, but round {k - 1} advised {previous_next!r}")
                if arm:
                    if arm not in rules.ARMS:
                        self.bad(f"{where}: ucb_arm {arm!r} is no arm")
                    else:
                        credit = rules.ucb_credit(rec["success"] == "1", int(rec["finish_tick"]),
                                                  int(rec["lower_bound"]))  # fmt: skip
                        if rec["ucb_credit"] == "" or _f(rec["ucb_credit"]) != credit:
                            self.bad(f"{where}: ucb_credit = {rec['ucb_credit']!r}, oracle {credit!r}")
                        bandit.credit(arm, credit)
                elif rec["ucb_credit"] != "":
                    self.bad(f"{where}: ucb_credit {rec['ucb_credit']!r} with no arm (the initial policy)")
                chosen = bandit.choose()
                if rec["next_arm"] != chosen:
                    scores = {a: round(s, 6) for a, s in bandit.scores().items()}
                    self.bad(f"{where}: next_arm = {rec['next_arm']!r}, oracle {chosen} (scores {scores})")
                previous_next = rec["next_arm"]
                self.v.checked["ucb choices"] += 1

    # ------------------------------------------------------------------ llm_calls.jsonl

    def check_llm_calls(self) -> None:
        calls = self.files.llm_calls
        boundary = [c for c in calls if c["stage"] in ("init", "refine")]
        ticks = [c for c in calls if c["stage"] == "tick"]
        other = [c for c in calls if c["stage"] not in ("init", "refine", "tick")]
        if other:
            self.bad(f"llm_calls.jsonl: stages {sorted({str(c['stage']) for c in other})} are not SPEC 9's")
        if self.backend == "none":
            if calls:
                self.bad(f"llm_calls.jsonl: {len(calls)} call(s) without an LLM (backend none)")
            return
        by_robot: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for c in boundary:
            by_robot[str(c["robot_id"])].append(c)
        models = {s.robot_id: s.model for s in self.slots}
        if set(by_robot) - set(self.ids):
            self.bad(
                f"llm_calls.jsonl: calls of robots {sorted(set(by_robot) - set(self.ids))} not in the roster"
            )
        for rid in self.ids:
            mine = by_robot.get(rid, [])
            schedule = [(c["stage"], c["round"]) for c in mine]
            want = [("init", 1)] + [("refine", k) for k in range(2, self.rounds + 1)]
            if schedule != want:
                self.bad(
                    f"llm_calls.jsonl {rid}: boundary calls {schedule}, "
                    f"SPEC 3 wants exactly K = {self.rounds}: {want}"
                )
            for c in mine:
                self.check_boundary_call(rid, models[rid], c)
        self.check_budget(boundary)
        self.check_tick_calls(ticks)

    def check_boundary_call(self, rid: str, model: str, c: Mapping[str, Any]) -> None:
        k = int(c["round"])
        where = f"llm_calls.jsonl {rid} {c['stage']} round {k}"
        if c["model"] != model:
            self.bad(f"{where}: model {c['model']!r}, the roster says {model!r}")
        prev = self.records.get((rid, k - 1))
        mode = "" if c["stage"] == "init" or not self.ucb or prev is None else prev["next_arm"]
        if c["mode"] != mode:
            self.bad(
                f"{where}: mode {c['mode']!r}, expected {mode!r} (SPEC 10: empty at init and without UCB)"
            )
        rec = self.records.get((rid, k))
        if self.ucb and rec is not None and c["stage"] == "refine" and rec["ucb_arm"] != c["mode"]:
            self.bad(f"{where}: the call's mode {c['mode']!r} is not round {k}'s ucb_arm {rec['ucb_arm']!r}")
        fallback = c["fallback"]
        allowed = ("none", "default") if c["stage"] == "init" else ("none", "previous")
        if fallback not in allowed:
            self.bad(f"{where}: fallback {fallback!r} at stage {c['stage']}")
        if c["parsed"] is not (fallback == "none"):
            self.bad(f"{where}: parsed {c['parsed']!r} with fallback {fallback!r}")
        if rec is not None and SOURCE_OF_FALLBACK.get(fallback) != rec["policy_source"]:
            self.bad(
                f"{where}: fallback {fallback!r} but round {k}'s policy_source is {rec['policy_source']!r}"
            )
        self.v.checked["llm calls"] += 1

    def check_budget(self, boundary: Sequence[Mapping[str, Any]]) -> None:
        """llm.token_budget: a boundary calls only while the calls before it spent less."""
        spent = 0
        for k in range(1, self.rounds + 1):
            mine = [c for c in boundary if int(c["round"]) == k]
            refused = self.budget is not None and spent >= self.budget
            for c in mine:
                got = str(c["error"] or "").startswith(BUDGET_ERROR)
                if got != refused:
                    self.bad(
                        f"llm_calls.jsonl {c['robot_id']} round {k}: budget refusal {got}, oracle {refused} "
                        f"({spent} of {self.budget} tokens spent before this boundary)"
                    )
                if refused and (c["parsed"] or c["fallback"] == "none"):
                    self.bad(f"llm_calls.jsonl {c['robot_id']} round {k}: refused yet parsed")
            spent += sum(int(c["prompt_tokens"] or 0) + int(c["completion_tokens"] or 0) for c in mine)
            if self.budget is not None:
                self.v.checked["budget boundaries"] += 1

    def check_tick_calls(self, calls: Sequence[Mapping[str, Any]]) -> None:
        """The per-tick LLM baseline: one call row per executed action, capped per robot."""
        if self.controller != "llm_tick":
            if calls:
                self.bad(f"llm_calls.jsonl: {len(calls)} tick-level call(s) but controller {self.controller}")
            return
        rows_of: dict[str, list[dict[str, str]]] = defaultdict(list)
        for key in sorted(self.ticks, key=lambda key: key[1]):
            rows_of[key[0]].extend(self.ticks[key])
        calls_of: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
        for c in calls:
            calls_of[str(c["robot_id"])].append(c)
        for rid in self.ids:
            rows, mine = rows_of.get(rid, []), calls_of.get(rid, [])
            if [(int(r["round"]), int(r["tick"])) for r in rows] != [
                (int(c["round"]), int(c["tick"])) for c in mine
            ]:
                self.bad(
                    f"llm_calls.jsonl {rid}: {len(mine)} tick calls for {len(rows)} actions, or out of step"
                )
                continue
            for j, (row, c) in enumerate(zip(rows, mine, strict=True)):
                where = f"llm_calls.jsonl {rid} round {c['round']} tick {c['tick']}"
                capped = j >= self.tick_cap
                if (c["error"] == CAP_ERROR) != capped:
                    self.bad(
                        f"{where}: call {j + 1} of a cap of {self.tick_cap}, capped {c['error'] == CAP_ERROR}"
                    )
                if c["fallback"] == "rule" and row["action"] != row["llm_action"]:
                    self.bad(f"{where}: fell back to the rule but executed {row['action']}")
                if c["parsed"] is not (c["fallback"] == "none"):
                    self.bad(f"{where}: parsed {c['parsed']!r} with fallback {c['fallback']!r}")
                self.v.checked["tick calls"] += 1

    # ------------------------------------------------------------------ summary.json

    def check_summary(self) -> None:
        recs = [
            metrics.Record(rid, k, row["success"] == "1", int(row["finish_tick"]), int(row["lower_bound"]))
            for (rid, k), row in self.records.items()
        ]
        ours = metrics.summary(recs, self.rounds, self.max_ticks, self.ids)
        self.v.summary = ours
        doc = self.files.summary
        block = (
            doc.get("configurations", {}).get(self.name)
            if isinstance(doc.get("configurations"), dict)
            else None
        )
        if not isinstance(block, dict):
            self.bad(f"summary.json: no configurations[{self.name!r}] block")
            return
        if set(doc["configurations"]) != {self.name}:
            self.bad(f"summary.json: configurations {sorted(doc['configurations'])} in a run of {self.name}")
        if doc.get("seed") != self.seed or (self.run_id and doc.get("run_id") != self.run_id):
            self.bad(f"summary.json: run_id/seed {doc.get('run_id')!r}/{doc.get('seed')!r}")
        self.v.problems += metrics.summary_problems(ours, block, "summary.json")
        self.v.checked["metrics"] += len(ours)

    def check_board_views(self) -> None:
        """Issue #11: board_views.jsonl re-derived from records.csv and the delivery settings (own
        re-implementation of the rules in the README: loss / delay / tick noise streams, the own
        entry exact, the best shared recomputed from the received best records)."""
        cfg = self.files.config
        delivery = cfg.get("board_delivery") or {}
        loss, delay = float(delivery.get("loss", 0.0)), int(delivery.get("delay_rounds", 0))
        sd = float(delivery.get("tick_noise", 0.0))
        path = self.files.path / "board_views.jsonl"
        wanted = bool(cfg.get("board")) and (loss, delay, sd) != (0.0, 0, 0.0) and self.rounds > 1
        if not wanted:
            if path.exists():
                self.bad("board_views.jsonl: written for a perfect board (or none)")
            return
        try:
            got = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
        except (OSError, ValueError) as exc:
            self.bad(f"board_views.jsonl: cannot read ({exc})")
            return
        want = [
            board_view(self.records, self.ids, i, k, loss, delay, sd, self.seed, self.max_ticks, self.run_id)
            for k in range(1, self.rounds) for i in range(len(self.ids))
        ]  # fmt: skip
        if len(got) != len(want):
            self.bad(f"board_views.jsonl: {len(got)} lines, the rules give {len(want)}")
        for n, (g, w) in enumerate(zip(got, want, strict=False), start=1):
            if g != w:
                self.bad(f"board_views.jsonl line {n}: {g}, the rules give {w}")
        self.v.checked["board views"] += len(want)

    # ------------------------------------------------------------------ evals.csv (issue #11 item 1)

    EVAL_COLUMNS = ("run_id", "config", "seed", "robot_id", "after_round", "episode", "success",
                    "finish_tick", "start_distance", "lower_bound")  # fmt: skip

    def open_world(self) -> bool:
        """No obstacle and no actuation noise: an evaluation episode is then deterministic."""
        cfg = self.files.config
        noisy = any(
            float((s.get("platform") or {}).get(k) or 0.0) != 0.0
            for s in cfg["roster"] for k in ("step_noise", "turn_noise_deg")
        )  # fmt: skip
        return not cfg["world"].get("obstacles") and not noisy

    def rule_episode(self, slot: Slot, policy: rules.Policy) -> tuple[bool, int]:
        """SPEC 1-2 re-derived: the rule controller's greedy episode from the start (its outcome)."""
        g, (gx, gy) = self.grid, self.goal
        x, y, h = slot.x, slot.y, self.start_heading(slot)
        for tick in range(self.max_ticks):
            if netlogo.patch(x) == gx and netlogo.patch(y) == gy:
                return True, tick
            d, e = netlogo.distance(g, x, y, gx, gy), netlogo.angle_error(g, x, y, h, gx, gy)
            action = rules.regional_action(policy, d, e)
            move = netlogo.execute(g, x, y, h, e, action, policy.step_size, policy.near_step_size,
                                   policy.max_turn_deg)  # fmt: skip
            x, y, h = move.x, move.y, move.heading
            if netlogo.patch(x) == gx and netlogo.patch(y) == gy:
                return True, tick + 1
        return False, self.max_ticks

    def check_evals(self) -> None:
        """The row set, identity, start distance, L and outcome range of every evaluation episode;
        in an open world every episode of one evaluation is the same (greedy, nothing random), and
        the rule controller's episodes are re-derived from the round's policy in records.csv."""
        cfg, path = self.files.config, self.files.path / "evals.csv"
        every, episodes = int(cfg.get("eval_every", 0)), int(cfg.get("eval_episodes", 1))
        if every == 0:
            if path.exists():
                self.bad("evals.csv exists although eval_every = 0")
            return
        if not path.is_file():
            self.bad(f"evals.csv is missing (eval_every = {every})")
            return
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            if tuple(reader.fieldnames or ()) != self.EVAL_COLUMNS:
                self.bad(f"evals.csv: columns {reader.fieldnames}, SPEC/issue #11 gives {self.EVAL_COLUMNS}")
                return
            rows = list(reader)
        want = [(s.robot_id, k, e) for k in range(every, self.rounds + 1, every)
                for e in range(1, episodes + 1) for s in self.slots]  # fmt: skip
        got = [(r["robot_id"], int(r["after_round"]), int(r["episode"])) for r in rows]
        if got != want:
            expected = f"k = {every}, {2 * every}, ... <= {self.rounds} x episodes 1..{episodes} x the roster"
            self.bad(f"evals.csv: rows {got[:6]}... are not {expected} ({len(want)} rows, in that order)")
            return
        by_id = {s.robot_id: s for s in self.slots}
        deterministic = self.open_world()
        first: dict[tuple[str, int], tuple[str, str]] = {}
        for i, row in enumerate(rows, start=2):
            rid, k = row["robot_id"], int(row["after_round"])
            slot, where = by_id[rid], f"evals.csv line {i} ({rid} after round {k} episode {row['episode']})"
            for col, value in {"config": self.name, "seed": str(self.seed), "run_id": self.run_id}.items():
                if value and row[col] != value:
                    self.bad(f"{where}: {col} = {row[col]!r}, expected {value!r}")
            d0 = netlogo.distance(self.grid, slot.x, slot.y, *self.goal)
            if not near(_f(row["start_distance"]), d0):
                self.bad(f"{where}: start_distance = {row['start_distance']}, oracle {d0!r}")
            platform = self.platforms.get(rid)  # L on the robot's platform, as in records.csv
            bound = rules.lower_bound(d0) if platform is None else max(1, math.ceil(d0 / platform.max_step))
            if row["lower_bound"] != str(bound):
                self.bad(f"{where}: lower_bound = {row['lower_bound']}, oracle L = {bound}")
            success, tick = _flag(row["success"], where), int(row["finish_tick"])
            if not (0 <= tick <= self.max_ticks) or (not success and tick != self.max_ticks):
                self.bad(f"{where}: finish_tick {tick} with success {int(success)} (T_max {self.max_ticks})")
            outcome = (row["success"], row["finish_tick"])
            if deterministic and first.setdefault((rid, k), outcome) != outcome:
                self.bad(f"{where}: {outcome}, but episode 1 of this evaluation gave {first[(rid, k)]}")
            if deterministic and self.controller == "rule" and (rid, k) in self.policies:
                derived = self.rule_episode(slot, self.policies[(rid, k)])
                if (success, tick) != derived:
                    self.bad(f"{where}: ({int(success)}, {tick}), the rule re-derived gives {derived}")
                self.v.checked["eval episodes re-derived"] += 1
            self.v.checked["eval episodes"] += 1

    def run(self) -> Verdict:
        self.index_records()
        self.check_record_identity()
        self.check_policies()
        self.check_ticks()
        self.check_ucb()
        self.check_llm_calls()
        self.check_summary()
        self.check_board_views()
        self.check_evals()
        return self.v


def board_view(
    records: Mapping[tuple[str, int], Mapping[str, str]], ids: Sequence[str], reader: int, k: int,
    loss: float, delay: int, sd: float, seed: int, max_ticks: int, run_id: str,
) -> dict[str, Any]:  # fmt: skip
    """What robot `reader` receives after round k: B^(k-delay) with each other robot's entry lost
    when default_rng([seed, reader, k, 2101]).random(N)[j] < loss, and each received other robot's
    successful tick (z[j, 0]) and best tick (z[j, 1], or the entry's when the best is of that
    round) moved by sd * z, z = default_rng([seed, reader, k, 2102]).standard_normal((N, 2)),
    rounded half to even and clamped to [1, T_max]."""
    source = k - delay
    view: dict[str, Any] = {"run_id": run_id, "robot_id": ids[reader], "after_round": k,
                            "source_round": source if source >= 1 else None, "received": [], "lost": [],
                            "finish_ticks": {}, "best_ticks": {}, "best_shared": None}  # fmt: skip
    if source < 1:
        return view
    n = len(ids)
    u = np.random.default_rng([seed, reader, k, 2101]).random(n)
    z = np.random.default_rng([seed, reader, k, 2102]).standard_normal((n, 2))

    def moved(tick: int, noise: float) -> int:
        return min(max(round(tick + sd * noise), 1), max_ticks)

    best_shared: tuple[int, int, str, int] | None = None  # (tick, slot, robot, round)
    for j, rid in enumerate(ids):
        if j != reader and u[j] < loss:
            view["lost"].append(rid)
            continue
        view["received"].append(rid)
        row = records[(rid, source)]
        success, tick = row["success"] == "1", int(row["finish_tick"])
        shown = tick if j == reader or not success else moved(tick, float(z[j, 0]))
        if success:
            view["finish_ticks"][rid] = [tick, shown]
        best: tuple[int, int] | None = None  # (tick, round): strictly lower ticks replace it
        for r in range(1, source + 1):
            rr = records[(rid, r)]
            if rr["success"] == "1" and (best is None or int(rr["finish_tick"]) < best[0]):
                best = (int(rr["finish_tick"]), r)
        if best is None:
            continue
        if j == reader:
            best_shown = best[0]
        elif best[1] == source and success:
            best_shown = shown
        else:
            best_shown = moved(best[0], float(z[j, 1]))
        view["best_ticks"][rid] = [best[0], best_shown]
        if best_shared is None or best_shown < best_shared[0]:
            best_shared = (best_shown, j, rid, best[1])
    if best_shared is not None:
        tick, _, rid, rnd = best_shared
        view["best_shared"] = {"robot_id": rid, "round": rnd, "finish_tick": tick}
    return view


def check_run(path: Path) -> Verdict:
    """Every check of SPEC 1-7 and 10 on the exports of the run directory `path`."""
    return RunOracle(read_run(path)).run()


def report_problems(markdown: str, summaries: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The report's Tables II-IV (report.md) against the oracle's metrics of each configuration."""
    tables: list[list[list[str]]] = []
    current: list[list[str]] = []
    for line in [*markdown.splitlines(), ""]:
        if line.startswith("|"):
            current.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif current:
            tables.append(current)
            current = []
    problems: list[str] = []
    metric_rows: dict[str, list[str]] = {}
    header: list[str] = []
    robot_rows: dict[str, list[str]] = {}
    for table in tables:
        if table[0][0] == "Metric":
            header = table[0]
            metric_rows.update({row[0]: row for row in table[2:] if row[0] != "*paper*"})
        elif table[0][0] == "Config." and len(table) > 2 and table[0][1] != "Run id":
            robot_rows.update({row[0]: row[1:] for row in table[2:] if row[0] != "*paper*"})
    for name, s in summaries.items():
        if name not in header:
            problems.append(f"report.md: no column for {name} in Tables II-III")
            continue
        col = header.index(name)
        for label, want in metrics.table_cells(s).items():
            got = metric_rows.get(label, [])
            if len(got) <= col or got[col] != want:
                problems.append(
                    f"report.md {label} / {name}: {got[col] if len(got) > col else None!r}, oracle {want!r}"
                )
        if robot_rows.get(name) != metrics.table_iv_cells(s):
            problems.append(
                f"report.md Table IV {name}: {robot_rows.get(name)}, oracle {metrics.table_iv_cells(s)}"
            )
    return problems
