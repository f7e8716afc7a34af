"""Weights & Biases in offline mode: the run's records go to `<run>/wandb/` (a `.wandb` file per
process that logged), nothing over the network; `wandb sync <run>/wandb/offline-run-*` uploads them
later. The W&B run id is the crossllm run id (made safe), so a restarted metrics service resumes
the same W&B run instead of starting another."""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

PROJECT = "crossllm"


class WandbTracker:
    name = "wandb"

    def __init__(self, run_dir: Path, run_id: str) -> None:
        import wandb

        run_dir.mkdir(parents=True, exist_ok=True)
        settings = wandb.Settings(silent=True, console="off", x_disable_stats=True, disable_git=True)
        self.run: Any = wandb.init(
            mode="offline", dir=str(run_dir), project=PROJECT, name=run_id, resume="allow",
            id=re.sub(r"[^A-Za-z0-9_-]", "-", run_id)[:64], settings=settings, reinit="create_new",
        )  # fmt: skip

    def log_params(self, params: Mapping[str, str | int | float | bool]) -> None:
        self.run.config.update(dict(params), allow_val_change=True)

    def log_round(self, step: int, scalars: Mapping[str, float]) -> None:
        self.run.log(dict(scalars), step=step)

    def close(self) -> None:
        self.run.finish()
