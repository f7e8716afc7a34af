"""The Python API over real processes: `crossllm.run(..., in_process=False)` runs the services,
the rule-based advisor and the advice timing included, to the same rows as in-process; and
`import crossllm` imports none of the API until a name of it is used."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import crossllm
from tests.helpers import REPO

ROW_COLUMNS_BUT_RUN_ID = slice(1, None)


def _rows(path: Path) -> list[list[str]]:
    return [line.split(",")[ROW_COLUMNS_BUT_RUN_ID] for line in path.read_text().splitlines()[1:]]


def test_a_distributed_rule_run_with_advice_timing_equals_the_in_process_one(tmp_path: Path) -> None:
    """C4-rule, K = 3, M = 1: the robot services ask the rule at policies 1 and 2 and keep at 3, the
    metrics service commits round 3 without a call row, and every row is the in-process run's."""
    settings = {"seed": 2, "rounds": 3, "max_ticks": 60, "overrides": {"refine_rounds": 1}}
    services = crossllm.run("C4-rule", in_process=False, out=tmp_path / "services", **settings)  # type: ignore[arg-type]
    local = crossllm.run("C4-rule", out=tmp_path / "local", **settings)  # type: ignore[arg-type]
    assert services.advisor == "rule-based (crossllm rule v1); refines after rounds 1..1, then keeps"
    assert sorted(services.llm_calls["round"].unique()) == [1, 2] and len(services.llm_calls) == 6
    assert services.summary == local.summary
    for name in ("records.csv", "ticks.csv"):
        assert _rows(services.path / name) == _rows(local.path / name), name
    assert services.config["provenance"]["robots"][0]["llm"] == {
        "backend": "rule",
        "advisor": "crossllm rule v1",
    }


def test_import_crossllm_imports_no_api_until_asked() -> None:
    code = (
        "import sys, crossllm; assert 'crossllm.api' not in sys.modules and 'pandas' not in sys.modules; "
        "assert callable(crossllm.run) and 'crossllm.api' in sys.modules; print(sorted(crossllm.__all__))"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "['RunResult', '__version__', 'configure', 'load', 'run', 'run_campaign']"
