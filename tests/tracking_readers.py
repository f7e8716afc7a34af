"""Reading a run's tracker files back with each library's own reader (issue #23 item 1's tests):
`{tag: {step: value}}` from TensorBoard's event files, W&B's offline `.wandb` file and MLflow's
store, and the values records.csv says they must be (computed here from the CSV, not by the
code under test)."""

from __future__ import annotations

import csv
import json
import struct
from collections import defaultdict
from pathlib import Path
from typing import Any

Series = dict[str, dict[int, float]]
ARMS = ("KEEP_CURRENT", "ADOPT_BEST_SHARED", "SMALL_MUTATION", "EXPLORE_NEW", "HYBRID_WITH_BEST")


def tensorboard_scalars(run_dir: Path) -> tuple[Series, int]:
    """Every scalar in `<run>/tensorboard/` and how many (tag, step) values were written in all
    (a step logged twice counts twice), read with TensorBoard's EventAccumulator per event file."""
    from tensorboard.backend.event_processing import event_accumulator

    out: Series = defaultdict(dict)
    written = 0
    for path in sorted((run_dir / "tensorboard").glob("events.out.tfevents.*")):
        acc = event_accumulator.EventAccumulator(str(path), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            for event in acc.Scalars(tag):
                out[tag][event.step] = event.value
                written += 1
    return dict(out), written


def _leveldb_records(data: bytes) -> list[bytes]:
    """The records of a W&B `.wandb` file: a 7-byte header (`:W&B`, magic, version), then
    LevelDB's log format (32 KiB blocks; each chunk: crc32, length, type FULL/FIRST/MIDDLE/LAST)."""
    assert data[:4] == b":W&B", data[:8]
    out, pos, block, partial = [], 7, 32768, b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:  # a block's tail too short for a header is padding
            pos += left
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        chunk = data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind == 0 and length == 0:
            continue
        if kind == 1:
            out.append(chunk)
        elif kind == 2:
            partial = chunk
        elif kind == 3:
            partial += chunk
        elif kind == 4:
            out.append(partial + chunk)
    return out


def wandb_offline(run_dir: Path) -> tuple[Series, dict[str, Any]]:
    """The history and config of the offline runs under `<run>/wandb/`, decoded with W&B's own
    protobuf Record (its Python reader of the file is gone from recent versions)."""
    from wandb.proto import wandb_internal_pb2 as pb

    series: Series = defaultdict(dict)
    config: dict[str, Any] = {}
    files = sorted((run_dir / "wandb").glob("offline-run-*/run-*.wandb"))
    assert files, f"no offline W&B run under {run_dir / 'wandb'}"
    for path in files:
        for raw in _leveldb_records(path.read_bytes()):
            record = pb.Record()
            record.ParseFromString(raw)
            kind = record.WhichOneof("record_type")
            if kind == "history":
                history = record.history.item
                items = {(i.key or "/".join(i.nested_key)): json.loads(i.value_json) for i in history}
                step = int(items.get("_step", record.history.step.num))
                for key, value in items.items():
                    if not key.startswith("_"):
                        series[key][step] = float(value)
            elif kind == "config":
                for item in record.config.update:
                    config[item.key or "/".join(item.nested_key)] = json.loads(item.value_json)
    return dict(series), config


def mlflow_run(run_dir: Path, run_id: str) -> tuple[Series, dict[str, str], int]:
    """The metrics (every value of every step), params and run count of `<run>/mlflow.db`."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{(run_dir / 'mlflow.db').resolve()}")
    experiment = client.get_experiment_by_name("crossllm")
    assert experiment is not None
    runs = client.search_runs([experiment.experiment_id], f"tags.`crossllm.run_id` = '{run_id}'")
    assert runs, f"no MLflow run tagged {run_id}"
    run = runs[0]
    series: Series = {}
    for key in run.data.metrics:
        history = client.get_metric_history(run.info.run_id, key)
        series[key] = {h.step: h.value for h in history}
        assert len(series[key]) == len(history), f"{key}: a step logged twice"
    return series, run.data.params, len(runs)


def expected_from_records(run_dir: Path) -> Series:
    """What records.csv and llm_calls.jsonl say each robot's scalars are, round by round."""
    out: Series = defaultdict(dict)
    counts: dict[str, dict[str, int]] = {}
    with (run_dir / "records.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    calls = [json.loads(line) for line in (run_dir / "llm_calls.jsonl").read_text().splitlines()]
    for r in rows:
        rid, k = r["robot_id"], int(r["round"])
        out[f"{rid}/success"][k] = float(r["success"] == "1")
        out[f"{rid}/finish_tick"][k] = float(r["finish_tick"])
        for column, name in (("episode_reward", "return"), ("epsilon_end", "epsilon"), ("mean_loss", "loss")):
            if r[column]:
                out[f"{rid}/{name}"][k] = float(r[column])
        if r["ucb_arm"]:
            out[f"{rid}/ucb_arm"][k] = float(ARMS.index(r["ucb_arm"]))
            counts.setdefault(rid, dict.fromkeys(ARMS, 0))[r["ucb_arm"]] += 1
        for arm, n in counts.get(rid, {}).items():
            out[f"{rid}/ucb_count/{arm}"][k] = float(n)
        call = next(c for c in calls if c["robot_id"] == rid and c["round"] == k and "tick" not in c)
        out[f"{rid}/llm/tokens"][k] = float((call["prompt_tokens"] or 0) + (call["completion_tokens"] or 0))
        out[f"{rid}/llm/parsed"][k] = 1.0 if call["parsed"] else 0.0
        out[f"{rid}/llm/fallback"][k] = 0.0 if call["fallback"] == "none" else 1.0
        out[f"{rid}/llm/latency_ms"][k] = float(call["latency_ms"])
        out[f"{rid}/llm/cost_usd"][k] = float(call["cost_usd"])
    rounds = sorted({int(r["round"]) for r in rows})
    for k in rounds:
        of_k = [r for r in rows if int(r["round"]) == k]
        out["team/success_rate"][k] = sum(r["success"] == "1" for r in of_k) / len(of_k)
    return dict(out)


def assert_series_match(got: Series, want: Series, what: str, rel: float = 1e-6) -> None:
    """Every expected tag at every expected step, equal to float32 precision (TensorBoard's)."""
    for tag, steps in want.items():
        assert tag in got, f"{what}: no {tag!r} (has {sorted(got)[:12]} ...)"
        for step, value in steps.items():
            assert step in got[tag], f"{what}: {tag} has no step {step} (steps {sorted(got[tag])})"
            have = got[tag][step]
            close = abs(have - value) <= rel * max(1.0, abs(value))
            assert close, f"{what}: {tag}@{step} = {have}, want {value}"
