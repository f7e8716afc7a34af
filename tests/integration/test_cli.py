"""The command line as a user meets it: clear errors (what and where, exit 2), presets, config."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from crossllm.launch import SERVICE_MODULES
from tests.helpers import REPO, ready_info
from tests.helpers import run_cli as crossllm


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", "--rounds", "0"], "--rounds"),
        (["run", "--config", "C9"], "unknown configuration 'C9'"),
        (["run", "--set", "rounds"], "must look like key=value"),
        (["run", "--set", "gamma=7", "--in-process"], "gamma: Input should be less than or equal to 1"),
        (["run", "--set", "warp_drive=1", "--in-process"], "warp_drive: Extra inputs are not permitted"),
        (["run", "--set", "goal=[99,0]", "--in-process"], "goal [99, 0] lies outside the world"),
        (
            ["run", "--set", "world.max=45", "--in-process"],  # r1 starts at (49, 40)
            "the paper's roster (no roster given), robot 0 (r1): start [49.0, 40.0] lies outside the world",
        ),
        (
            ["run", "--set", "goal=[-29,40]", "--in-process"],  # r2 starts at (-29, 40)
            "robot 1 (r2): start [-29.0, 40.0] is on the goal patch",
        ),
        (["run", "--robots", "0"], "--robots"),
        (["run", "--stub-faults", "garbage=2", "--in-process"], "garbage"),
        (["config", "--set", "llm.backend=http"], "have no endpoint"),
        (["run", "--robots-per-process", "0"], "--robots-per-process"),
        (["run", "--robots-per-process", "2", "--in-process"], "--in-process runs none"),
        (["run", "--robots-per-process", "2", "--secure", "."], "drop --robots-per-process"),
    ],
)
def test_bad_arguments_are_rejected_with_what_and_where(args: list[str], message: str) -> None:
    result = crossllm(*args)
    assert result.returncode == 2, result.stdout + result.stderr
    assert message in result.stderr, result.stderr


@pytest.mark.parametrize(
    ("text", "suffix", "message"),
    [
        ("rounds = [", ".toml", "not valid toml"),
        (
            '[[roster]]\nrobot_id = "a"\nstart = [60, 0]\nmodel = "m"\n',
            ".toml",
            "roster[0] (a): start [60.0, 0.0] lies outside",
        ),
        ('[[roster]]\nrobot_id = "a"\nstart = [10, -5]\nmodel = "m"\n', ".toml", "is on the goal patch"),
        ("roster = []\n", ".toml", "roster is empty (N = 0)"),
        ('{"rounds": "many"}', ".json", "rounds: Input should be a valid integer"),
        ('[[roster]]\nrobot_id = "a/b"\nstart = [0, 0]\nmodel = "m"\n', ".toml", "roster.0.robot_id"),
    ],
)
def test_bad_config_files_name_the_file_and_the_field(
    tmp_path: Path, text: str, suffix: str, message: str
) -> None:
    path = tmp_path / f"variant{suffix}"
    path.write_text(text)
    result = crossllm("config", "--config-file", str(path))
    assert result.returncode == 2
    assert str(path) in result.stderr and message in result.stderr, result.stderr


def test_a_missing_config_file_is_an_error() -> None:
    result = crossllm("config", "--config-file", "/nonexistent/x.toml")
    assert result.returncode == 2 and "cannot read it" in result.stderr


def test_config_resolves_presets_files_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "v.toml"
    path.write_text('preset = "C2"\nconfig = "C2-torus"\nrounds = 7\n[world]\ntopology = "torus"\n')
    result = crossllm("config", "--config-file", str(path), "--set", "ucb_c=2.8")
    assert result.returncode == 0, result.stderr
    cfg = json.loads(result.stdout)
    assert (cfg["config"], cfg["controller"], cfg["rounds"], cfg["ucb_c"]) == ("C2-torus", "dqn", 7, 2.8)
    assert cfg["world"]["topology"] == "torus" and len(cfg["roster"]) == 3


def test_presets_lists_every_preset() -> None:
    result = crossllm("presets")
    names = [line.split(":")[0] for line in result.stdout.splitlines()]
    assert {"C1", "C2", "C3", "C4", "RL-only", "LLM-per-tick", "C4-no-board"} <= set(names)


def test_serve_runs_the_module_of_each_role() -> None:
    listing = crossllm("serve", "--help")
    assert listing.returncode == 0
    for role, module in [("world", "services.world"), ("llm-stub", "services.llm_stub")]:
        assert f"{role}" in listing.stdout and f"python -m {module}" in listing.stdout
    board = crossllm("serve", "board", "--help")  # the service's own flags, from its own module
    assert board.returncode == 0
    assert "Usage: python -m services.board" in board.stdout and "CROSSLLM_RUN_ID" in board.stdout
    missing = crossllm("serve")
    assert missing.returncode == 2 and "Roles:" in missing.stdout
    unknown = crossllm("serve", "warp-core")
    assert unknown.returncode == 2
    assert "no service 'warp-core': choose one of board, keygen, llm-stub, local-llm" in unknown.stderr
    no_run_id = crossllm("serve", "metrics", "--out", "/tmp/unused")
    assert no_run_id.returncode == 2 and "--run-id" in no_run_id.stderr


@pytest.mark.parametrize("role", sorted(SERVICE_MODULES))
def test_serve_role_help_exits_0_and_shows_only_dashed_options(role: str) -> None:
    """`crossllm serve ROLE --help` is the service's own click help (it replaces the process)."""
    result = crossllm("serve", role, "--help")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"Usage: python -m {SERVICE_MODULES[role]} [OPTIONS]")
    flags = re.findall(r"(?<![\w-])--[A-Za-z0-9][\w-]*", result.stdout)
    assert "--help" in flags and [f for f in flags if "_" in f] == []


def test_serve_llm_stub_takes_its_options_and_its_variables(tmp_path: Path) -> None:
    """`crossllm serve llm-stub --port N` (docs/llms.md) serves; a STUB_* variable still configures
    what no option overrides (compose and Kubernetes set only those)."""
    ready = tmp_path / "ready.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith("STUB_")}
    env |= {"CROSSLLM_READY_FILE": str(ready), "STUB_MODELS": "m-one,m-two", "STUB_PORT": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "crossllm", "serve", "llm-stub", "--port", "0", "--strict-models"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        url = str(ready_info(ready, proc, "crossllm serve llm-stub")["url"])
        assert not url.endswith(":1/v1")  # --port 0 won over STUB_PORT=1
        models = httpx.get(f"{url}/models", timeout=10).json()
        assert [m["id"] for m in models["data"]] == ["m-one", "m-two"]
        body = {"model": "other", "messages": [{"role": "user", "content": "hi"}]}
        assert httpx.post(f"{url}/chat/completions", json=body, timeout=10).status_code == 404  # strict
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        assert proc.stderr is not None
        proc.stderr.close()
