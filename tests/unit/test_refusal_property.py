"""Random options and config files thrown at `crossllm run` and `crossllm campaign` (in this
process, click's CliRunner): every outcome is exit 0 (a valid draw ran, in process, tiny) or exit
2 (refused with a message), never a traceback. Every draw is `--in-process`, so no process or
socket is started, and every path stays under a temporary directory."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crossllm.cli import main

TINY = ["--in-process", "--rounds", "1", "--max-ticks", "3", "-q"]
FLOAT_KEYS = ("beta", "ucb_c", "gamma", "epsilon_decay", "board_delivery.loss")
"""Float factors whose any value keeps a run tiny (not llm.stub_latency_ms: a valid 1e9 sleeps)."""

numbers = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 2**63 - 1, 2**63, 2**64]),
)
words = st.text(min_size=0, max_size=70)
numeric_text = st.one_of(
    numbers.map(repr), numbers.map(str), words, st.sampled_from(["inf", "nan", "-inf", "1e999"])
)
endpoints = st.one_of(
    words,
    st.builds(
        lambda scheme, host, port: f"{scheme}/{host}:{port}",
        st.sampled_from(["tcp", "tls", "udp", "quic", "http", ""]),
        st.sampled_from(["127.0.0.1", "localhost", "[::1]", "", "bad host", "[zz]"]),
        st.one_of(st.integers(-5, 70000), words),
    ),
)


def _option(draw: st.DrawFn, out: Path) -> list[str]:
    kind = draw(st.sampled_from(["seed", "set", "run-id", "endpoint", "out", "config", "stub-faults"]))
    if kind == "seed":
        return ["--seed", draw(numeric_text)]
    if kind == "set":
        key = draw(st.one_of(st.sampled_from([*FLOAT_KEYS, "seed"]), words))
        return ["--set", f"{key}={draw(numeric_text)}"]
    if kind == "run-id":
        return ["--run-id", draw(st.one_of(words, st.from_regex(r"[A-Za-z0-9_.-]{1,70}", fullmatch=True)))]
    if kind == "endpoint":
        return ["--endpoint", draw(endpoints)]
    if kind == "out":  # inside the temporary directory, or a path that cannot be a run directory
        bad = st.sampled_from(["/proc/crossllm-x", "/proc", str(out / "afile"), str(out / "afile" / "sub")])
        good = st.from_regex(r"[a-z]{1,8}", fullmatch=True).map(lambda name: str(out / name))
        return ["--out", draw(st.one_of(bad, good))]
    if kind == "config":
        return [
            "--config",
            draw(st.one_of(st.sampled_from(["C1", "C3", "C1,C3", "all", "ablations"]), words)),
        ]
    return ["--stub-faults", draw(words)]


@st.composite
def run_argv(draw: st.DrawFn, out: Path) -> list[str]:
    extra = [arg for _ in range(draw(st.integers(1, 3))) for arg in _option(draw, out)]
    return ["run", *TINY, "--no-report", "--out", str(out / "run"), *extra]


json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), numbers, words),
    lambda inner: st.lists(inner, max_size=3),
    max_leaves=6,
)


@st.composite
def config_doc(draw: st.DrawFn) -> dict[str, Any]:
    keys = st.one_of(st.sampled_from([*FLOAT_KEYS, "seed", "config", "preset", "world", "roster"]), words)
    return draw(st.dictionaries(keys, json_values, max_size=4))


def _check(result: Any, argv: list[str]) -> None:
    if result.exit_code not in (0, 2) or (result.exception and not isinstance(result.exception, SystemExit)):
        raise AssertionError(f"crossllm {argv!r} -> exit {result.exit_code}: {result.output[-2000:]}") from (
            result.exception
        )
    if result.exit_code == 2:
        assert "Traceback" not in result.output
        assert "rror" in result.output, f"exit 2 with no message: {argv!r}: {result.output!r}"


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("fuzz")
    (base / "afile").write_text("not a directory")
    return base


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_run_options_exit_0_or_2(out: Path, data: st.DataObject) -> None:
    argv = data.draw(run_argv(out))
    if "all" in argv or "ablations" in argv:  # several configurations: keep each tiny but fewer draws
        argv = [a for a in argv if a not in ("all", "ablations")] + ["--config", "C3"]
    _check(CliRunner().invoke(main, argv), argv)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(doc=config_doc(), suffix=st.sampled_from([".json", ".toml"]))
def test_config_files_exit_0_or_2(out: Path, doc: dict[str, Any], suffix: str) -> None:
    path = out / f"cfg{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(doc, allow_nan=True))
    else:
        path.write_text("\n".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in doc.items()))
    argv = ["run", *TINY, "--no-report", "--out", str(out / "cfg-run"), "--config-file", str(path)]
    _check(CliRunner().invoke(main, argv), argv)


def _toml(value: Any) -> str:
    if value is None:
        return '""'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return json.dumps(value)


@st.composite
def campaign_argv(draw: st.DrawFn, out: Path) -> list[str]:
    seeds = draw(
        st.one_of(st.sampled_from(["0", "0-1", "3,1", "-1", "0-99999999999", "9223372036854775808"]), words)
    )
    argv = ["campaign", *TINY, "--config", "C3", "--seeds", seeds, "--out", str(out / "camp")]
    for _ in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from(["set", "variant", "name", "endpoint", "jobs"]))
        if kind == "set":
            argv += ["--set", f"{draw(st.sampled_from([*FLOAT_KEYS, 'seed']))}={draw(numeric_text)}"]
        elif kind == "variant":
            argv += ["--variant", f"{draw(words)}:{draw(st.sampled_from(FLOAT_KEYS))}={draw(numeric_text)}"]
        elif kind == "name":
            argv += ["--name", draw(st.one_of(words, st.just("x" * 60)))]
        elif kind == "endpoint":
            argv += ["--endpoint", draw(endpoints)]
        else:
            argv += ["--jobs", draw(numeric_text)]
    # a valid grid runs its first cell only (no pool, no report): cheap
    return [*argv, "--cell-index", "0"] if draw(st.booleans()) else [*argv, "--emit", "k8s-job"]


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_campaign_options_exit_0_or_2(out: Path, data: st.DataObject) -> None:
    argv = data.draw(campaign_argv(out))
    _check(CliRunner().invoke(main, argv), argv)
