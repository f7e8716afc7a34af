"""When evaluation rollouts run (shared/evaluation.py runs them): after every E-th round, for a
controller that acts greedily without an LLM. Only the configuration here, no numpy: the launcher
checks and sizes a run with it before it starts anything."""

from __future__ import annotations

from shared.config import ConfigError, ExperimentConfig

EVAL_CONTROLLERS = ("rule", "dqn", "double_dqn")


def check_eval_config(cfg: ExperimentConfig) -> None:
    """ConfigError when the configuration asks for an evaluation it cannot run."""
    if cfg.eval_every > 0 and cfg.controller not in EVAL_CONTROLLERS:
        raise ConfigError(
            f"eval_every = {cfg.eval_every}: evaluation rollouts need a controller that acts greedily "
            f"without an LLM ({', '.join(EVAL_CONTROLLERS)}); controller {cfg.controller!r} calls its "
            "LLM every tick and an evaluation makes no LLM call (set eval_every = 0)"
        )


def evaluates_after(cfg: ExperimentConfig, round_index: int) -> bool:
    """Whether evaluation episodes run after round `round_index` (k % E == 0, k = 1..K)."""
    return cfg.eval_every > 0 and 1 <= round_index <= cfg.rounds and round_index % cfg.eval_every == 0


def eval_rounds(cfg: ExperimentConfig) -> list[int]:
    """The rounds after which evaluation episodes run."""
    return [k for k in range(1, cfg.rounds + 1) if evaluates_after(cfg, k)]
