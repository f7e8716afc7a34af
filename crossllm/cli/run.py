"""`crossllm run`: one configuration or several, in this process or as services; `--resume`,
`--replay-llm` and `--llm local` (the work itself: crossllm/launch/runs.py, crossllm/replay_llm.py)."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import importlib.util
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from crossllm.cli.options import (
    ENDPOINT_ENV,
    build_configs,
    check_tracking,
    config_file_option,
    config_option,
    config_preset_option,
    endpoint_callback,
    fail,
    out_dir_callback,
    ros_domain_callback,
    run_id_callback,
    set_option,
    track_option,
)
from crossllm.launch import (
    PRIVATE_ENDPOINT,
    ConfigFailed,
    LocalLlmError,
    ResumeError,
    RunDirBusy,
    RunSettings,
    RunStopped,
    SecureProfileError,
    check_grouping,
    check_run_id,
    resume_run,
    run_configs,
    serving_local_llm,
)
from crossllm.launch.local_llm import PLACEHOLDER_URL, local_sets, wanted_slots
from crossllm.launch.run_lock import check_free
from crossllm.launch.topology import Ros2Export
from shared.config import ConfigError, ExperimentConfig, generated_roster
from shared.ros2 import DOMAIN_MAX

if TYPE_CHECKING:
    from shared.llm.writers import PolicyWriter

SECURE_ENDPOINT = "tls/127.0.0.1:7447"

# What --resume takes from RUN_DIR/run.json instead: giving one of these with it is a usage error.
_RUN_SHAPING = ("config", "rounds", "max_ticks", "seed", "out", "run_id", "in_process", "robots",
                "stub_faults", "config_file", "sets", "llm", "replay_dir")  # fmt: skip
_UNSET = (None, click.core.ParameterSource.DEFAULT)


def _echo_err(line: str) -> None:
    click.echo(line, err=True)


@click.command()
@config_preset_option
@config_option("--rounds", type=click.IntRange(min=1))
@config_option("--max-ticks", type=click.IntRange(min=1))
@config_option("--seed", type=int)
@click.option(
    "--out", type=click.Path(path_type=Path, file_okay=False), callback=out_dir_callback,
    help="Run directory [runs/<run-id>].",
)  # fmt: skip
@click.option(
    "--run-id", callback=run_id_callback,
    help="Run id recorded in every export (1-64 letters, digits, '_', '-', '.') [<config>-s<seed>-<time>].",
)  # fmt: skip
@click.option(
    "--in-process", is_flag=True, help="Run everything in this process instead of as services over Zenoh."
)
@click.option(
    "--robots",
    type=click.IntRange(min=1, max=64),
    help="N robots: starts at the paper's distance, models cycled.",
)
@click.option(
    "--endpoint", envvar=ENDPOINT_ENV, default=None, callback=endpoint_callback,
    help="Join the shared Zenoh router there (started if none listens) [a router of the run's own on a"
    f" free loopback port; with --secure {SECURE_ENDPOINT}; {ENDPOINT_ENV}].",
)  # fmt: skip
@click.option(
    "--secure", "secure_dir", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="DIR",
    help="Run under the secure profile in DIR (`crossllm secure init`): mTLS, a password per service, the"
    " router's ACL; the endpoint is tls/.",
)  # fmt: skip
@config_option("--stub-faults")
@config_file_option
@set_option
@track_option
@click.option(
    "--quiet", "-q", is_flag=True,
    help="No live progress (a bar per configuration on a terminal: round k/K, pending LLM calls,"
    " elapsed, ETA; one line per round elsewhere).",
)  # fmt: skip
@click.option(
    "--llm",
    "llm",
    type=click.Choice(["config", "stub", "local"]),
    default="config",
    show_default=True,
    help="Policy writer: as configured, the deterministic stub, or a real local model (llama.cpp + SmolLM2).",
)
@click.option(
    "--report/--no-report", default=True, show_default=True, help="Write the report (tables, figures)."
)
@click.option(
    "--replay-llm", "replay_dir", type=click.Path(path_type=Path, file_okay=False, exists=True),
    help="Re-execute a recorded run from its LLM transcripts, with no LLM, and compare its records.",
)  # fmt: skip
@click.option(
    "--resume", "resume_dir", type=click.Path(path_type=Path, file_okay=False), metavar="RUN_DIR",
    callback=out_dir_callback,
    help="Continue the stopped or interrupted distributed run in RUN_DIR (its run.json names the run"
    " id and configuration; nothing there is removed).",
)  # fmt: skip
@click.option(
    "--run-timeout", type=click.FloatRange(min=1.0), metavar="SECONDS",
    help="Give up on a distributed run after this long [sized from the run: rounds x ticks x 0.5 s"
    " + per-boundary bound + join and margin].",
)  # fmt: skip
@click.option(
    "--ros2", is_flag=True,
    help="Publish the robots to ROS 2 over rmw_zenoh on the run's router: /<robot>/pose, /<robot>/cmd_vel,"
    " /crossllm/status (docs/ros2.md; read-only, unsigned). Distributed runs only.",
)  # fmt: skip
@click.option(
    "--ros-domain-id", type=int, envvar="ROS_DOMAIN_ID", default=0, show_default=True, metavar="N",
    callback=ros_domain_callback, help=f"The ROS 2 domain id for --ros2, 0-{DOMAIN_MAX} [ROS_DOMAIN_ID].",
)  # fmt: skip
@click.option(
    "--robots-per-process", type=click.IntRange(min=1), default=1, show_default=True, metavar="K",
    help="Run K robots in each robot process, on one Zenoh session (hosts with many robots; a"
    " crashed process restarts its K robots from their checkpoints). Not with --secure.",
)  # fmt: skip
@click.option(
    "--record", is_flag=True,
    help="Record the run's bus traffic into RUN_DIR/recording.mcap (MCAP, one channel per key, the"
    " contracts' JSON Schema: Foxglove opens it; `crossllm replay` plays it back); with --ros2 also"
    " ros2.mcap (a rosbag2-compatible MCAP of the ROS 2 topics). Not with --in-process or --secure.",
)  # fmt: skip
def run(
    config: str | None,
    rounds: int | None,
    max_ticks: int | None,
    seed: int | None,
    out: Path | None,
    run_id: str | None,
    in_process: bool,
    robots: int | None,
    endpoint: str | None,
    secure_dir: Path | None,
    stub_faults: str | None,
    config_file: Path | None,
    sets: tuple[str, ...],
    track: tuple[str, ...],
    quiet: bool,
    llm: str,
    report: bool,
    replay_dir: Path | None,
    resume_dir: Path | None,
    run_timeout: float | None,
    robots_per_process: int,
    ros2: bool,
    ros_domain_id: int,
    record: bool,
) -> None:
    """Run one configuration (or C1-C4 with --config all) and write its exports.

    As services (the default) `crossllm run` supervises them: a crashed service is restarted (at
    most 5 times, with backoff); Ctrl-C stops the run at the next round commit (exit 3, resumable
    with --resume), a second Ctrl-C (exit 130), SIGTERM (143) or SIGHUP (129) stop it at once.

    With --secure DIR every service connects over mutual TLS with its own certificate and password,
    and the router's access control lets each publish and subscribe only what the topic map gives it."""
    endpoint = endpoint or (SECURE_ENDPOINT if secure_dir else PRIVATE_ENDPOINT)
    if secure_dir is not None and in_process:
        fail("--secure secures the services' Zenoh traffic; --in-process has none")
    if robots_per_process > 1 and in_process:
        fail("--robots-per-process groups robot processes; --in-process runs none")
    if ros2 and in_process:
        fail("--ros2 is exported by a bridge service on the run's Zenoh router; --in-process has none")
    if ros2 and secure_dir is not None:
        fail("--ros2 publishes unsigned ROS 2 topics, which the secure profile's router does not allow")
    missing = [name for name in ("rosbags", "mcap") if ros2 and importlib.util.find_spec(name) is None]
    if missing:
        fail(f"--ros2 needs {' and '.join(missing)}: pip install -e '.[ros2]' (make install-ros2)")
    if record and in_process:
        fail("--record records the services' Zenoh traffic; --in-process has none (drop --in-process)")
    if record and secure_dir is not None:
        fail("--record is not available with --secure: the profile has no recorder identity")
    try:
        check_grouping(robots_per_process, secure_dir)  # before a local LLM or a router is started
    except ValueError as exc:
        fail(str(exc))
    try:  # a live run's directory: refused before a local LLM server or a router is started for it
        for busy in (out, resume_dir):
            if busy is not None:
                check_free(busy)
    except RunDirBusy as exc:
        fail(str(exc))
    settings = RunSettings(in_process, endpoint, run_timeout, secure_dir, quiet, robots_per_process,
                           ros2=Ros2Export(ros_domain_id, record) if ros2 else None,
                           record=record)  # fmt: skip
    if resume_dir is not None:
        _resume(click.get_current_context(), resume_dir, settings, report)
        return
    if replay_dir is not None:
        _replay(replay_dir, out)
        return
    roster = {"roster": [s.model_dump(mode="json") for s in generated_roster(robots)]} if robots else {}
    flags: dict[str, Any] = {
        "rounds": rounds,
        "max_ticks": max_ticks,
        "seed": seed,
        "llm.stub_faults": stub_faults,
        "track": list(track) if track else None,
        **roster,
    }
    if llm == "stub":
        sets = (*sets, "llm.backend=stub")
    if llm != "local":
        configs, writers = _configs(config, config_file, sets, flags, in_process)
        _run(configs, writers, config, out, run_id, settings, report)
        return
    # --llm local: llama.cpp with the shipped SmolLM2 on loopback, every robot pointed at it
    log_dir = (out or Path("runs") / "local-llm") / "logs"

    def slots() -> int:  # a slot per robot the server answers; a bad configuration fails before it starts
        return wanted_slots(_built(config, config_file, local_sets(PLACEHOLDER_URL, sets), roster))

    try:
        with serving_local_llm(log_dir, slots, _echo_err) as server:
            configs, writers = _configs(
                config, config_file, local_sets(server.base_url, sets), flags, in_process
            )
            local = dataclasses.replace(settings, local_llm=server)
            _run(configs, writers, config, out, run_id, local, report)
    except LocalLlmError as exc:
        fail(str(exc))


def _built(
    config: str | None, config_file: Path | None, sets: Sequence[str], flags: dict[str, Any]
) -> list[ExperimentConfig]:
    """The configurations asked for (exit 2 if one cannot run)."""
    try:
        return build_configs(config, config_file, sets, flags)
    except (ConfigError, ValueError) as exc:
        fail(str(exc))


def _configs(
    config: str | None, config_file: Path | None, sets: Sequence[str], flags: dict[str, Any], in_process: bool
) -> tuple[list[ExperimentConfig], list[PolicyWriter | None]]:
    """The configurations asked for and their in-process policy writers (exit 2 if one cannot run).
    A distributed run's services make their own: it builds only the remote LLM's (`http`), whose
    endpoints and keys are checked here, before anything starts (the stub's and the rule's need no
    check, nor the LLM client's imports)."""
    try:
        configs = build_configs(config, config_file, sets, flags)
        writers = [_writer(cfg) if in_process or cfg.llm.backend == "http" else None for cfg in configs]
    except (ConfigError, ValueError) as exc:
        fail(str(exc))
    check_tracking(configs)
    return configs, writers


def _writer(cfg: ExperimentConfig) -> PolicyWriter:
    from services.llm_writers import roster_writer

    return roster_writer(cfg)


def _run(
    configs: list[ExperimentConfig], writers: list[PolicyWriter | None], config: str | None, out: Path | None,
    run_id: str | None, settings: RunSettings, report: bool,
) -> None:  # fmt: skip
    first = configs[0]
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
    label = (config or first.config).replace(",", "_")  # `--config C1,C4`: a comma is no run id's
    base_id = run_id or f"{label}-s{first.seed}-{stamp}"
    try:  # every run id the configurations get (`<base>-<config>` for several): exit 2 before any starts
        for cfg in configs:
            check_run_id(f"{base_id}-{cfg.config}" if len(configs) > 1 else base_id)
    except ValueError as exc:
        fail(f"--run-id: {exc}" if run_id else str(exc))
    out_dir = out or Path("runs") / base_id
    with _exit_codes():
        summaries = run_configs(configs, writers, base_id, out_dir, settings, _echo_err)
    _print_results(summaries, first, out_dir, report)


def _resume(ctx: click.Context, run_dir: Path, settings: RunSettings, report: bool) -> None:
    """`crossllm run --resume RUN_DIR` (crossllm.launch.resume_run); the options that would shape
    another run are refused."""
    flags = {param.name: param.opts[0] for param in ctx.command.params}
    given = [flags[name] for name in _RUN_SHAPING if ctx.get_parameter_source(name) not in _UNSET]
    if given:
        fail(
            f"--resume takes the run id, configuration and directory from {run_dir / 'run.json'}; "
            f"drop {', '.join(given)}"
        )
    with _exit_codes():
        cfg, summary = resume_run(run_dir, settings, _echo_err)
    _print_results({cfg.config: summary}, cfg, run_dir, report)


@contextlib.contextmanager
def _exit_codes() -> Iterator[None]:
    """A distributed run's outcome as the command's exit code when it did not finish: 1 failed,
    2 a usage error (nothing to resume, a profile that does not fit, no local LLM), 3 stopped at a
    commit (resumable; the launcher already said how to resume), 128 + signal interrupted."""
    try:
        yield
    except RunStopped:
        raise SystemExit(3) from None
    except ConfigFailed as exc:
        click.echo(f"crossllm: {exc}", err=True)
        raise SystemExit(exc.exit_code) from None
    except (ResumeError, RunDirBusy, SecureProfileError, LocalLlmError) as exc:
        fail(str(exc))


def _print_results(
    summaries: dict[str, dict[str, Any]], first: ExperimentConfig, out_dir: Path, report: bool
) -> None:
    from crossllm.cli.report import write_report
    from shared.metrics.tables import table_ii, table_iii, table_iv

    labels = {slot.robot_id: slot.model for slot in first.robots}
    click.echo("\nTable II: overall performance (ours, with the paper's values beneath)\n")
    click.echo(table_ii(summaries, reference=True))
    click.echo("\nTable III: complementary efficiency and slow-tail summaries\n")
    click.echo(table_iii(summaries, reference=True))
    click.echo("\nTable IV: successful completion-tick medians by robot\n")
    click.echo(table_iv(summaries, labels, reference=True))
    if report:
        write_report([out_dir], None)
    click.echo(f"\nOutputs: {out_dir.resolve()}")


def _replay(replay_dir: Path, out: Path | None) -> None:
    from crossllm.replay_llm import replay_all

    try:
        ok = replay_all(replay_dir, out, click.echo, _echo_err)
    except FileNotFoundError as exc:
        fail(str(exc))
    raise SystemExit(0 if ok else 1)
