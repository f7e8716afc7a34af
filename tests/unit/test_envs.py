"""crossllm.envs: PettingZoo's and Gymnasium's own checkers, hand-computed trajectories, bad input.

Hand-computed values follow NetLogo's rules (SPEC 1, 10): heading 0 = north, clockwise; `fd` in
unit steps inside the half-open box [min - 0.5, max + 0.5); a turtle's patch is floor(v + 0.5);
TURN_* rotate toward the goal by min(omega, |e|); rewards are paper Table I (`c4`).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

from crossllm.envs import GoalNavEnv, GoalNavParallelEnv, parallel_env
from crossllm.envs.gym_env import ENV_ID
from shared.config import ConfigError, WorldConfig, generated_roster, resolve_config
from shared.policy.schema import DEFAULT_POLICY, Action

FWD, FWD_S, TURN, TURN_FWD, TURN_FWD_S = (a.position for a in Action)
SMALL = {"world": {"min": -5, "max": 5}, "goal": (3, 0)}  # edges at -5.5 / +5.5


def _pose(info: dict[str, Any]) -> tuple[float, float, float]:
    return info["x"], info["y"], info["heading"]


# ---- hand-computed trajectories --------------------------------------------------------------


def test_three_moves_from_a_known_start_by_hand() -> None:
    """Start (0, 0) facing north, goal (3, 0) due east: e = 90 at the start; omega 30, delta 1.5."""
    env = GoalNavEnv(**SMALL, starts=[(0.0, 0.0, 0.0)])
    _, info = env.reset(seed=1)
    assert _pose(info) == (0.0, 0.0, 0.0) and info["angle_error"] == 90.0 and info["tick"] == 0
    # 1. TURN_ONLY: turn min(30, 90) = 30 right, no move. Table I: -0.01 base, corrective turn
    #    (|e| = 90 > alpha 10 and |e'| = 60 < 90) +0.005; d = 3 stays, so not away.
    _, r, term, trunc, info = env.step(TURN)
    assert _pose(info) == (0.0, 0.0, 30.0) and info["tick"] == 1
    assert info["angle_error"] == pytest.approx(60.0) and (term, trunc) == (False, False)
    assert r == pytest.approx(-0.005)
    # 2. TURN_AND_FORWARD: e = 60, turn 30 -> heading 60, fd 1.5 -> (1.5 sin 60, 1.5 cos 60)
    #    = (1.299038, 0.75). Near (d = 3 <= 5) large motion off the goal: -0.01 - 0.01.
    _, r, term, trunc, info = env.step(TURN_FWD)
    assert info["x"] == pytest.approx(1.299038105676658) and info["y"] == pytest.approx(0.75)
    assert info["heading"] == pytest.approx(60.0) and info["tick"] == 2
    assert info["distance"] == pytest.approx(math.hypot(3 - 1.299038105676658, 0.75))
    assert r == pytest.approx(-0.02) and (term, trunc) == (False, False)
    # 3. FORWARD: heading 60 again -> (2.598076, 1.5), patch (3, 2) is not the goal patch (3, 0).
    _, r, term, trunc, info = env.step(FWD)
    assert info["x"] == pytest.approx(2.598076211353316) and info["y"] == pytest.approx(1.5)
    assert info["tick"] == 3 and r == pytest.approx(-0.02) and (term, trunc) == (False, False)


def test_arrival_on_the_goal_patch_terminates_with_table_i_reward() -> None:
    """Start (0, 0) facing the goal (3, 0): two FORWARDs of 1.5 land on x = 3.0, the goal patch."""
    env = GoalNavEnv(**SMALL, starts=[(0.0, 0.0)])
    _, info = env.reset()
    assert info["heading"] == 90.0  # facing the goal unless a heading is given
    _, r1, term, _, info = env.step(FWD)
    assert info["x"] == pytest.approx(1.5) and not term and r1 == pytest.approx(-0.02)  # near, large move
    _, r2, term, trunc, info = env.step(FWD)
    assert info["x"] == pytest.approx(3.0) and (term, trunc) == (True, False)
    assert r2 == pytest.approx(-0.01 + 1.0)  # base + success; no near-large penalty on the goal
    assert (info["success"], info["finish_tick"], info["tick"]) == (True, 2, 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(FWD)


def test_box_edge_holds_the_robot_netlogo_fd() -> None:
    """From x = 4 heading east (away from goal (-3, 0)): the unit step to 5.0 stays inside, the 0.5
    remainder would reach 5.5 (outside the half-open box) and is not taken; next, nothing moves."""
    env = GoalNavEnv(world={"min": -5, "max": 5}, goal=(-3, 0), starts=[(4.0, 0.0, 90.0)])
    env.reset()
    _, r, *_, info = env.step(FWD)
    assert info["x"] == pytest.approx(5.0) and info["forward"] == 1.5
    assert r == pytest.approx(-0.03)  # base, away (d 7 -> 8); far (d > 5) so no near terms
    _, r, *_, info = env.step(FWD)
    assert info["x"] == pytest.approx(5.0) and r == pytest.approx(-0.01)


def test_torus_wraps_and_measures_the_wrapped_distance() -> None:
    """Same start on a torus (size 11): the goal (-3, 0) is 4 away eastward across the seam, so the
    robot faces it (e = 0); 4 + 1.5 = 5.5 wraps to -5.5, then -4.0, then FORWARD_SMALL -> -3.5,
    whose patch floor(-3.0) = -3 is the goal."""
    env = GoalNavEnv(
        world={"min": -5, "max": 5, "topology": "torus"}, goal=(-3, 0), starts=[(4.0, 0.0, 90.0)]
    )
    _, info = env.reset()
    assert info["distance"] == pytest.approx(4.0) and info["angle_error"] == pytest.approx(0.0)
    _, r, term, _, info = env.step(FWD)
    assert info["x"] == pytest.approx(-5.5) and info["distance"] == pytest.approx(2.5) and not term
    assert r == pytest.approx(-0.02)  # near (4 <= 5) large motion
    _, r, term, _, info = env.step(FWD)
    assert info["x"] == pytest.approx(-4.0) and not term and r == pytest.approx(-0.02)
    _, r, term, trunc, info = env.step(FWD_S)
    assert info["x"] == pytest.approx(-3.5) and (term, trunc) == (True, False) and r == pytest.approx(0.99)


def test_t_max_truncates_with_the_timeout_penalty() -> None:
    """T_max = 2, two TURN_ONLYs while aligned (e = 0: nothing turns, nothing moves)."""
    env = GoalNavEnv(**SMALL, starts=[(0.0, 0.0)], max_ticks=2)
    env.reset()
    _, r, term, trunc, _ = env.step(TURN)
    assert (term, trunc) == (False, False) and r == pytest.approx(-0.02)  # base + non-corrective turn
    _, r, term, trunc, info = env.step(TURN)
    assert (term, trunc) == (False, True) and r == pytest.approx(-1.02)  # ... + timeout
    assert (info["success"], info["finish_tick"]) == (False, 2)


def test_state_observation_is_the_papers_dqn_state() -> None:
    """r1 at (49, 40) facing goal (10, -5): d = hypot(39, 45), e = 0, far, aligned; DEFAULT_POLICY
    scaled [1.5/3, 0.5/1, 30/60, 10/45, 5/10]; prior = FA's FORWARD."""
    env = GoalNavEnv()
    obs, info = env.reset(seed=0)
    d = math.hypot(39, 45)
    expected = [d / 100, 0.0, 0.0, 1.0, d / 100, 0.5, 0.5, 0.5, 10 / 45, 0.5, 1, 0, 0, 0, 0]
    np.testing.assert_allclose(obs, np.array(expected, dtype=np.float32))
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert info["regional_action"] == FWD
    obs, *_ = env.step(FWD)  # d_prev (index 4) holds the pre-action distance
    assert obs[4] == pytest.approx(d / 100) and obs[0] == pytest.approx((d - 1.5) / 100)
    obs, *_ = env.step(FWD)
    assert obs[4] == pytest.approx((d - 1.5) / 100) and obs[0] == pytest.approx((d - 3.0) / 100)


def test_pose_observation() -> None:
    env = GoalNavEnv(**SMALL, starts=[(0.0, 0.0, 0.0)], observation="pose")
    obs, _ = env.reset()
    np.testing.assert_allclose(obs, [0, 0, 0, 1, 3, 0, 3, 0.5], atol=1e-6)  # e = 90 -> 0.5
    assert env.observation_space.shape == (8,)


# ---- the parallel env: ticks, agents, policies ---------------------------------------------


def test_parallel_ticks_and_agents_leave_when_done() -> None:
    env = parallel_env(**SMALL, starts=[(0.0, 0.0), (-4.0, 0.0)])
    obs, infos = env.reset(seed=3)
    assert env.agents == env.possible_agents == ["r1", "r2"] and set(obs) == {"r1", "r2"}
    _, _, terms, truncs, infos = env.step({"r1": FWD, "r2": FWD})
    assert not any(truncs.values())
    assert infos["r1"]["x"] == pytest.approx(1.5) and infos["r2"]["x"] == pytest.approx(-2.5)
    assert infos["r1"]["tick"] == infos["r2"]["tick"] == 1 and not any(terms.values())
    _, rewards, terms, _, infos = env.step({"r1": FWD, "r2": FWD})
    assert terms == {"r1": True, "r2": False} and env.agents == ["r2"]
    assert rewards["r1"] == pytest.approx(0.99) and infos["r1"]["finish_tick"] == 2
    state = env.state()  # x, y, sin h, cos h, live per robot
    np.testing.assert_allclose(state, [3.0, 0, 1, 0, 0, -1.0, 0, 1, 0, 1], atol=1e-6)
    assert env.state_space.contains(state)
    with pytest.raises(ValueError, match=r"missing \['r2'\]"):
        env.step({})
    with pytest.raises(ValueError, match=r"not live \['r1'\]"):
        env.step({"r1": FWD, "r2": FWD})
    _, _, terms, _, infos = env.step({"r2": FWD})
    assert infos["r2"]["tick"] == 3 and infos["r2"]["x"] == pytest.approx(0.5)


def test_per_robot_policies_and_reset_options() -> None:
    env = parallel_env(**SMALL, starts=[(0.0, 0.0), (-4.0, 0.0)], policy={"r2": {"step_size": 3.0}})
    assert env.policies["r1"] == DEFAULT_POLICY and env.policies["r2"].step_size == 3.0
    env.reset()
    _, _, _, _, infos = env.step({"r1": FWD, "r2": FWD})
    assert (infos["r1"]["forward"], infos["r2"]["forward"]) == (1.5, 3.0)
    env.reset(options={"policy": {"step_size": 0.5}})  # one policy for every robot
    _, _, _, _, infos = env.step({"r1": FWD, "r2": FWD})
    assert infos["r1"]["forward"] == infos["r2"]["forward"] == 0.5 and infos["r1"]["round"] == 2


def test_configs_variants_and_n_robots() -> None:
    c1 = resolve_config("C1")
    env = parallel_env(c1)
    assert env.observation_space("r1").shape == (5,) and env.task.reward_kind == "progress"
    assert parallel_env(preset="C1").task.config == c1
    torus = parallel_env(WorldConfig(topology="torus"))
    assert torus.task.world.topology == "torus" and torus.possible_agents == ["r1", "r2", "r3"]
    five = parallel_env(n_robots=5, goal=(0, 0))
    assert five.possible_agents == [f"r{i}" for i in range(1, 6)]
    assert [s.start for s in five.task.config.robots] == [s.start for s in generated_roster(5, (0, 0))]
    assert parallel_env(n_robots=3).task.config.robots == resolve_config("C4").robots  # the paper's
    assert GoalNavEnv(robot="r3").reset()[1]["x"] == -29.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"goal": (60, 0)}, "goal"),
        (
            {"world": {"min": -5, "max": 5}, "goal": (0, 0)},
            r"paper's starts.*\n.*start \[49.0, 40.0\] lies outside",
        ),
        ({"goal": (49, 40)}, r"start \[49.0, 40.0\] is on the goal patch"),
        ({"starts": [(10.0, -5.2)]}, "on the goal patch"),
        ({"starts": [(99.0, 0.0)]}, "outside the world"),
        ({"starts": [(1.0,)]}, r"starts\[0\]"),
        ({"starts": []}, "starts"),
        ({"n_robots": 0}, "n_robots"),
        ({"n_robots": 2, "starts": [(0.0, 0.0)]}, "n_robots = 2"),
        ({"max_ticks": 0}, "max_ticks"),
        ({"topology": "sphere"}, "topology"),
        ({"reward": "nice"}, "reward"),
        ({"policy": {"step_sz": 1.0}}, r"keys \['step_sz'\] are neither all robot ids"),
        ({"policy": {"step_size": 9.0}}, "invalid policy fields"),
        ({"policy": {"far_aligned": "JUMP"}}, "invalid policy fields"),
        ({"observation": "pixels"}, "observation"),
        ({"random_starts": "yes"}, "random_starts"),
        ({"robot": "r9"}, "robot"),
        ({"render_mode": "human"}, "render_mode"),
        ({"preset": "C9"}, "unknown preset"),
        ({"config": resolve_config("C1"), "preset": "C1"}, "not both"),
        ({"config": 42}, "config"),
        ({"max_tick": 5}, r"unknown env options \['max_tick'\]"),
    ],
)
def test_bad_arguments_raise_a_clear_config_error(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        GoalNavEnv(**kwargs)


@pytest.mark.parametrize("action", [5, -1, 1.5, True, "FORWARD", np.array([0, 1])])
def test_bad_actions_are_refused_without_moving(action: Any) -> None:
    env = GoalNavEnv()
    _, before = env.reset()
    with pytest.raises(ValueError, match=r"integer in \[0, 5\)"):
        env.step(action)
    _, _, _, _, after = env.step(np.int64(FWD))  # the episode goes on from where it was
    assert after["tick"] == 1 and after["x"] != before["x"]


def test_random_starts_are_seeded_and_inside_the_world() -> None:
    def starts(seed: int) -> list[tuple[float, float, float]]:
        env = parallel_env(n_robots=4, random_starts=True, random_headings=True)
        return [_pose(i) for i in env.reset(seed=seed)[1].values()]

    assert starts(7) == starts(7) and starts(7) != starts(8)
    assert all(-50.5 <= x < 50.5 and -50.5 <= y < 50.5 and 0 <= h < 360 for x, y, h in starts(7))


def test_gymnasium_make_and_render() -> None:
    env = gymnasium.make(ENV_ID, render_mode="ansi", goal=(0, 0))
    env.reset(seed=0)
    env.step(FWD)
    assert env.render() == "round 1 · tick 1 · r1 at (47.84, 39.05) heading 230.8 · goal (0, 0) d = 61.75"
    par = parallel_env(render_mode="ansi")
    par.reset()
    assert str(par.render()).splitlines()[2].startswith("round 1 · tick 0 · r3 at (-29.00, -50.00)")


# ---- the standard checkers ---------------------------------------------------------------

CHECKED: dict[str, dict[str, Any]] = {
    "paper": {},
    "torus-pose-random": {
        "topology": "torus",
        "observation": "pose",
        "random_starts": True,
        "random_headings": True,
    },
    "C1-5-robots": {"preset": "C1", "n_robots": 5},
    "small-short": {**SMALL, "starts": [(0.0, 0.0), (-4.0, 2.0, 270.0)], "max_ticks": 30},
}


@pytest.mark.parametrize("name", list(CHECKED))
def test_pettingzoo_parallel_api_test(name: str) -> None:
    env = parallel_env(**CHECKED[name])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo reports API slips as warnings
        parallel_api_test(env, num_cycles=1000)
    assert env.agents == []  # 1000 cycles outlast every episode (T_max <= 1000)


@pytest.mark.parametrize("name", list(CHECKED))
def test_pettingzoo_parallel_seed_test(name: str) -> None:
    parallel_seed_test(lambda: parallel_env(**CHECKED[name]), num_cycles=500)


@pytest.mark.parametrize("name", list(CHECKED))
def test_gymnasium_check_env(name: str) -> None:
    kwargs = {k: v for k, v in CHECKED[name].items() if k != "n_robots"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(GoalNavEnv(**kwargs), skip_render_check=True)
        check_env(gymnasium.make(ENV_ID, render_mode="ansi", **kwargs).unwrapped)


def test_seed_test_can_fail() -> None:
    """parallel_seed_test really compares runs: an env drawing starts from an unseeded source fails."""

    class Unseeded(GoalNavParallelEnv):
        def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
            return super().reset(seed=None, options=options)

    with pytest.raises(AssertionError):
        parallel_seed_test(lambda: Unseeded(random_starts=True), num_cycles=5)
