"""Heterogeneous platforms (issue #11): policy clamps, the world's caps, actuation noise, L, prompts."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from shared.config import ConfigError, resolve_config
from shared.llm.writers import LlmResponse
from shared.policy.schema import (
    DEFAULT_POLICY,
    Action,
    PlatformCaps,
    clamp_to_platform,
    sanitize_policy,
)
from shared.robot.agent import RobotAgent
from shared.world import rollout as rollout_mod
from shared.world.geometry import Actuator, Pose, WorldSpec
from shared.world.rollout import NOISE_TAG_EVAL, NOISE_TAG_TRAIN, Rollout, noise_draws

# ---------------------------------------------------------------- the sanitizer's clamps


def test_the_default_policy_is_clamped_to_a_slow_stiff_platform() -> None:
    policy, moved = clamp_to_platform(DEFAULT_POLICY, PlatformCaps(max_step=1.0, max_turn_deg=20.0))
    assert (policy.step_size, policy.near_step_size, policy.max_turn_deg) == (1.0, 0.5, 20.0)
    assert moved == ("step_size", "max_turn_deg")  # near_step_size 0.5 is within 1.0
    assert policy.align_threshold_deg == 10.0 and policy.far_misaligned == DEFAULT_POLICY.far_misaligned


def test_near_step_size_is_capped_by_max_step_too() -> None:
    raw = {"step_size": 2.0, "near_step_size": 0.9, "max_turn_deg": 45}
    policy, report = sanitize_policy(raw, caps=PlatformCaps(max_step=0.6))
    assert (policy.step_size, policy.near_step_size, policy.max_turn_deg) == (0.6, 0.6, 45.0)
    assert report.clamped == ("step_size", "near_step_size")


def test_a_range_clamp_and_a_platform_clamp_are_reported_once() -> None:
    policy, report = sanitize_policy({"step_size": 9.0}, caps=PlatformCaps(max_step=2.0))
    assert policy.step_size == 2.0 and report.clamped == ("step_size",)


def test_no_platform_changes_nothing() -> None:
    assert clamp_to_platform(DEFAULT_POLICY, None) == (DEFAULT_POLICY, ())
    assert sanitize_policy({"step_size": 2.9}) == sanitize_policy({"step_size": 2.9}, caps=None)


def test_a_platform_below_the_schemas_minimum_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"platform\.max_step.*greater than or equal to 0\.5"):
        resolve_config("C4", {"roster": [{"robot_id": "a", "start": [0, 0], "model": "m",
                                           "platform": {"max_step": 0.3}}]})  # fmt: skip
    with pytest.raises(ValueError, match=r"max_turn_deg 2\.0 is outside"):
        PlatformCaps(max_turn_deg=2.0)


def _hetero_agent(slot: int) -> RobotAgent:
    return RobotAgent(resolve_config("C4-hetero"), slot)


def test_an_agent_starts_defaults_and_falls_back_within_its_platform() -> None:
    slow = _hetero_agent(1)  # max_step 1.0, max_turn_deg 30
    assert slow.policy.step_size == 1.0 and slow.policy.max_turn_deg == 30.0
    init = slow.init_request()
    install = slow.install(init, LlmResponse(text="no dict here"))
    assert install.source == "fallback_default" and install.policy.step_size == 1.0
    reply = '{"step_size": 2.5, "near_step_size": 0.2, "max_turn_deg": 50}'
    install = slow.install(init, LlmResponse(text=reply))
    assert (install.policy.step_size, install.policy.near_step_size, install.policy.max_turn_deg) == (
        1.0,
        0.2,
        30.0,
    )
    assert install.report is not None and install.report.clamped == ("step_size", "max_turn_deg")
    assert slow.install_default().step_size == 1.0
    assert _hetero_agent(0).policy == DEFAULT_POLICY  # the unconstrained platform runs the paper's


def test_the_lower_bound_uses_the_platforms_max_step() -> None:
    # d0 = hypot(39, 45) = 59.548...: L = ceil(59.548 / 3) = 20 (the paper's) and ceil(59.548 / 1) = 60
    assert [_hetero_agent(i).lower_bound for i in range(3)] == [20, 60, 20]
    assert RobotAgent(resolve_config("C4"), 1).lower_bound == 20


def test_the_prompt_states_the_platform_and_its_ranges() -> None:
    system, user = (m["content"] for m in _hetero_agent(1).init_request().messages)
    assert "Your robot's platform moves at most 1.0 per tick and turns at most 30.0 deg per tick" in system
    assert "- step_size in [0.5, 1.0]:" in system and "- max_turn_deg in [3.0, 30.0]:" in system
    assert '"platform":{"max_step":1.0,"max_turn_deg":30.0,"step_noise":0.0,"turn_noise_deg":0.0}' in user
    assert '"step_size":[0.5,1.0]' in user
    noisy = _hetero_agent(2).init_request().messages[0]["content"]
    assert "relative sd of 0.1, the executed turn by an sd of 5.0 deg" in noisy
    plain = RobotAgent(resolve_config("C4"), 1).init_request().messages
    assert "platform" not in plain[0]["content"] and '"platform"' not in plain[1]["content"]


# ---------------------------------------------------------------- the world's execution


def _world(actuator: Actuator, seed: int = 7) -> WorldSpec:
    return WorldSpec(actuators=(("r", actuator),), seed=seed)


def test_the_world_caps_a_commanded_move_beyond_the_platform() -> None:
    # a policy that was not clamped (a misbehaving robot process): the world executes at most the
    # platform: e = 90 (goal due east), TURN_AND_FORWARD commands 30 deg and 1.5; max 10 deg, 1.0
    rollout = Rollout(
        _world(Actuator(0, max_step=1.0, max_turn_deg=10.0)), (20, 0), 10, 1, [("r", Pose(0, 0, 0))]
    )
    t = rollout.step(
        "r", Action.TURN_AND_FORWARD, rollout.policy_motion("r", Action.TURN_AND_FORWARD, DEFAULT_POLICY)
    )
    assert (t.turn_deg, t.forward) == (10.0, 1.0)
    assert t.after.heading == 10.0
    assert (t.after.x, t.after.y) == pytest.approx(
        (math.sin(math.radians(10.0)), math.cos(math.radians(10.0)))
    )


def test_one_noisy_step_by_hand() -> None:
    # the draws of (seed 7, slot 2, round 3, tag 1101, tick 0), as numpy gives them
    z_turn, z_step = 2.242784211583183, -0.7165944927738035
    assert noise_draws(7, 2, 3, (NOISE_TAG_TRAIN,), 0) == (z_turn, z_step)
    assert np.random.default_rng([7, 2, 3, 1101, 0]).standard_normal(2).tolist() == [z_turn, z_step]
    actuator = Actuator(2, step_noise=0.1, turn_noise_deg=5.0)
    rollout = Rollout(_world(actuator), (20, 0), 10, 3, [("r", Pose(0.0, 0.0, 0.0))])
    t = rollout.step(
        "r", Action.TURN_AND_FORWARD, rollout.policy_motion("r", Action.TURN_AND_FORWARD, DEFAULT_POLICY)
    )
    # commanded: e = 90 -> turn min(30, 90) = 30 right, forward delta = 1.5 (exported as commanded)
    assert (t.turn_deg, t.forward) == (30.0, 1.5)
    # executed: turn 30 + 5 * 2.2428 = 41.2139 deg; forward 1.5 * (1 + 0.1 * -0.7166) = 1.39251
    heading = 30.0 + 5.0 * z_turn
    dist = 1.5 * (1.0 + 0.1 * z_step)
    assert heading == pytest.approx(41.213921057915915) and dist == pytest.approx(1.3925108260839295)
    assert t.after.heading == heading
    s, c = math.sin(math.radians(heading)), math.cos(math.radians(heading))
    assert (t.after.x, t.after.y) == pytest.approx((dist * s, dist * c), rel=1e-12)
    assert (t.after.x, t.after.y) == pytest.approx((0.91749, 1.04753), abs=1e-5)
    # the next row's pose and the exported distance follow the executed move
    assert t.distance_next == pytest.approx(math.hypot(20.0 - t.after.x, t.after.y))


def test_noise_streams_are_stateless_per_tick_and_tagged() -> None:
    actuator = Actuator(2, step_noise=0.1, turn_noise_deg=5.0)

    def first_after(tag: Any = None) -> Pose:
        kwargs = {} if tag is None else {"noise_tag": tag}
        r = Rollout(_world(actuator), (20, 0), 10, 3, [("r", Pose(0.0, 0.0, 0.0))], **kwargs)
        return r.step(
            "r", Action.TURN_AND_FORWARD, r.policy_motion("r", Action.TURN_AND_FORWARD, DEFAULT_POLICY)
        ).after

    assert first_after() == first_after(NOISE_TAG_TRAIN) == first_after((NOISE_TAG_TRAIN,))
    evaluated = first_after((NOISE_TAG_EVAL, 0))
    assert evaluated != first_after()
    z_turn, _ = noise_draws(7, 2, 3, (NOISE_TAG_EVAL, 0), 0)
    assert evaluated.heading == pytest.approx(30.0 + 5.0 * z_turn)
    assert first_after((NOISE_TAG_EVAL, 1)) != evaluated


def test_an_unturned_component_gets_no_noise_and_a_step_never_goes_backwards() -> None:
    actuator = Actuator(0, step_noise=1.0, turn_noise_deg=5.0)
    r = Rollout(_world(actuator), (0, 20), 10, 1, [("r", Pose(0.0, 0.0, 0.0))])  # aligned: e = 0
    t = r.step(
        "r", Action.TURN_ONLY, r.policy_motion("r", Action.TURN_ONLY, DEFAULT_POLICY)
    )  # commands a zero turn, zero forward
    assert t.after == Pose(0.0, 0.0, 0.0)
    # sd 1.0: over 40 draws some have 1 + z < 0; those steps stay put instead of moving backwards
    ys = []
    for tick in range(40):
        r2 = Rollout(_world(actuator, seed=tick), (0, 20), 10, 1, [("r", Pose(0.0, 0.0, 0.0))])
        ys.append(r2.step("r", Action.FORWARD, r2.policy_motion("r", Action.FORWARD, DEFAULT_POLICY)).after.y)
    assert min(ys) == 0.0 and all(y >= 0.0 for y in ys)


def test_the_papers_robots_draw_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> tuple[float, float]:
        raise AssertionError("a robot without a noisy platform drew noise")

    monkeypatch.setattr(rollout_mod, "noise_draws", refuse)
    for name in ("C4", "C4-hetero"):
        cfg = resolve_config(name)
        world = cfg.world_spec
        starts = [(s.robot_id, Pose(*s.start, 0.0)) for s in cfg.robots[:2]]  # r1, r2: no noise
        r = Rollout(world, cfg.goal, 10, 1, starts)
        for rid, _ in starts:
            r.step(
                rid, Action.TURN_AND_FORWARD, r.policy_motion(rid, Action.TURN_AND_FORWARD, DEFAULT_POLICY)
            )
    assert resolve_config("C4").world_spec.actuators == ()
    with pytest.raises(AssertionError, match="drew noise"):
        cfg = resolve_config("C4-hetero")
        noisy = Rollout(cfg.world_spec, cfg.goal, 10, 1, [("r3", Pose(-29.0, -50.0, 0.0))])
        noisy.step("r3", Action.FORWARD, noisy.policy_motion("r3", Action.FORWARD, DEFAULT_POLICY))


def test_c4_hetero_is_the_paper_task_on_three_platforms() -> None:
    cfg = resolve_config("C4-hetero")
    assert [s.start for s in cfg.robots] == [s.start for s in resolve_config("C4").robots]
    platforms = [s.platform for s in cfg.robots]
    assert all(p is not None for p in platforms) and len({p for p in platforms}) == 3
    actuators = dict(cfg.world_spec.actuators)
    assert actuators["r2"] == Actuator(1, max_step=1.0, max_turn_deg=30.0)
    assert actuators["r3"] == Actuator(2, step_noise=0.1, turn_noise_deg=5.0) and actuators["r3"].noisy
    assert cfg.world_spec.seed == cfg.seed


def test_the_oracle_rederives_the_noisy_step() -> None:
    from tests.oracle import netlogo

    assert netlogo.noise(7, 2, 3, 0) == (2.242784211583183, -0.7165944927738035)
    move = netlogo.execute(
        netlogo.Grid(), 0.0, 0.0, 0.0, 90.0, "TURN_AND_FORWARD", 1.5, 0.5, 30.0,
        netlogo.Platform(2, step_noise=0.1, turn_noise_deg=5.0), netlogo.noise(7, 2, 3, 0),
    )  # fmt: skip
    assert (move.turn_deg, move.forward) == (30.0, 1.5)
    assert move.heading == pytest.approx(41.213921057915915)
    assert (move.x, move.y) == pytest.approx((0.91749, 1.04753), abs=1e-5)
    capped = netlogo.execute(netlogo.Grid(), 0.0, 0.0, 0.0, 90.0, "TURN_AND_FORWARD", 1.5, 0.5, 30.0,
                             netlogo.Platform(0, max_step=1.0, max_turn_deg=10.0))  # fmt: skip
    assert (capped.turn_deg, capped.forward, capped.heading) == (10.0, 1.0, 10.0)
