"""Experiment tracking (issue #23 item 1): a run's committed rounds logged to TensorBoard, W&B
(offline) or MLflow (a local store), each an optional extra (`pip install 'crossllm[track]'`).

`check_available` is what the commands call before a run starts (a missing library is a usage
error, not a crash in round 1); `RunTracking` is what the metrics service and the in-process
runner feed: the configuration once, then each committed round once (`base.round_scalars`).
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.tracking.base import Tracker, flat_params, round_scalars

if TYPE_CHECKING:  # `check_available` is called before a run starts: no engine imported for it
    from contracts import messages as m
    from shared.config import ExperimentConfig
    from shared.experiment import RunResult

log = logging.getLogger("crossllm.tracking")
BACKENDS: dict[str, str] = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
"""Each tracker and the module it needs (all three in the `track` extra)."""


class TrackerMissing(RuntimeError):
    """A tracker was asked for whose library is not installed."""


def check_available(names: Iterable[str]) -> None:
    """Raise TrackerMissing naming the first tracker whose library is not importable."""
    for name in dict.fromkeys(names):
        module = BACKENDS.get(name)
        if module is None:
            raise TrackerMissing(f"--track {name}: unknown tracker; trackers are {', '.join(BACKENDS)}")
        if importlib.util.find_spec(module) is None:
            raise TrackerMissing(
                f"--track {name} needs the 'track' extra ({module} is not installed): "
                "pip install 'crossllm[track]'"
            )


def _open(name: str, run_dir: Path, run_id: str) -> Tracker:
    if name == "tensorboard":
        from services.tracking.tensorboard import TensorBoardTracker

        return TensorBoardTracker(run_dir, run_id)
    if name == "wandb":
        from services.tracking.wandb import WandbTracker

        return WandbTracker(run_dir, run_id)
    from services.tracking.mlflow import MlflowTracker

    return MlflowTracker(run_dir, run_id)


class RunTracking:
    """One run's trackers (one object per backend named, in order, each named once). A tracker
    that fails while logging is logged and dropped: tracking never fails the run it watches."""

    def __init__(self, names: Sequence[str], run_dir: Path, run_id: str) -> None:
        check_available(names)
        self.trackers: list[Tracker] = [_open(name, run_dir, run_id) for name in dict.fromkeys(names)]
        self.arm_counts: dict[str, dict[str, int]] = {}

    def _each(self, what: str, call: Callable[[Tracker], object]) -> None:
        for tracker in list(self.trackers):
            try:
                call(tracker)
            except Exception:
                log.exception("tracker %s failed to %s; it logs nothing more in this run", tracker.name, what)
                self.trackers.remove(tracker)

    def params(self, doc: Mapping[str, Any]) -> None:
        flat = flat_params(doc)
        self._each("log the parameters", lambda t: t.log_params(flat))

    def count(self, records: Sequence[m.RecordRow]) -> None:
        """Count the UCB arms of a round logged before (a restarted service's earlier rounds)."""
        round_scalars(records, (), self.arm_counts)

    def round(self, k: int, records: Sequence[m.RecordRow], calls: Iterable[m.LlmCallRow]) -> None:
        scalars = round_scalars(records, calls, self.arm_counts)
        self._each(f"log round {k}", lambda t: t.log_round(k, scalars))

    def close(self) -> None:
        self._each("close", lambda t: t.close())
        self.trackers = []


def config_document(cfg: ExperimentConfig, run_id: str) -> dict[str, Any]:
    """What the trackers take as hyperparameters: config.json's document, provenance included."""
    from services.provenance import provenance
    from services.run_dir import resolved_config_dict

    doc = resolved_config_dict(cfg, run_id)
    doc["provenance"] = provenance(cfg)
    return doc


def track_result(result: RunResult, run_dir: Path) -> None:
    """An in-process run's rounds, logged once it ended (the same steps and values the metrics
    service logs of a distributed run as each round commits)."""
    cfg = result.config
    if not cfg.track:
        return
    tracking = RunTracking(cfg.track, run_dir, result.run_id)
    try:
        tracking.params(config_document(cfg, result.run_id))
        for k in range(1, cfg.rounds + 1):
            records = [r for r in result.records if r.round == k]
            tracking.round(k, records, [c for c in result.llm_calls if c.round == k])
    finally:
        tracking.close()
