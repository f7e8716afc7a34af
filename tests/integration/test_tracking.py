"""`crossllm run --track ...` as a user runs it (issue #23 item 1): a distributed run logs every
committed round to TensorBoard, W&B (offline) and MLflow (a local SQLite store), all under the
run directory, each read back with its own library and compared with records.csv; an
in-process run logs the same (a tracker that is not installed: tests/unit/test_tracking.py)."""

from __future__ import annotations

from pathlib import Path

from tests.helpers import run_cli
from tests.tracking_readers import (
    assert_series_match,
    expected_from_records,
    mlflow_run,
    tensorboard_scalars,
    wandb_offline,
)

PRICES = 'llm.prices={"Phi-4": {"input": 0.07, "output": 0.14}}'


def test_a_distributed_run_logs_each_round_to_all_three_trackers(tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = run_cli(
        "run", "--config", "C4", "--rounds", "3", "--max-ticks", "30", "--seed", "1", "--out", str(out),
        "--run-id", "tracked", "--quiet", "--no-report", "--set", PRICES,
        "--track", "tensorboard", "--track", "wandb", "--track", "mlflow", timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    want = expected_from_records(out)
    assert any(v > 0 for v in want["r2/llm/cost_usd"].values())  # Phi-4 is priced: the cost is logged
    tb, written = tensorboard_scalars(out)
    assert_series_match(tb, want, "tensorboard")
    assert written == sum(len(s) for s in tb.values())  # one value per (tag, step): logged once
    wb, config = wandb_offline(out)
    assert_series_match(wb, want, "wandb")
    assert config["seed"] == 1 and config["rounds"] == 3 and config["provenance.python"], config.keys()
    ml, params, runs = mlflow_run(out, "tracked")
    assert_series_match(ml, want, "mlflow")
    assert runs == 1 and params["config"] == "C4" and params["llm.prices.Phi-4.output"] == "0.14"
    assert sorted(tb["team/success_rate"]) == sorted(wb["team/success_rate"]) == [1, 2, 3]


def test_an_in_process_run_logs_the_same_rounds(tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = run_cli(
        "run", "--in-process", "--config", "C4", "--rounds", "3", "--max-ticks", "30", "--out", str(out),
        "--quiet", "--no-report", "--track", "tensorboard", timeout=180,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    tb, _ = tensorboard_scalars(out)
    assert_series_match(tb, expected_from_records(out), "tensorboard (in process)")
