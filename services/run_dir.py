"""Writing one run's exports to its directory (SPEC section 9); the rows come from the core."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.durable import durable_write

if TYPE_CHECKING:  # write_run imports what it writes with: the launcher imports this module too
    from shared.config import ExperimentConfig
    from shared.experiment import RunResult

EXPORT_FILES = (
    "records.csv",
    "ticks.csv",
    "llm_calls.jsonl",
    "llm_transcripts.jsonl",
    "summary.json",
    "config.json",
)
BOARD_VIEWS_FILE = "board_views.jsonl"
"""Written only when the board's delivery is not perfect (config board_delivery)."""
ROS2_BAG_FILE = "ros2.mcap"
"""`crossllm run --ros2 --record`: the ROS 2 bridge's rosbag2-compatible MCAP (docs/ros2.md)."""
EVALS_FILE = "evals.csv"
"""The evaluation episodes (issue #11 item 1): written only when eval_every > 0."""
STORE_FILE = "metrics.sqlite"
"""The metrics service's SQLite store of the run's rows, in the run directory."""
STORE_FILES = (STORE_FILE, f"{STORE_FILE}-journal", f"{STORE_FILE}-wal", f"{STORE_FILE}-shm")


def resolved_config_dict(cfg: ExperimentConfig, run_id: str | None = None) -> dict[str, Any]:
    """config.json: the fully resolved configuration, roster included even when defaulted."""
    data = cfg.model_dump(mode="json")
    data["roster"] = [slot.model_dump(mode="json") for slot in cfg.robots]
    if run_id is not None:
        data["run_id"] = run_id
    return data


def summary_document(
    run_id: str, seed: int, summaries: dict[str, dict[str, Any]], advisors: dict[str, str] | None = None
) -> dict[str, Any]:
    """summary.json: section 7 metrics per configuration, side by side, and which policy writer
    produced each configuration's policies (`advisors`, shared/llm/advisor.py)."""
    doc: dict[str, Any] = {"run_id": run_id, "seed": seed, "configurations": summaries}
    if advisors:
        doc["advisors"] = advisors
    return doc


def write_run(out_dir: Path, result: RunResult) -> dict[str, Any]:
    """Write every export of one run, each durably (services/durable.py: the world says `done`
    only once metrics reported them written); returns the run's summary metrics."""
    from contracts import messages as m
    from services.provenance import provenance
    from shared.exports import llm_call_line, render_csv, render_json, render_jsonl, transcript_line
    from shared.llm.advisor import describe_advisor

    out_dir.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    durable_write(out_dir / "records.csv", render_csv(m.RecordRow, result.records).encode())
    durable_write(out_dir / "ticks.csv", render_csv(m.TickRow, result.ticks).encode())
    if result.config.eval_every > 0:  # evaluation rollouts (issue #11 item 1): only when asked for
        durable_write(out_dir / EVALS_FILE, render_csv(m.EvalRow, result.evals).encode())
    else:  # a run without evaluation leaves no earlier run's evals.csv behind as its own
        (out_dir / EVALS_FILE).unlink(missing_ok=True)
    durable_write(out_dir / "llm_calls.jsonl", render_jsonl(llm_call_line(row) for row in result.llm_calls))
    durable_write(
        out_dir / "llm_transcripts.jsonl", render_jsonl(transcript_line(row) for row in result.llm_calls)
    )
    if result.board_views:  # issue #11: what each robot received of a lossy or late board
        durable_write(out_dir / BOARD_VIEWS_FILE, render_jsonl(result.board_views))
    else:  # a perfect board leaves no earlier run's board_views.jsonl behind as its own
        (out_dir / BOARD_VIEWS_FILE).unlink(missing_ok=True)
    config = resolved_config_dict(result.config, result.run_id)
    advisors = {result.config.config: describe_advisor(config)}
    doc = summary_document(result.run_id, result.config.seed, {result.config.config: summary}, advisors)
    durable_write(out_dir / "summary.json", render_json(doc))
    config["provenance"] = provenance(result.config)
    durable_write(out_dir / "config.json", render_json(config))
    return summary
