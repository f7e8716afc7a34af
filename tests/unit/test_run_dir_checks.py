"""Issue #21 items 2, 6, 7 in pure code: the run directory's lock, the checks that refuse a bad
argument before anything starts (endpoints, run ids, seeds, non-finite factors, out paths, campaign
seeds), and where `watch`/`view`/`stop` connect (a run's own router, recorded in run.json)."""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path

import pytest

from crossllm.campaign.spec import MAX_CAMPAIGN_SEEDS, parse_seeds
from crossllm.cli.options import check_out_dir
from crossllm.launch import run_lock
from crossllm.launch.run_identity import RUN_FILE, check_run_id, recorded_router, run_connect
from crossllm.launch.run_lock import LOCK_FILE, RunDirBusy, check_free, owning
from services.bus.endpoint import check_endpoint, check_endpoints
from shared.config import MAX_SEED, ConfigError, load_config_file, parse_override, resolve_config


# -- the lock -----------------------------------------------------------------------------------
def test_a_held_directory_refuses_a_second_owner_naming_pid_and_start(tmp_path: Path) -> None:
    with owning(tmp_path / "run"):
        doc = json.loads((tmp_path / "run" / LOCK_FILE).read_text())
        assert doc["pid"] == os.getpid() and doc["started"].endswith("+00:00")
        # another open file description of the same file: what another process would hold
        with pytest.raises(RunDirBusy) as caught:
            run_lock._acquire(tmp_path / "run")
        assert f"pid {os.getpid()}, started {doc['started']}" in str(caught.value)
        assert str(tmp_path / "run") in str(caught.value)
        with pytest.raises(RunDirBusy):
            _probe(tmp_path / "run")


def _probe(run_dir: Path) -> None:
    """check_free as another process sees it (this process's own holds are skipped by design)."""
    held = run_lock._held.pop(Path(os.path.abspath(run_dir)))
    try:
        check_free(run_dir)
    finally:
        run_lock._held[Path(os.path.abspath(run_dir))] = held


def test_the_lock_is_reentrant_in_one_process_and_free_after(tmp_path: Path) -> None:
    with owning(tmp_path):
        with owning(tmp_path):  # the CLI's hold, then the launcher's: counted, not re-locked
            pass
        with pytest.raises(RunDirBusy):
            run_lock._acquire(tmp_path)  # still held after the inner exit
    fd = run_lock._acquire(tmp_path)  # released: a new owner takes it (the file stays)
    os.close(fd)
    assert (tmp_path / LOCK_FILE).is_file()
    check_free(tmp_path)
    check_free(tmp_path / "never-made")


def test_the_lock_descriptor_is_not_inherited(tmp_path: Path) -> None:
    with owning(tmp_path):
        fd, _ = run_lock._held[Path(os.path.abspath(tmp_path))]
        assert not os.get_inheritable(fd)


# -- endpoints -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text", ["tcp/127.0.0.1:7447", "tls/localhost:7447", "udp/10.0.0.1:1", "quic/router.example:65535",
             "tcp/[::1]:7447", "tcp/127.0.0.1:7447#iface=lo"],
)  # fmt: skip
def test_endpoints_zenoh_takes_pass(text: str) -> None:
    assert check_endpoint(text, "--connect") == text


@pytest.mark.parametrize(
    ("text", "why"),
    [("garbage", "SCHEME/HOST:PORT"), ("tcp/127.0.0.1:99999", "port 99999 is outside 1-65535"),
     ("tcp/127.0.0.1:0", "port 0 is outside 1-65535"), ("http/127.0.0.1:80", "SCHEME/HOST:PORT"),
     ("tcp/127.0.0.1", "HOST:PORT"), ("tcp/:7447", "HOST:PORT"), ("tcp/h:port", "'port' is not a number"),
     ("tcp/bad host:7447", "not a host name"), ("tcp/[::zz]:7447", "not an IPv6"),
     ("tcp/h:-1", "not a number")],
)  # fmt: skip
def test_bad_endpoints_are_refused_saying_why(text: str, why: str) -> None:
    with pytest.raises(ValueError, match="--connect") as caught:
        check_endpoint(text, "--connect")
    assert why in str(caught.value)


def test_port_zero_only_where_a_router_is_started() -> None:
    assert check_endpoint("tcp/127.0.0.1:0", "--endpoint", any_port=True) == "tcp/127.0.0.1:0"
    assert check_endpoints(" tcp/a:1, tcp/b:2 ,", "--connect") == ["tcp/a:1", "tcp/b:2"]
    with pytest.raises(ValueError, match="no endpoint"):
        check_endpoints(" , ", "--connect")


# -- run ids, seeds, factors, paths --------------------------------------------------------------
@pytest.mark.parametrize("bad", ["../../x", "a/b*c", "..", ".", "", "x" * 65, "a b", "a\n"])
def test_unsafe_run_ids_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="run id"):
        check_run_id(bad)


def test_safe_run_ids_pass() -> None:
    assert check_run_id("paper-s0.v2_x") == "paper-s0.v2_x"
    assert check_run_id("x" * 64) == "x" * 64


def test_seeds_are_0_to_2_63_minus_1() -> None:
    assert resolve_config(overrides=[("seed", MAX_SEED)]).seed == 9223372036854775807
    for bad in (-1, MAX_SEED + 1):
        with pytest.raises(ConfigError, match="seed"):
            resolve_config(overrides=[("seed", bad)])


@pytest.mark.parametrize("key", ["beta", "ucb_c", "llm.stub_latency_ms", "board_delivery.tick_noise"])
@pytest.mark.parametrize("value", ["inf", "-inf", "nan", float("inf"), float("nan")])
def test_non_finite_factors_are_refused(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match="finite number"):
        resolve_config(overrides=[(key, value)])


def test_non_finite_numbers_in_a_config_file_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text('{"roster": [{"robot_id": "r1", "start": [NaN, 0], "model": "Phi-4"}]}')
    from shared.config import load_config_file

    with pytest.raises(ConfigError, match=r"roster\.0\.start\.0: Input should be a finite number"):
        resolve_config(file_values=load_config_file(path), where=f"config file {path}")


def test_campaign_seeds_are_bounded() -> None:
    assert parse_seeds("0-2,9223372036854775807") == [0, 1, 2, MAX_SEED]
    with pytest.raises(ValueError, match=r"at most 2\^63 - 1"):
        parse_seeds("9223372036854775808")
    with pytest.raises(ValueError, match=f"more than {MAX_CAMPAIGN_SEEDS} seeds"):
        parse_seeds("0-99999999999")  # refused before a list of 10^11 seeds is built


def test_out_dirs_must_be_creatable(tmp_path: Path) -> None:
    afile = tmp_path / "file"
    afile.write_text("x")
    assert check_out_dir(tmp_path / "new" / "deeper", "--out") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checked, not created
    with pytest.raises(ValueError, match="is not a directory"):
        check_out_dir(afile / "sub", "--out")
    with pytest.raises(ValueError, match="cannot create a directory in /proc"):
        check_out_dir(Path("/proc/crossllm-nope"), "--out")


# -- where watch / view / stop connect ---------------------------------------------------------
def _run_json(run_dir: Path, **doc: object) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / RUN_FILE).write_text(json.dumps(doc))
    return run_dir


def test_a_run_dir_names_the_run_and_its_own_router(tmp_path: Path) -> None:
    run_dir = _run_json(tmp_path / "r", run_id="r-1", endpoint="tcp/127.0.0.1:40001", config={})
    assert recorded_router(run_dir) == ("r-1", "tcp/127.0.0.1:40001")
    assert run_connect("tcp/127.0.0.1:7447", False, run_dir, None) == (["tcp/127.0.0.1:40001"], "r-1")
    # an explicit --connect wins over the record; an explicit --run-id over the recorded one
    assert run_connect("tcp/10.0.0.2:7447", True, run_dir, "other") == (["tcp/10.0.0.2:7447"], "other")


def test_a_run_id_finds_runs_slash_id(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    _run_json(tmp_path / "runs" / "mine", run_id="mine", endpoint="tcp/127.0.0.1:40002")
    assert run_connect("tcp/127.0.0.1:7447", False, None, "mine") == (["tcp/127.0.0.1:40002"], "mine")
    # no such run directory: the shared default, as before
    assert run_connect("tcp/127.0.0.1:7447", False, None, "elsewhere") == (
        ["tcp/127.0.0.1:7447"],
        "elsewhere",
    )
    with pytest.raises(ValueError, match="run id"):
        run_connect("tcp/127.0.0.1:7447", False, None, "../mine")


def test_a_run_dir_without_a_router_says_so(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such file"):
        recorded_router(tmp_path)
    _run_json(tmp_path / "C1", run_id="x-C1", endpoint="tcp/127.0.0.1:1")
    with pytest.raises(ValueError, match="sub-directories C1 have one"):
        recorded_router(tmp_path)
    with pytest.raises(ValueError, match="records no Zenoh router"):
        recorded_router(_run_json(tmp_path / "early", run_id="early"))
    with pytest.raises(ValueError, match="port 99999"):
        run_connect("x", False, _run_json(tmp_path / "odd", run_id="o", endpoint="tcp/h:99999"), None)


def test_a_run_id_finds_its_run_json_a_level_or_two_down(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`make run`: runs/paper/C4/run.json holds run paper-s0-C4 (`watch --run-id paper-s0-C4`)."""
    monkeypatch.chdir(tmp_path)
    _run_json(tmp_path / "runs" / "paper" / "C4", run_id="paper-s0-C4", endpoint="tcp/127.0.0.1:40003")
    _run_json(tmp_path / "runs" / "paper" / "C3", run_id="paper-s0-C3", endpoint="tcp/127.0.0.1:40004")
    (tmp_path / "runs" / "broken").mkdir()
    (tmp_path / "runs" / "broken" / RUN_FILE).write_text("[1, 2")
    assert run_connect("tcp/127.0.0.1:7447", False, None, "paper-s0-C4") == (
        ["tcp/127.0.0.1:40003"],
        "paper-s0-C4",
    )


def test_the_endpoint_comes_from_the_option_or_crossllm_endpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`crossllm run` without --endpoint: a private router (port 0); CROSSLLM_ENDPOINT or
    --endpoint join a shared one; `crossllm campaign` likewise (what reaches the launcher)."""
    from click.testing import CliRunner

    import crossllm.campaign as camp
    from crossllm.cli import main

    cli_run = importlib.import_module("crossllm.cli.run")  # imported on first use by crossllm.cli

    seen: list[str] = []
    monkeypatch.setattr(cli_run, "run_configs", lambda *a, **k: seen.append(a[4].endpoint) or {})
    monkeypatch.setattr(cli_run, "_print_results", lambda *a: None)
    monkeypatch.setattr(camp, "run_campaign", lambda *a, **k: seen.append(k["endpoint"]) or sys.exit(0))
    runner = CliRunner()
    out = str(tmp_path / "o")
    for env, extra in (({}, []), ({"CROSSLLM_ENDPOINT": "tcp/10.0.0.5:7447"}, []),
                       ({}, ["--endpoint", "tcp/10.0.0.5:7447"])):  # fmt: skip
        result = runner.invoke(main, ["run", "--config", "C4", "--out", out, *extra], env=env)
        assert result.exit_code == 0, result.output
        result = runner.invoke(
            main, ["campaign", "--config", "C4", "--seeds", "0-4", "--out", out, *extra], env=env
        )
        assert result.exit_code == 0, result.output
    assert seen == ["tcp/127.0.0.1:0"] * 2 + ["tcp/10.0.0.5:7447"] * 4, "crossllm run / campaign endpoints"


def test_a_campaign_cell_pointed_at_a_live_run_is_refused_before_any_runs(tmp_path: Path) -> None:
    """Another process owns C3/s1's directory: the campaign exits 2 naming it, and no cell ran
    (s0, first in the grid, is not written either)."""
    from click.testing import CliRunner

    from crossllm.cli import main

    out = tmp_path / "camp"
    fd = run_lock._acquire(out / "C3" / "s1")  # as another process holds it: not in this one's holds
    try:
        grid = ["--config", "C3", "--seeds", "0-1", "--rounds", "1", "--max-ticks", "3"]
        argv = ["campaign", "--in-process", *grid, "--out", str(out), "-q", "--jobs", "1"]
        result = CliRunner().invoke(main, argv)
        assert result.exit_code == 2, result.output
        assert f"{out / 'C3' / 's1'} belongs to a run still going: pid {os.getpid()}" in result.output
        assert not (out / "C3" / "s0").exists()
        one = CliRunner().invoke(main, [*argv, "--cell-index", "1"])
        assert one.exit_code == 2 and "belongs to a run still going" in one.output, one.output
    finally:
        os.close(fd)
    assert CliRunner().invoke(main, argv).exit_code == 0  # released: the campaign runs
    assert (out / "C3" / "s1" / "records.csv").is_file()


def test_the_default_run_id_of_several_presets_is_a_safe_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from click.testing import CliRunner

    from crossllm.cli import main

    monkeypatch.chdir(tmp_path)
    argv = [
        "run",
        "--config",
        "C1,C3",
        "--rounds",
        "1",
        "--max-ticks",
        "3",
        "--in-process",
        "-q",
        "--no-report",
    ]
    result = CliRunner().invoke(main, argv)
    assert result.exit_code == 0, result.output
    [run_dir] = (tmp_path / "runs").iterdir()
    assert run_dir.name.startswith("C1_C3-s0-") and (run_dir / "C1" / "records.csv").is_file()


@pytest.mark.parametrize(
    "argv",
    [["watch", "--connect", "garbage"], ["stop", "--run-id", "x", "--connect", "tcp/127.0.0.1:99999"],
     ["view", "--run-id", "x", "--connect", "tcp/127.0.0.1:0"], ["watch", "--run-id", "../x"],
     ["stop"], ["view"]],
)  # fmt: skip
def test_watch_stop_and_view_refuse_bad_endpoints_and_run_ids_before_connecting(argv: list[str]) -> None:
    from click.testing import CliRunner

    from crossllm.cli import main

    result = CliRunner().invoke(main, argv)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and ("rror" in result.output), result.output


@pytest.mark.parametrize("text", ["beta=18446744073709551616", "llm.stub_faults=[1, -9223372036854775809]"])
def test_a_number_past_64_bits_is_refused_where_it_was_written(text: str) -> None:
    """The property test's find: `--set beta=2**64` passed validation (a float field takes it) and
    crashed only when the campaign's spec was rendered to JSON."""
    with pytest.raises(ConfigError, match=r"does not fit in 64 bits \(at most 9223372036854775807\)"):
        parse_override(text)
    assert parse_override("seed=9223372036854775807") == ("seed", 2**63 - 1)


def test_a_config_file_with_a_number_past_64_bits_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text('{"ucb": {"c": 1}, "roster": [{"x": 99999999999999999999}]}')
    wanted = f"config file {path}: the number 99999999999999999999 does not fit"
    with pytest.raises(ConfigError, match=wanted):
        load_config_file(path)
