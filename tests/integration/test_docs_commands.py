"""Commands the documentation shows that no other test runs as a command: run here, as written,
from a scratch directory (budgets made small where the page's example runs the paper's size).

`tests/contract/test_docs.py` finds each page's commands in these literals (and `make T` targets
in the `recipe("make T")` calls, which run the Makefile's own recipe line).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from tests.helpers import REPO

RunIds = Callable[[str], str]
VARIANT_TOML = """\
preset = "C4"            # start from C4's factors
config = "C4-no-board"   # label written into the exports
board = false
rounds = 30

[[roster]]
robot_id = "r1"
start = [49, 40]
model = "Llama-3.3-70B-Instruct"
"""  # docs/configurations.md's config file


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def argv(line: str) -> list[str]:
    """A documented command line as an argv: `crossllm` and `python` are this interpreter's."""
    tokens = shlex.split(line)
    if tokens[0] == "crossllm":
        return [sys.executable, "-m", "crossllm", *tokens[1:]]
    if tokens[0] == "python":
        return [sys.executable, *tokens[1:]]
    raise AssertionError(f"not a crossllm or python command: {line}")


def run(cwd: Path, line: str, *extra: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(
        [*argv(line), *extra], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, f"{line} {' '.join(extra)}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


def recipe(command: str, **variables: str) -> list[str]:
    """`make T`'s recipe line from the Makefile, its variables resolved (defaults from `NAME ?= v`)."""
    target = command.removeprefix("make ")
    text = (REPO / "Makefile").read_text(encoding="utf-8").replace("\\\n", " ")
    defaults = dict(re.findall(r"^([A-Z_]+) \?= ?(.*)$", text, flags=re.M))
    body = re.search(rf"^{re.escape(target)}:[^\n]*\n((?:\t[^\n]*\n)+)", text, flags=re.M)
    assert body, f"the Makefile has no recipe for {target}"
    (line,) = [ln.strip() for ln in body[1].splitlines() if ln.strip()]
    line = line.replace("$(PY)", "python").replace("$(VENV)/bin/crossllm", "crossllm")
    line = re.sub(r"\$\(([A-Z_]+)\)", lambda m: variables.get(m[1], defaults.get(m[1], "")), line)
    return argv(line)


def test_presets_and_resolved_configs(tmp_path: Path) -> None:
    assert "C4-no-board" in run(tmp_path, "crossllm presets").stdout
    torus = run(tmp_path, "crossllm config --config C2 --set world.topology=torus").stdout
    assert "torus" in torus
    both = run(tmp_path, "crossllm config --config C4 --set ucb_c=2.8 --set world.topology=torus").stdout
    assert "2.8" in both and "torus" in both


def test_a_run_its_report_its_replay_and_the_oracle(tmp_path: Path) -> None:
    line = "crossllm run --config C1,C4 --rounds 2 --max-ticks 200 --seed 7 --in-process --out runs/paper"
    run(tmp_path, line)
    assert all((tmp_path / "runs/paper" / c / "records.csv").is_file() for c in ("C1", "C4"))
    run(tmp_path, "crossllm report runs/paper/C1 runs/paper/C4 --out runs/paper/report-c1-c4")
    assert "Table II" in (tmp_path / "runs/paper/report-c1-c4/report.md").read_text(encoding="utf-8")
    run(tmp_path, "crossllm run --replay-llm runs/paper/C4 --out runs/replayed")
    replayed = tmp_path / "runs/replayed"
    records = next(replayed.rglob("records.csv"))
    assert records.read_bytes() == (tmp_path / "runs/paper/C4/records.csv").read_bytes()
    run(tmp_path, "python -m tests.oracle runs/paper/C4")


def test_a_config_file_with_stub_faults(tmp_path: Path) -> None:
    (tmp_path / "my-variant.toml").write_text(VARIANT_TOML)
    line = "crossllm run --config-file my-variant.toml --stub-faults garbage=0.1,python_dict=0.1"
    run(tmp_path, line, "--rounds", "3", "--in-process", "--out", "runs/variant")
    calls = next((tmp_path / "runs/variant").rglob("llm_calls.jsonl")).read_text(encoding="utf-8")
    assert len(calls.splitlines()) == 3  # one robot, three boundaries


def test_campaigns_with_a_variant_and_with_assignments(tmp_path: Path) -> None:
    run(
        tmp_path,
        "crossllm campaign --config C4 --seeds 0-1 --variant c2.8:ucb_c=2.8 --out runs/ucb",
        *("--rounds", "2", "--max-ticks", "100", "--in-process", "--jobs", "1"),
    )
    assert (tmp_path / "runs/ucb/campaign.md").is_file()
    line = "crossllm campaign --config C4 --seeds 0-4 --assignments all --in-process --out runs/assign"
    run(tmp_path, line.replace("0-4", "0"), "--rounds", "2", "--max-ticks", "100", "--jobs", "1")
    assert "C4-a210" in (tmp_path / "runs/assign/campaign.md").read_text(encoding="utf-8")


def test_many_robots_per_process_watched_from_outside(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    run_id = unique_run_id("docs-rpp")
    watcher = subprocess.Popen(
        [*argv(f"crossllm watch --run-id {run_id}"), "--connect", zenoh_router],
        cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = "crossllm run --config C4 --robots 8 --robots-per-process 4"
        extra = ("--rounds", "1", "--max-ticks", "50", "--endpoint", zenoh_router, "--run-id", run_id)
        run(tmp_path, line, *extra, "--out", "runs/rpp", "--quiet")
        out, err = watcher.communicate(timeout=120)
    finally:
        watcher.kill()
        watcher.wait()
    assert watcher.returncode == 0, err
    assert f"[{run_id}]" in out and "done" in out
    logs = sorted(p.name for p in (tmp_path / "runs/rpp/logs").glob("robot*.log"))
    assert len(logs) == 2, f"8 robots, 4 to a process: two robot processes, not {logs}"


def test_make_llm_faults_recipe_on_a_small_budget(tmp_path: Path) -> None:
    done = subprocess.run(
        recipe("make llm-faults", LLM_FAULTS="20"), cwd=tmp_path, env=_env(), capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert (tmp_path / "runs/llm-faults-s0").is_dir()


def test_make_chaos_recipe_with_one_fault(tmp_path: Path) -> None:
    chaos = recipe("make chaos", FAULTS="1")
    done = subprocess.run(chaos, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert (tmp_path / "runs/nemesis-s0").is_dir()


def test_a_secure_run_watched_as_the_launcher(tmp_path: Path, unique_run_id: RunIds) -> None:
    from crossllm import secure
    from tests.integration.test_secure import secure_router

    run_id = unique_run_id("docs-secure")
    # what `crossllm secure init secure/ --robots 3` writes (tests/unit/test_secure.py runs that)
    profile = secure.init_profile(tmp_path / "secure", robots=3)
    env = {k: v for k, v in _env().items() if k not in ("CROSSLLM_SECURE_DIR", "CROSSLLM_IDENTITY")}
    with secure_router(profile, tmp_path / "router.log") as router:
        watch = f"crossllm watch --run-id {run_id} --secure secure/ --connect {router.endpoint}"
        watcher = subprocess.Popen(
            argv(watch), cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            done = subprocess.run(
                [*argv("crossllm run --config C4 --secure secure/"), "--rounds", "1", "--max-ticks", "30",
                 "--endpoint", router.endpoint, "--run-id", run_id, "--out", "runs/secure", "--quiet"],
                cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
            )  # fmt: skip
            out, err = watcher.communicate(timeout=120)
        finally:
            watcher.kill()
            watcher.wait()
    assert done.returncode == 0, done.stderr[-3000:]
    assert watcher.returncode == 0, err
    assert f"[{run_id}]" in out and "done" in out
    assert (tmp_path / "runs/secure/records.csv").is_file()
