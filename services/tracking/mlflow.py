"""MLflow with a local SQLite store, `<run>/mlflow.db` (artifacts under `<run>/mlartifacts/`), by
MlflowClient and no tracking server; MLflow 3 keeps the plain-file store in maintenance and
refuses it by default, so SQLite is the local store it recommends. `mlflow ui --backend-store-uri
sqlite:///<run>/mlflow.db` shows it. The MLflow run carries the tag `crossllm.run_id`: a
restarted metrics service finds its run again instead of creating another."""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path

EXPERIMENT = "crossllm"
DB = "mlflow.db"
TAG = "crossllm.run_id"
PARAM_CHARS = 6000  # MLflow's longest parameter value


def tracking_uri(run_dir: Path) -> str:
    return f"sqlite:///{(run_dir / DB).resolve()}"


class MlflowTracker:
    name = "mlflow"

    def __init__(self, run_dir: Path, run_id: str) -> None:
        from mlflow.tracking import MlflowClient

        run_dir.mkdir(parents=True, exist_ok=True)
        self.client = MlflowClient(tracking_uri=tracking_uri(run_dir))
        found = self.client.get_experiment_by_name(EXPERIMENT)
        if found is None:
            artifacts = (run_dir / "mlartifacts").resolve().as_uri()
            experiment = self.client.create_experiment(EXPERIMENT, artifact_location=artifacts)
        else:
            experiment = found.experiment_id
        runs = self.client.search_runs([experiment], f"tags.`{TAG}` = '{run_id}'", max_results=1)
        if runs:
            self.run_id = runs[0].info.run_id
        else:
            self.run_id = self.client.create_run(experiment, run_name=run_id, tags={TAG: run_id}).info.run_id

    def log_params(self, params: Mapping[str, str | int | float | bool]) -> None:
        from mlflow.entities import Param

        have = self.client.get_run(self.run_id).data.params
        new = [Param(k, str(v)[:PARAM_CHARS]) for k, v in params.items() if k not in have]
        for i in range(0, len(new), 100):  # MLflow takes at most 100 parameters a batch
            self.client.log_batch(self.run_id, params=new[i : i + 100])

    def log_round(self, step: int, scalars: Mapping[str, float]) -> None:
        from mlflow.entities import Metric

        stamp = int(time.time() * 1000)
        metrics = [Metric(k, float(v), stamp, step) for k, v in scalars.items()]
        for i in range(0, len(metrics), 1000):  # MLflow takes at most 1000 metrics a batch
            self.client.log_batch(self.run_id, metrics=metrics[i : i + 1000])

    def close(self) -> None:
        self.client.set_terminated(self.run_id)
