"""Which controller a configuration's robots use: the one place that knows every controller."""

from __future__ import annotations

import numpy as np

from shared.config import ExperimentConfig, RobotSlot
from shared.control.controllers import DqnController, RuleController, learner_spec
from shared.control.tick_llm import LlmTickController
from shared.control.types import Controller
from shared.llm.writers import PolicyWriter


def calls_llm_per_tick(cfg: ExperimentConfig) -> bool:
    """Whether the configuration's controller calls its robot's LLM inside the tick loop (and so
    needs a tick writer)."""
    return cfg.controller == "llm_tick"


def make_controller(
    cfg: ExperimentConfig,
    rng: np.random.Generator,
    slot: RobotSlot | None = None,
    tick_writer: PolicyWriter | None = None,
) -> Controller:
    if cfg.controller == "rule":
        return RuleController()
    if calls_llm_per_tick(cfg):
        if slot is None or tick_writer is None:
            raise ValueError("the llm_tick controller needs its robot's slot and an LLM writer")
        return LlmTickController(tick_writer, slot.robot_id, slot.model, cfg.goal, cfg.llm.tick_call_cap)
    return DqnController(cfg, learner_spec(cfg), rng)
