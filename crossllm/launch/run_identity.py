"""RUN_DIR/run.json: which run a run directory belongs to, whether it can be resumed, and clearing
what an earlier run left there.

A run directory belongs to one run, named by RUN_DIR/run.json (run id, resolved configuration,
start time): a fresh run replaces what an earlier one left there; a resumption continues the run
of run.json in place (the metrics store and the checkpoints are kept).
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from contracts import keys
from services.bus.endpoint import check_endpoints
from services.durable import durable_write
from services.run_dir import (
    BOARD_VIEWS_FILE,
    EVALS_FILE,
    EXPORT_FILES,
    ROS2_BAG_FILE,
    STORE_FILES,
    resolved_config_dict,
)
from shared.config import ExperimentConfig, resolve_config

RUN_FILE = "run.json"
"""The run identity file: {"run_id", "config" (resolved), "started", "resumed": [...], "endpoint"
(the run's Zenoh router, once it is up)} and, for a
run against a local LLM server that `crossllm run --llm local` started, "local_llm": {"base_url",
"n_parallel"} (a resumption starts such a server again and moves the endpoint to it)."""


class ResumeError(ValueError):
    """`--resume RUN_DIR` names no resumable run (a usage error: exit 2)."""


@dataclass(frozen=True)
class RunIdentity:
    """RUN_DIR/run.json: which run a directory belongs to."""

    run_id: str
    config: ExperimentConfig
    started: str
    resumed: tuple[str, ...] = ()
    local_llm: LocalLlmRecord | None = None
    endpoint: str | None = None
    """The Zenoh router the run's services use (by default one of its own on a free port, new at
    each resumption): where `crossllm watch --run-dir` and `crossllm stop --run-dir` connect."""


@dataclass(frozen=True)
class LocalLlmRecord:
    """The local LLM server a run talks to (`crossllm run --llm local` starts it; it dies with the
    command): where it listened and how many slots it had, so a resumption can start its like."""

    base_url: str
    n_parallel: int


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def write_run_identity(out_dir: Path, identity: RunIdentity) -> None:
    doc = {
        "run_id": identity.run_id,
        "config": resolved_config_dict(identity.config),
        "started": identity.started,
        "resumed": list(identity.resumed),
    }
    if identity.local_llm is not None:
        local = identity.local_llm
        doc["local_llm"] = {"base_url": local.base_url, "n_parallel": local.n_parallel}
    if identity.endpoint is not None:
        doc["endpoint"] = identity.endpoint
    # durable (temp, fsync, rename, fsync of the directory): `--resume` trusts it after a power loss
    durable_write(out_dir / RUN_FILE, (json.dumps(doc, indent=2) + "\n").encode())


def read_run_identity(run_dir: Path) -> RunIdentity:
    """The run of `run_dir` that `--resume` continues; ResumeError says why there is none."""
    path = run_dir / RUN_FILE
    if not run_dir.is_dir():
        raise ResumeError(f"--resume {run_dir}: no such directory")
    if not path.is_file():
        nested = sorted(p.parent.name for p in run_dir.glob(f"*/{RUN_FILE}"))
        hint = f" (its sub-directories {', '.join(nested)} have one: resume each)" if nested else ""
        raise ResumeError(
            f"--resume {run_dir}: no {RUN_FILE} there{hint}; only a distributed run (crossllm run "
            "without --in-process) writes one, so this directory holds no run to resume"
        )
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        cfg = resolve_config(file_values=doc["config"], where=str(path))
        local = doc.get("local_llm")
        identity = RunIdentity(
            keys.check_chunk(str(doc["run_id"]), "run id"), cfg, str(doc["started"]),
            tuple(doc.get("resumed", ())),
            None if local is None else LocalLlmRecord(str(local["base_url"]), _slots(local["n_parallel"])),
        )  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError) as exc:  # ConfigError is a ValueError
        raise ResumeError(f"--resume {run_dir}: {path} is not a run identity file: {exc}") from exc
    records = _finished_records(run_dir, identity)
    if records is not None:
        raise ResumeError(
            f"--resume {run_dir}: run {identity.run_id} already finished ({run_dir / 'summary.json'}: "
            f"{records} records); nothing to resume (run it afresh with crossllm run --out {run_dir})"
        )
    return identity


def recorded_router(run_dir: Path) -> tuple[str, str]:
    """(run id, Zenoh router) of the run in `run_dir`, as its run.json records them (what `crossllm
    watch --run-dir` follows and connects to); ValueError says why there is none."""
    path = run_dir / RUN_FILE
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        nested = sorted(p.parent.name for p in run_dir.glob(f"*/{RUN_FILE}"))
        hint = f" (its sub-directories {', '.join(nested)} have one: pick one)" if nested else ""
        raise ValueError(f"{path}: no such file{hint}; only a distributed run writes one") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a run identity file: {exc}") from exc
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a run identity file")
    endpoint, run_id = doc.get("endpoint"), doc.get("run_id")
    if not isinstance(run_id, str):
        raise ValueError(f"{path}: not a run identity file (no run_id)")
    if not isinstance(endpoint, str) or not endpoint:
        raise ValueError(f"{path} records no Zenoh router (the run had not started one yet): give --connect")
    return check_run_id(run_id), endpoint


def check_run_id(value: str, what: str = "run id") -> str:
    """A run id names a directory (runs/<run-id>) and a key chunk: `keys.check_chunk`'s charset
    and length, and not `.` or `..` (which that charset allows, and which leave runs/)."""
    keys.check_chunk(value, what)
    if set(value) == {"."}:
        raise ValueError(f"{what} {value!r} must not be only dots (it names a directory)")
    return value


RUNS_ROOT = Path("runs")
"""Where `crossllm run` puts a run by default (runs/<run-id>): `--run-id` alone finds it there."""


def run_connect(
    connect: str, explicit: bool, run_dir: Path | None, run_id: str | None
) -> tuple[list[str], str | None]:
    """Where a command that follows a run (watch, view, stop) connects, and the run id: an
    explicit `--connect` (or ZENOH_CONNECT) wins; else the router recorded in `run_dir`'s run.json
    (whose run id is the one followed unless `run_id` names one), else in the run.json of run `run_id`
    under runs/ (`find_run_dir`) (a run's own router is private, on a port of its own); else `connect`'s
    default, a shared router. Every endpoint is checked; ValueError says what is wrong."""
    if run_id is not None:
        check_run_id(run_id)
    if run_dir is not None:
        recorded_id, recorded = recorded_router(run_dir)
        run_id = run_id or recorded_id
        connect = connect if explicit else recorded
    elif not explicit and run_id is not None:
        found = find_run_dir(run_id)
        if found is not None:
            connect = recorded_router(found)[1]
    return check_endpoints(connect, "--connect"), run_id


def find_run_dir(run_id: str, root: Path | None = None) -> Path | None:
    """The directory of run `run_id` under runs/: runs/<run-id>, else the newest run.json one or
    two levels down that names it (`make run`'s runs/paper/C4 holds run paper-s0-C4)."""
    root = RUNS_ROOT if root is None else root
    if (root / run_id / RUN_FILE).is_file():
        return root / run_id
    matches = []
    for path in (*root.glob(f"*/{RUN_FILE}"), *root.glob(f"*/*/{RUN_FILE}")):
        try:
            if json.loads(path.read_text(encoding="utf-8")).get("run_id") == run_id:
                matches.append(path)
        except (OSError, ValueError, AttributeError):
            continue
    return max(matches, key=lambda p: p.stat().st_mtime).parent if matches else None


def _slots(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"local_llm.n_parallel must be a whole number >= 1, got {value!r}")
    return value


def _finished_records(run_dir: Path, identity: RunIdentity) -> int | None:
    """The record count when summary.json shows the run complete (K x N records), else None."""
    try:
        doc = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        summary = doc["configurations"][identity.config.config]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    records = summary.get("records") if isinstance(summary, dict) else None
    expected = identity.config.rounds * len(identity.config.robots)
    if isinstance(records, int) and records < expected:
        return None  # a partial summary (written at a stop): resumable
    return records if isinstance(records, int) else expected


def clear_previous_run(out_dir: Path) -> list[str]:
    """Remove what an earlier run left in `out_dir` that the new one would otherwise read or leave
    behind as if it were its own: the metrics store (whose rows would count as this run's), the
    exports and the checkpoints. Logs are overwritten service by service. Returns what was removed."""
    removed = []
    for name in (*EXPORT_FILES, EVALS_FILE, BOARD_VIEWS_FILE, *STORE_FILES, "checkpoints", ROS2_BAG_FILE):
        path = out_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        else:
            continue
        removed.append(name)
    return removed
