"""The oracle itself (tests/oracle): it imports nothing of crossllm, and its rules give the
hand-computed values of SPEC sections 1, 2, 4, 5 and 10 and the paper's Table I.

An oracle that agreed with the code but not with the spec would only move the problem: every rule
it re-implements is pinned here to numbers worked out by hand (shown in the comments).
"""

from __future__ import annotations

import ast
import math
import sys
from pathlib import Path

import pytest

from services.run_dir import write_run
from shared.config import resolve_config
from shared.experiment import run_experiment
from shared.llm.writers import StubPolicyWriter
from tests.oracle import OracleInputError, check_run, rules
from tests.oracle import netlogo as nl

ORACLE = Path(__file__).resolve().parents[1] / "oracle"
BOX = nl.Grid()
TORUS = nl.Grid(torus=True)


# ------------------------------------------------------------------------------ independence


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            names.append("." * node.level + (node.module or ""))
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name | ast.Attribute):
            called = node.func.id if isinstance(node.func, ast.Name) else node.func.attr
            if called in ("__import__", "import_module"):
                names.append(f"<dynamic import in {path.name}>")
    return names


def test_the_oracle_imports_only_the_standard_library_numpy_and_itself() -> None:
    files = sorted(ORACLE.glob("*.py"))
    assert {f.name for f in files} >= {
        "__init__.py",
        "check.py",
        "exports.py",
        "metrics.py",
        "netlogo.py",
        "rules.py",
    }
    for path in files:
        for name in _imports(path):
            top = name.split(".")[0]
            allowed = (
                top in sys.stdlib_module_names
                or top == "numpy"
                or name == "tests.oracle"
                or name.startswith("tests.oracle.")
                or name == "__future__"
            )
            assert allowed, f"{path.name} imports {name}"
            assert "crossllm" not in name and not name.startswith("."), f"{path.name} imports {name}"


def test_the_import_scan_sees_every_kind_of_import(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import os, shared.world\nfrom services import run_dir\nfrom . import x\n"
        "import importlib\nimportlib.import_module('crossllm')\n__import__('crossllm')\n"
    )
    assert _imports(probe) == [
        "os", "shared.world", "services", ".", "importlib",
        "<dynamic import in probe.py>", "<dynamic import in probe.py>",
    ]  # fmt: skip


# ------------------------------------------------------------------------------ world (SPEC 1, 10)


def test_patch_rounds_to_the_nearest_centre_half_up() -> None:
    # floor(v + 0.5): 4.5 -> 5, -4.5 -> floor(-4.0) = -4, -5.5 -> -5, -5.51 -> floor(-5.01) = -6
    assert [nl.patch(v) for v in (4.5, 4.49, -4.5, -5.5, -5.51, -0.5, 0.49)] == [5, 4, -4, -5, -6, 0, 0]


def test_towards_and_headings_are_north_clockwise() -> None:
    assert [nl.towards(BOX, 0, 0, *g) for g in ((0, 10), (10, 0), (0, -10), (-10, 0))] == [
        0.0,
        90.0,
        180.0,
        270.0,
    ]
    # the paper's r1: atan2(dx, dy) = atan2(-39, -45) = -139.08561677997488 deg -> 220.91438322002512
    assert nl.towards(BOX, 49, 40, 10, -5) == pytest.approx(220.91438322002512, abs=1e-12)
    assert nl.towards(BOX, 10, -5, 10, -5) is None
    assert nl.angle_error(BOX, 10.0, -5.0, 123.0, 10, -5) == 0.0  # SPEC 10: e = 0 at the goal centre
    # subtract-headings in (-180, 180]: 10 - 350 = +20, 350 - 10 = -20, 180 apart = +180
    assert [nl.subtract_headings(*p) for p in ((10, 350), (350, 10), (180, 0), (0, 180), (90, 90))] == [
        20.0, -20.0, 180.0, 180.0, 0.0,
    ]  # fmt: skip
    assert nl.heading_mod(-1e-17) == 0.0 and nl.heading_mod(725.0) == 5.0


def test_fd_at_the_box_edge_takes_unit_steps_then_the_remainder_once() -> None:
    # inside = [-50.5, 50.5): from y = 49, heading north
    assert nl.fd(BOX, 0.0, 49.0, 0.0, 1.4) == pytest.approx((0.0, 50.4))  # 50.0, then 0.4 -> 50.4
    assert nl.fd(BOX, 0.0, 49.0, 0.0, 2.3) == pytest.approx((0.0, 50.0))  # 50.0; 51.0 blocked; 51.3 out
    assert nl.fd(BOX, 0.0, 49.5, 0.0, 1.0) == (0.0, 49.5)  # 50.5 is outside (half-open): no move
    assert nl.fd(BOX, 50.2, 0.0, 90.0, 1.5) == (50.2, 0.0)  # the unit step and the jump both leave
    assert nl.fd(BOX, 50.2, 0.0, 90.0, 0.25) == pytest.approx((50.45, 0.0))  # the remainder fits
    assert nl.fd(BOX, -50.0, 0.0, 270.0, 0.5) == pytest.approx((-50.5, 0.0))  # -50.5 is inside


def test_the_torus_wraps_and_measures_across_the_edge() -> None:
    assert nl.fd(TORUS, 50.0, 0.0, 90.0, 1.0) == pytest.approx((-50.0, 0.0))  # 51.0 - 101
    # (-45, 40) -> (10, -5): dx = 55 wraps to 55 - 101 = -46, dy = -45
    assert nl.distance(TORUS, -45, 40, 10, -5) == pytest.approx(math.sqrt(46**2 + 45**2))
    assert nl.distance(BOX, -45, 40, 10, -5) == pytest.approx(math.sqrt(55**2 + 45**2))
    assert nl.towards(TORUS, -45, 40, 10, -5) == pytest.approx(360 - math.degrees(math.atan2(46, -45)))


def test_motion_of_each_action() -> None:
    def ex(e: float, action: str, heading: float = 0.0) -> nl.Move:
        return nl.execute(BOX, 0.0, 0.0, heading, e, action, 2.0, 0.5, 30.0)

    assert (ex(45, "TURN_ONLY").turn_deg, ex(45, "TURN_ONLY").forward) == (
        30.0,
        0.0,
    )  # min(omega, |e|), right
    assert ex(-10, "TURN_ONLY").turn_deg == -10.0 and ex(-10, "TURN_ONLY").heading == 350.0
    assert ex(180, "TURN_ONLY").turn_deg == 30.0  # e = 180 turns right
    assert ex(0, "TURN_AND_FORWARD").turn_deg == 0.0
    assert ex(20, "FORWARD").turn_deg == 0.0  # FORWARD does not turn
    m = ex(90, "TURN_AND_FORWARD_SMALL")  # turn to 30, then fd 0.5
    assert (m.turn_deg, m.forward, m.heading) == (30.0, 0.5, 30.0)
    assert (m.x, m.y) == pytest.approx((0.5 * math.sin(math.radians(30)), 0.5 * math.cos(math.radians(30))))
    edge = nl.execute(BOX, 50.2, 0.0, 90.0, -90.0, "FORWARD", 2.0, 0.5, 30.0)
    assert (edge.x, edge.forward) == (50.2, 2.0)  # SPEC 10: forward is the commanded distance
    with pytest.raises(ValueError, match="unknown action"):
        ex(0, "JUMP")


# ------------------------------------------------------------------------------ policy, rewards


def test_regional_rule() -> None:
    p = rules.DEFAULT  # d_near 5, alpha 10: FM TAF, FA F, NM TO, NA FS
    assert rules.regional_action(p, 5.0, 10.0) == "FORWARD_SMALL"  # near and aligned are inclusive
    assert rules.regional_action(p, 5.0, -10.5) == "TURN_ONLY"
    assert rules.regional_action(p, 5.01, 10.0) == "FORWARD"
    assert rules.regional_action(p, 50.0, 11.0) == "TURN_AND_FORWARD"
    assert rules.DEFAULT.problems() == []
    bad = rules.Policy(3.5, 0.5, 30, 10, 5, "FLY", "FORWARD", "TURN_ONLY", "FORWARD_SMALL")
    assert bad.problems() == ["step_size = 3.5 outside [0.5, 3.0]", "far_misaligned = 'FLY' is no action"]


@pytest.mark.parametrize(
    ("action", "d0", "e0", "d1", "e1", "goal", "timeout", "expected"),
    [
        ("FORWARD", 20.0, 0.0, 18.5, 0.0, False, False, -0.01),  # base only
        ("FORWARD", 20.0, 0.0, 20.0 + 2e-6, 0.0, False, False, -0.03),  # away (far)
        ("FORWARD", 20.0, 0.0, 20.0 + 1e-6, 0.0, False, False, -0.01),  # within eps_d: not away
        ("FORWARD_SMALL", 4.0, 0.0, 4.2, 0.0, False, False, -0.08),  # away + near-away
        ("TURN_ONLY", 20.0, 40.0, 20.0, 10.0, False, False, -0.005),  # corrective: |e| 40 > 10, shrinks
        ("TURN_ONLY", 20.0, 8.0, 20.0, 0.0, False, False, -0.02),  # |e| <= alpha: other turn-only
        ("TURN_ONLY", 20.0, 40.0, 20.0, 40.0 - 1e-6, False, False, -0.02),  # not shrunk by eps_e
        ("FORWARD", 4.0, 0.0, 3.0, 0.0, False, False, -0.02),  # near large motion
        ("TURN_AND_FORWARD", 4.0, 0.0, 0.2, 0.0, True, False, 0.99),  # near large motion, but on goal
        ("TURN_AND_FORWARD_SMALL", 4.0, 0.0, 3.0, 0.0, False, False, -0.01),  # small: no large penalty
        ("FORWARD", 1.0, 0.0, 0.4, 0.0, True, True, -0.01),  # success and timeout cancel
        ("FORWARD", 4.0, 0.0, 5.5, 0.0, False, True, -1.09),  # -0.01 -0.02 -0.05 -0.01 -1
    ],
)
def test_c4_reward_table(
    action: str, d0: float, e0: float, d1: float, e1: float, goal: bool, timeout: bool, expected: float
) -> None:
    assert rules.c4_reward(rules.DEFAULT, action, d0, e0, d1, e1, goal, timeout) == pytest.approx(
        expected, abs=1e-12
    )


def test_progress_reward() -> None:
    assert rules.progress_reward(10.0, 9.5, False, False) == pytest.approx(0.04)  # -0.01 + 0.1 * 0.5
    assert rules.progress_reward(10.0, 10.5, False, True) == pytest.approx(-1.06)
    assert rules.progress_reward(0.6, 0.1, True, False) == pytest.approx(1.04)


def test_epsilon_schedule() -> None:
    eps = rules.Epsilon(0.997)
    assert [eps.after_transition() for _ in range(31)] == [False] * 31 and eps.value == 1.0
    assert eps.after_transition() and eps.value == 0.997  # the 32nd stored transition: first update
    assert eps.after_transition() and eps.value == pytest.approx(0.997**2)
    for _ in range(2000):
        eps.after_transition()
    assert eps.value == 0.05  # the floor


# ------------------------------------------------------------------------------ UCB (SPEC 4, 10)


def test_lower_bound_and_credit() -> None:
    assert [rules.lower_bound(d) for d in (59.54829972383762, 60.0, 60.01, 0.5)] == [20, 20, 21, 1]
    assert rules.ucb_credit(True, 42, 20) == 0.47619  # round6(20 / 42 = 0.476190476...)
    assert rules.ucb_credit(True, 15, 20) == 1.0 and rules.ucb_credit(True, 0, 20) == 1.0
    assert rules.ucb_credit(False, 1000, 20) == 0.0


def test_ucb1_untried_first_then_every_score() -> None:
    bandit = rules.Bandit(1.4)
    chosen = []
    for credit in (0.5, 0.4, 0.3, 0.2, 0.1):
        arm = bandit.choose()
        chosen.append(arm)
        bandit.credit(arm, credit)
    assert chosen == list(rules.ARMS)
    # n_total = 5: bonus 1.4 sqrt(ln 6 / 1) = 1.4 * 1.3385662 = 1.8739927
    bonus = 1.4 * math.sqrt(math.log(6))
    assert bonus == pytest.approx(1.8739927, abs=1e-7)
    means = [0.5, 0.4, 0.3, 0.2, 0.1]
    assert bandit.scores() == pytest.approx(
        {arm: m + bonus for arm, m in zip(rules.ARMS, means, strict=True)}
    )
    assert bandit.choose() == "KEEP_CURRENT"
    bandit.credit("KEEP_CURRENT", 0.0)  # n = (2,1,1,1,1): KEEP 0.25 + 1.4 sqrt(ln 7 / 2) = 1.2319
    s = bandit.scores()
    assert s["KEEP_CURRENT"] == pytest.approx(0.25 + 1.4 * math.sqrt(math.log(7) / 2), abs=1e-12)
    assert s["ADOPT_BEST_SHARED"] == pytest.approx(0.4 + 1.4 * math.sqrt(math.log(7)), abs=1e-12)  # 2.3529
    assert s["ADOPT_BEST_SHARED"] == pytest.approx(2.352942, abs=1e-6)
    assert bandit.choose() == "ADOPT_BEST_SHARED"


def test_ucb1_ties_go_to_the_earlier_arm() -> None:
    bandit = rules.Bandit(1.4)
    for arm in rules.ARMS:
        bandit.credit(arm, 0.3)
    assert bandit.choose() == "KEEP_CURRENT"
    bandit.mean["EXPLORE_NEW"] += 5e-13  # within 1e-12: still a tie
    assert bandit.choose() == "KEEP_CURRENT"
    bandit.mean["EXPLORE_NEW"] += 5e-12
    assert bandit.choose() == "EXPLORE_NEW"


# ------------------------------------------------------------------------------ a real run, fast


@pytest.mark.parametrize(("name", "rounds", "max_ticks"), [("C3", 3, 60), ("C4", 2, 40)])
def test_a_small_run_agrees_with_the_oracle(tmp_path: Path, name: str, rounds: int, max_ticks: int) -> None:
    """The inner loop's oracle check (well under a second each): C3 reaches the goal (motion, patch,
    tick accounting, UCB, metrics), C4 learns (rewards, epsilon). tests/integration/test_oracle_runs.py
    has the thorough runs."""
    edge = {"robot_id": "edge", "start": [50.2, 0.0], "model": "Phi-4", "heading": 90.0}
    roster = [slot.model_dump(mode="json") for slot in resolve_config("C4").robots] + [edge]
    over = [("rounds", rounds), ("max_ticks", max_ticks), ("seed", 1), ("roster", roster)]
    cfg = resolve_config(name, overrides=over)
    write_run(tmp_path, run_experiment(cfg, StubPolicyWriter(cfg.seed), "fast"))
    verdict = check_run(tmp_path)
    assert verdict.problems == [], verdict.text()
    assert verdict.checked["tick rows"] > 0 and verdict.checked["ucb choices"] == 4 * rounds
    assert verdict.checked["rewards"] == (verdict.checked["tick rows"] if name == "C4" else 0)
    if name == "C3":
        assert verdict.summary["successes"] > 0


# ------------------------------------------------------------------------------ bad input


def test_a_directory_that_is_not_a_run_gets_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(OracleInputError, match="not a run directory"):
        check_run(tmp_path / "nowhere")
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "records.csv").write_text("run_id,config\nx,C4\n")
    with pytest.raises(
        OracleInputError, match=r"records.csv: columns \['run_id', 'config'\] are not SPEC 9's"
    ):
        check_run(tmp_path)
