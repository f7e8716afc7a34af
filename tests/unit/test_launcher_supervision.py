"""The launcher's pieces that start no process: the restart backoff, exit descriptions, the
deadline sized from the run, the run identity file, the topology and the robots' slots.

Supervision with real child processes (restarts, exit 2 and 3, the end of a run, deadlines,
signals, the services' environment) is in tests/integration/test_launcher_restarts.py."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import click
import pytest

from crossllm.launch import ResumeError, SecureProfileError, launch_distributed
from crossllm.launch.deadline import llm_call_bound_s, run_deadline_s
from crossllm.launch.processes import RestartPolicy, describe_exit
from crossllm.launch.run_identity import (
    LocalLlmRecord,
    RunIdentity,
    clear_previous_run,
    read_run_identity,
    write_run_identity,
)
from crossllm.launch.topology import topology
from services.bus import BusError
from services.local_model import moved_local_endpoint
from services.robot import parse_slots, several
from services.run_dir import resolved_config_dict
from shared.config import ExperimentConfig, LlmEndpoint, generated_roster, resolve_config


def test_backoff_doubles_from_half_a_second_to_eight() -> None:
    assert [RestartPolicy().backoff_s(n) for n in range(1, 8)] == [0.5, 1, 2, 4, 8, 8, 8]


def test_describe_exit_names_the_signal() -> None:
    assert describe_exit(1) == "code 1"
    assert describe_exit(-9) == "code -9 (SIGKILL)"


# ---------------------------------------------------------------- the deadline sized from the run


def test_run_deadline_with_the_stub() -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 40)])
    assert run_deadline_s(cfg) == 120 + 3 * (40 * 0.5 + 120) + 120


def test_run_deadline_with_a_remote_llm_adds_its_worst_call() -> None:
    endpoint = {"base_url": "http://127.0.0.1:1/v1", "timeout_s": 10.0, "max_retries": 2, "backoff_s": 1.0}
    cfg = resolve_config("C4", overrides=[("rounds", 2), ("max_ticks", 100), ("llm.backend", "http"),
                                          ("llm.endpoint", endpoint)])  # fmt: skip
    call = llm_call_bound_s(LlmEndpoint.model_validate(endpoint))
    assert call == 10 * 3 + 1 + 2
    assert run_deadline_s(cfg) == 120 + 2 * (100 * 0.5 + 120 + call) + 120


# ---------------------------------------------------------------- run.json and --resume


def test_run_identity_round_trips(tmp_path: Path) -> None:
    cfg = resolve_config("C2", overrides=[("rounds", 4), ("seed", 7)])
    write_run_identity(tmp_path, RunIdentity("t-7", cfg, "2025-01-01T00:00:00+00:00"))
    doc = json.loads((tmp_path / "run.json").read_text())
    assert doc["run_id"] == "t-7" and doc["config"] == resolved_config_dict(cfg)
    identity = read_run_identity(tmp_path)
    assert identity.run_id == "t-7" and identity.config.robots == cfg.robots
    assert resolved_config_dict(identity.config) == resolved_config_dict(cfg)


def test_resume_needs_a_run_json(tmp_path: Path) -> None:
    with pytest.raises(ResumeError, match=r"no run\.json there"):
        read_run_identity(tmp_path)
    with pytest.raises(ResumeError, match="no such directory"):
        read_run_identity(tmp_path / "missing")
    (tmp_path / "run.json").write_text("{not json")
    with pytest.raises(ResumeError, match="is not a run identity file"):
        read_run_identity(tmp_path)


def test_resume_points_at_the_runs_of_a_several_config_directory(tmp_path: Path) -> None:
    cfg = resolve_config("C1")
    write_run_identity(tmp_path / "C1", RunIdentity("t-C1", cfg, "now"))
    with pytest.raises(ResumeError, match="its sub-directories C1 have one"):
        read_run_identity(tmp_path)


def test_a_finished_run_is_not_resumable_but_a_partial_summary_is(tmp_path: Path) -> None:
    cfg = resolve_config("C4", overrides=[("rounds", 2)])
    write_run_identity(tmp_path, RunIdentity("t-done", cfg, "now"))
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"run_id": "t-done", "configurations": {"C4": {"records": 3}}}))
    assert read_run_identity(tmp_path).run_id == "t-done"  # 3 of 2 x 3 records: stopped mid-run
    summary.write_text(json.dumps({"run_id": "t-done", "configurations": {"C4": {"records": 6}}}))
    with pytest.raises(ResumeError, match=r"run t-done already finished .*6 records"):
        read_run_identity(tmp_path)


def test_resume_refuses_another_runs_directory(tmp_path: Path) -> None:
    cfg = resolve_config("C4")
    write_run_identity(tmp_path, RunIdentity("t-a", cfg, "now"))
    with pytest.raises(ResumeError, match="belongs to run t-a, not t-b"):
        launch_distributed(cfg, "t-b", tmp_path, "tcp/127.0.0.1:1", resume=True)


def test_resume_refuses_another_configuration(tmp_path: Path) -> None:
    write_run_identity(tmp_path, RunIdentity("t-a", resolve_config("C4"), "now"))
    with pytest.raises(ResumeError, match="was started with another configuration"):
        launch_distributed(resolve_config("C3"), "t-a", tmp_path, "tcp/127.0.0.1:1", resume=True)


# ---------------------------------------------------------------- resuming a --llm local run

OLD_URL, NEW_URL = "http://127.0.0.1:47151/v1", "http://127.0.0.1:40002/v1"


def local_cfg(url: str, *more: tuple[str, object]) -> ExperimentConfig:
    endpoint = {"base_url": url, "response_format": "json_schema", "timeout_s": 600.0, "max_tokens": 300}
    return resolve_config("C4", overrides=[("llm.backend", "http"), ("llm.endpoint", endpoint), *more])


def test_run_json_keeps_the_local_llm_server_of_a_run(tmp_path: Path) -> None:
    cfg = local_cfg(OLD_URL)
    write_run_identity(tmp_path, RunIdentity("t-l", cfg, "now", local_llm=LocalLlmRecord(OLD_URL, 3)))
    doc = json.loads((tmp_path / "run.json").read_text())
    assert doc["local_llm"] == {"base_url": "http://127.0.0.1:47151/v1", "n_parallel": 3}
    assert read_run_identity(tmp_path).local_llm == LocalLlmRecord("http://127.0.0.1:47151/v1", 3)
    write_run_identity(tmp_path, RunIdentity("t-l", cfg, "now"))  # any other run: no such key
    assert "local_llm" not in json.loads((tmp_path / "run.json").read_text())
    assert read_run_identity(tmp_path).local_llm is None


@pytest.mark.parametrize("slots", [0, "3", True, None, 2.0])
def test_a_run_json_with_a_bad_slot_count_is_refused(tmp_path: Path, slots: object) -> None:
    write_run_identity(tmp_path, RunIdentity("t-l", local_cfg(OLD_URL), "now"))
    doc = json.loads((tmp_path / "run.json").read_text())
    doc["local_llm"] = {"base_url": OLD_URL, "n_parallel": slots}
    (tmp_path / "run.json").write_text(json.dumps(doc))
    with pytest.raises(ResumeError, match=r"not a run identity file: local_llm\.n_parallel must be"):
        read_run_identity(tmp_path)


def test_the_endpoint_moves_to_the_new_server_and_nothing_else_changes() -> None:
    cfg = local_cfg(OLD_URL, ("rounds", 7))
    moved = moved_local_endpoint(cfg, OLD_URL, NEW_URL)
    assert moved.llm.endpoint is not None and moved.llm.endpoint.base_url == "http://127.0.0.1:40002/v1"
    expected = resolved_config_dict(cfg)
    expected["llm"]["endpoint"]["base_url"] = "http://127.0.0.1:40002/v1"
    assert resolved_config_dict(moved) == expected
    assert moved_local_endpoint(cfg, "http://127.0.0.1:1/v1", NEW_URL) is cfg  # not that server's
    stub = resolve_config("C4")
    assert moved_local_endpoint(stub, OLD_URL, NEW_URL) is stub  # no endpoint at all


def test_resuming_a_local_llm_run_needs_its_new_server_and_the_same_configuration(tmp_path: Path) -> None:
    write_run_identity(
        tmp_path, RunIdentity("t-l", local_cfg(OLD_URL), "now", local_llm=LocalLlmRecord(OLD_URL, 3))
    )
    with pytest.raises(
        ResumeError, match=r"talks to a local LLM server that is gone \(http://127\.0\.0\.1:47151/v1"
    ):
        launch_distributed(local_cfg(OLD_URL), "t-l", tmp_path, "tcp/127.0.0.1:1", resume=True)
    new = LocalLlmRecord(NEW_URL, 3)
    with pytest.raises(ResumeError, match="was started with another configuration"):  # not moved
        launch_distributed(local_cfg(OLD_URL), "t-l", tmp_path, "tcp/127.0.0.1:1", resume=True, local_llm=new)
    with pytest.raises(ResumeError, match="was started with another configuration"):  # moved, and more
        launch_distributed(
            local_cfg(NEW_URL, ("rounds", 29)), "t-l", tmp_path, "tcp/127.0.0.1:1", resume=True, local_llm=new
        )
    assert "local_llm" in json.loads((tmp_path / "run.json").read_text())  # a refusal rewrites nothing


# ---------------------------------------------------------------- several robots per process


def _robot_specs(robots: int, per_process: int) -> list[tuple[str, str | None, str | None]]:
    roster = [slot.model_dump(mode="json") for slot in generated_roster(robots)]
    cfg = resolve_config("C4", overrides=[("roster", roster)])
    specs = topology(cfg, "t-g", Path("w.json"), Path("out"), "tcp/127.0.0.1:1", None,
                     robots_per_process=per_process)  # fmt: skip
    return [(s.name, s.env.get("ROBOT_SLOT"), s.env.get("ROBOT_SLOTS")) for s in specs if s.args == ["robot"]]


def test_robots_are_grouped_into_processes_of_consecutive_slots() -> None:
    assert _robot_specs(3, 1) == [("robot-r1", "0", None), ("robot-r2", "1", None), ("robot-r3", "2", None)]
    assert _robot_specs(5, 2) == [
        ("robots-r1-r2", None, "0,1"), ("robots-r3-r4", None, "2,3"), ("robots-r5", None, "4"),
    ]  # fmt: skip
    assert _robot_specs(3, 8) == [("robots-r1-r3", None, "0,1,2")]


def test_grouping_is_refused_under_a_secure_profile_and_below_one(tmp_path: Path) -> None:
    cfg = resolve_config("C4")
    with pytest.raises(SecureProfileError, match="one robot per process"):
        topology(cfg, "t", Path("w"), Path("o"), "tls/127.0.0.1:1", None, tmp_path, robots_per_process=2)
    with pytest.raises(ValueError, match="robots per process must be >= 1, got 0"):
        topology(cfg, "t", Path("w"), Path("o"), "tcp/127.0.0.1:1", None, robots_per_process=0)


def test_the_recorder_starts_first_and_never_overwrites_a_recording(tmp_path: Path) -> None:
    cfg = resolve_config("C4")
    specs = topology(cfg, "t-r", Path("w"), tmp_path, "tcp/127.0.0.1:1", None, record=True)
    assert [s.name for s in specs[:4]] == ["recorder", "board", "metrics", "world"]
    assert specs[0].args == ["recorder"] and specs[0].env["CROSSLLM_RUN_ID"] == "t-r"
    assert specs[0].env["CROSSLLM_RECORD_FILE"] == str(tmp_path / "recording.mcap")
    (tmp_path / "recording.mcap").write_bytes(b"first")  # a resumed run records beside it
    (tmp_path / "recording.2.mcap").write_bytes(b"second")
    again = topology(cfg, "t-r", Path("w"), tmp_path, "tcp/127.0.0.1:1", None, record=True)[0]
    assert again.env["CROSSLLM_RECORD_FILE"] == str(tmp_path / "recording.3.mcap")
    plain = topology(cfg, "t-r", Path("w"), tmp_path, "tcp/127.0.0.1:1", None)
    assert "recorder" not in [s.name for s in plain]
    assert clear_previous_run(tmp_path) == ["recording.2.mcap", "recording.mcap"]  # a fresh run's start
    assert not list(tmp_path.glob("*.mcap"))


@pytest.mark.parametrize(
    ("text", "slots"), [("0", (0,)), ("0,1,2", (0, 1, 2)), (" 3, 1 ", (3, 1)), ("10,2", (10, 2))]
)
def test_the_slots_of_a_robot_process(text: str, slots: tuple[int, ...]) -> None:
    assert parse_slots(text) == slots


@pytest.mark.parametrize(
    ("text", "why"),
    [("", "not a comma-separated list"), ("1,,2", "not a comma-separated"), ("a", "not a comma"),
     ("-1", "not a comma"), ("\u00b2", "not a comma"), ("1,1", "names a slot twice")],
)  # fmt: skip
def test_bad_slots_are_refused_with_the_reason(text: str, why: str) -> None:
    with pytest.raises(click.BadParameter, match=why):
        parse_slots(text)


def test_several_robots_give_the_process_one_exit_code() -> None:
    async def code(value: int, after_s: float = 0.0) -> int:
        await asyncio.sleep(after_s)
        return value

    async def boom() -> int:
        await asyncio.sleep(0.01)
        raise BusError("robot r2: no slot assignment")

    stopped = 3
    assert asyncio.run(several([code(0), code(0)])) == 0
    assert asyncio.run(several([code(0), code(stopped)])) == stopped
    assert asyncio.run(several([code(stopped), code(1), code(0)])) == 1
    sleeper = code(0, after_s=60)
    started = time.monotonic()
    with pytest.raises(BusError, match="robot r2"):
        asyncio.run(several([sleeper, boom()]))
    assert time.monotonic() - started < 10  # the other robot was cancelled, not waited for
