"""The world service (moved from services/world.py; split into one-screen modules next)."""

from services.world.evals import EvalFailed, run_evals
from services.world.service import RunFailed, WorldService, WorldTimeouts, main, serve

__all__ = ["EvalFailed", "RunFailed", "WorldService", "WorldTimeouts", "main", "run_evals", "serve"]
