"""The `crossllm` command line: run configurations, show presets and resolved configurations."""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import click
import orjson

from crossllm.launcher import (
    LAUNCHER_IDENTITY,
    LocalLlm,
    LocalLlmRecord,
    ResumeError,
    RunInterrupted,
    RunStopped,
    SecureProfileError,
    check_grouping,
    launch_distributed,
    read_run_identity,
)
from crossllm.processes import SERVICE_MODULES, LaunchFailed
from crossllm.progress import ProgressDisplay, RunProgress, choose_mode
from crossllm.view.cli import view
from services.bus.zenoh_bus import DEFAULT_ENDPOINT, IDENTITY_ENV, SECURE_DIR_ENV
from services.llm_writers import roster_writer
from services.local_model import (
    LOCAL_PROMPT_HISTORY,
    local_llm_available,
    local_llm_config_overrides,
    moved_local_endpoint,
)
from services.run_dir import summary_document, write_run
from services.runtime import connect_option, endpoints
from shared.config import (
    PRESETS,
    ConfigError,
    ExperimentConfig,
    generated_roster,
    load_config_file,
    parse_override,
    preset_names,
    resolve_config,
)
from shared.experiment import run_experiment
from shared.exports import render_json
from shared.metrics.tables import table_ii, table_iii, table_iv

SECURE_ENDPOINT = "tls/127.0.0.1:7447"


def _fail(message: str) -> NoReturn:
    click.echo(f"crossllm: error: {message}", err=True)
    sys.exit(2)


def build_configs(
    config: str | None,
    config_file: Path | None,
    sets: Sequence[str],
    flags: dict[str, Any],
) -> list[ExperimentConfig]:
    """The configurations one invocation asks for, each fully resolved and validated."""
    file_values = load_config_file(config_file) if config_file else {}
    where = f"config file {config_file}" if config_file else "command line"
    overrides = [parse_override(item) for item in sets]
    overrides += [(key, value) for key, value in flags.items() if value is not None]
    names: list[str | None] = (
        list(preset_names(config)) if config else [None]
    )  # None: the file's preset, or C4
    return [resolve_config(name, file_values, overrides, where=where) for name in names]


def _display(cfg: ExperimentConfig, quiet: bool) -> ProgressDisplay:
    """One configuration's live progress: a bar on a terminal, a line per round elsewhere."""
    progress = RunProgress(cfg.config, cfg.rounds, [slot.robot_id for slot in cfg.robots])
    return ProgressDisplay(progress, choose_mode(quiet))


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """crossllm: one LLM per robot, UCB-guided refinement, a policy-conditioned Double DQN."""


_config_option = click.option(
    "--config", "config", default=None,
    help="Preset (`crossllm presets`), a comma list, 'all' (C1-C4) or 'ablations' (C4 variants, baselines)"
    " [the config file's preset, else C4].",
)  # fmt: skip
_file_option = click.option(
    "--config-file", type=click.Path(path_type=Path, dir_okay=False),
    help="TOML or JSON file of factor values (keys as in `crossllm config`).",
)  # fmt: skip
_set_option = click.option(
    "--set", "sets", multiple=True, metavar="KEY=VALUE",
    help="Override one factor, dotted keys allowed (e.g. --set ucb_c=2.8 --set world.topology=torus).",
)  # fmt: skip


@main.command()
@_config_option
@click.option("--rounds", type=click.IntRange(min=1), help="K, rounds per experiment [paper: 30].")
@click.option("--max-ticks", type=click.IntRange(min=1), help="T_max, ticks per round [paper: 1000].")
@click.option("--seed", type=int, help="Master seed [0].")
@click.option(
    "--out", type=click.Path(path_type=Path, file_okay=False), help="Run directory [runs/<run-id>]."
)
@click.option("--run-id", help="Run id recorded in every export [<config>-s<seed>-<time>].")
@click.option(
    "--in-process", is_flag=True, help="Run everything in this process instead of as services over Zenoh."
)
@click.option(
    "--robots",
    type=click.IntRange(min=1, max=64),
    help="N robots: starts at the paper's distance, models cycled.",
)
@click.option(
    "--endpoint", default=None,
    help=f"Zenoh router (started if none listens) [{DEFAULT_ENDPOINT}; with --secure {SECURE_ENDPOINT}].",
)  # fmt: skip
@click.option(
    "--secure", "secure_dir", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="DIR",
    help="Run under the secure profile in DIR (`crossllm secure init`): mTLS, a password per service, the"
    " router's ACL; the endpoint is tls/.",
)  # fmt: skip
@click.option("--stub-faults", help="Stub LLM fault mix, e.g. 'garbage=0.1,python_dict=0.2' or 'all=0.05'.")
@_file_option
@_set_option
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
    help="Continue the stopped or interrupted distributed run in RUN_DIR (its run.json names the run"
    " id and configuration; nothing there is removed).",
)  # fmt: skip
@click.option(
    "--run-timeout", type=click.FloatRange(min=1.0), metavar="SECONDS",
    help="Give up on a distributed run after this long [sized from the run: rounds x ticks x 0.5 s"
    " + per-boundary bound + join and margin].",
)  # fmt: skip
@click.option(
    "--robots-per-process", type=click.IntRange(min=1), default=1, show_default=True, metavar="K",
    help="Run K robots in each robot process, on one Zenoh session (hosts with many robots; a"
    " crashed process restarts its K robots from their checkpoints). Not with --secure.",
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
    quiet: bool,
    llm: str,
    report: bool,
    replay_dir: Path | None,
    resume_dir: Path | None,
    run_timeout: float | None,
    robots_per_process: int,
) -> None:
    """Run one configuration (or C1-C4 with --config all) and write its exports.

    As services (the default) `crossllm run` supervises them: a crashed service is restarted (at
    most 5 times, with backoff); Ctrl-C stops the run at the next round commit (exit 3, resumable
    with --resume), a second Ctrl-C (exit 130), SIGTERM (143) or SIGHUP (129) stop it at once.

    With --secure DIR every service connects over mutual TLS with its own certificate and password,
    and the router's access control lets each publish and subscribe only what the topic map gives it."""
    endpoint = endpoint or (SECURE_ENDPOINT if secure_dir else DEFAULT_ENDPOINT)
    if secure_dir is not None and in_process:
        _fail("--secure secures the services' Zenoh traffic; --in-process has none")
    if robots_per_process > 1 and in_process:
        _fail("--robots-per-process groups robot processes; --in-process runs none")
    try:
        check_grouping(robots_per_process, secure_dir)  # before a local LLM or a router is started
    except ValueError as exc:
        _fail(str(exc))
    if resume_dir is not None:
        _resume(click.get_current_context(), resume_dir, endpoint, report, run_timeout, secure_dir, quiet)
        return
    if replay_dir is not None:
        _replay(replay_dir, out)
        return
    if llm == "local":
        _run_with_local_llm(click.get_current_context())
        return
    if llm == "stub":
        sets = (*sets, "llm.backend=stub")
    flags: dict[str, Any] = {
        "rounds": rounds,
        "max_ticks": max_ticks,
        "seed": seed,
        "llm.stub_faults": stub_faults,
    }
    if robots is not None:
        flags["roster"] = [slot.model_dump(mode="json") for slot in generated_roster(robots)]
    try:
        configs = build_configs(config, config_file, sets, flags)
        writers = [roster_writer(cfg) for cfg in configs]
    except (ConfigError, ValueError) as exc:
        _fail(str(exc))
        return
    first = configs[0]
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
    base_id = run_id or f"{config or first.config}-s{first.seed}-{stamp}"
    out_dir = out or Path("runs") / base_id
    several = len(configs) > 1
    summaries: dict[str, dict[str, Any]] = {}
    for cfg, writer in zip(configs, writers, strict=True):
        rid = f"{base_id}-{cfg.config}" if several else base_id
        target = out_dir / cfg.config if several else out_dir
        started = time.perf_counter()
        display = _display(cfg, quiet)
        try:
            if in_process:
                result = run_experiment(cfg, writer, rid, display.on_round)
                summaries[cfg.config] = write_run(target, result)
            else:
                summaries[cfg.config] = _launch(cfg, rid, target, endpoint, run_timeout, False, secure_dir,
                                                display)  # fmt: skip
        finally:
            display.close()
        s = summaries[cfg.config]
        click.echo(
            f"{cfg.config}: {s['successes']}/{s['records']} successes, median {s['median']}, "
            f"{time.perf_counter() - started:.1f} s -> {target}",
            err=True,
        )
    if several:
        doc = summary_document(base_id, first.seed, summaries)
        (out_dir / "summary.json").write_bytes(render_json(doc))
    _print_results(summaries, first, out_dir, report)


def _launch(
    cfg: ExperimentConfig, run_id: str, target: Path, endpoint: str, run_timeout: float | None, resume: bool,
    secure_dir: Path | None = None, display: ProgressDisplay | None = None,
    local_llm: LocalLlmRecord | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One distributed run, its outcome turned into the command's exit code when it did not finish:
    1 failed, 2 nothing to resume, 3 stopped at a commit (resumable), 128 + signal interrupted.
    `local_llm`: the server of a `--llm local` run (by default the one `--llm local` started)."""
    ctx = click.get_current_context()
    if local_llm is None:
        local_llm = ctx.meta.get(LOCAL_LLM_META)
    if local_llm is not None and (
        cfg.llm.endpoint is None or cfg.llm.endpoint.base_url != local_llm.base_url
    ):
        local_llm = None  # the user's --set moved the endpoint elsewhere: no local server to restart
    per_process = int(ctx.params.get("robots_per_process") or 1)

    def notify(line: str) -> None:
        if display is not None:
            display.write(f"crossllm: {line}")
        else:
            click.echo(f"crossllm: {line}", err=True)

    try:
        return launch_distributed(
            cfg, run_id, target, endpoint, run_timeout, notify=notify,
            resume=resume, handle_signals=True, secure_dir=secure_dir, progress=display,
            local_llm=local_llm, robots_per_process=per_process,
        )  # fmt: skip
    except RunStopped:
        sys.exit(3)  # the launcher already said how to resume
    except RunInterrupted as exc:
        click.echo(f"crossllm: {cfg.config} {exc}", err=True)
        sys.exit(exc.exit_code)
    except (ResumeError, SecureProfileError) as exc:
        _fail(str(exc))
    except LaunchFailed as exc:
        click.echo(f"crossllm: {cfg.config} failed: {exc}", err=True)
        sys.exit(1)


# What --resume takes from RUN_DIR/run.json instead: giving one of these with it is a usage error.
_RUN_SHAPING = ("config", "rounds", "max_ticks", "seed", "out", "run_id", "in_process", "robots",
                "stub_faults", "config_file", "sets", "llm", "replay_dir")  # fmt: skip
_UNSET = (None, click.core.ParameterSource.DEFAULT)


def _resume(
    ctx: click.Context, run_dir: Path, endpoint: str, report: bool, run_timeout: float | None,
    secure_dir: Path | None = None, quiet: bool = False,
) -> None:  # fmt: skip
    """`crossllm run --resume RUN_DIR`: the same run id, configuration and directory, services
    started again; the metrics store and the checkpoints carry the run on from its last commit.
    A `--llm local` run gets a local LLM server again, with the slots it had, on a new port."""
    flags = {param.name: param.opts[0] for param in ctx.command.params}
    given = [flags[name] for name in _RUN_SHAPING if ctx.get_parameter_source(name) not in _UNSET]
    if given:
        _fail(
            f"--resume takes the run id, configuration and directory from {run_dir / 'run.json'}; "
            f"drop {', '.join(given)}"
        )
    try:
        identity = read_run_identity(run_dir)
    except ResumeError as exc:
        _fail(str(exc))
    cfg = identity.config
    started = time.perf_counter()
    with contextlib.ExitStack() as stack:
        local = None
        if identity.local_llm is not None:
            cfg, local = _restart_local_llm(stack, identity.local_llm, cfg, run_dir)
        display = _display(cfg, quiet)
        try:
            summary = _launch(cfg, identity.run_id, run_dir, endpoint, run_timeout, True, secure_dir, display,
                              local)  # fmt: skip
        finally:
            display.close()
    click.echo(
        f"{cfg.config}: {summary['successes']}/{summary['records']} successes, median {summary['median']}, "
        f"{time.perf_counter() - started:.1f} s (resumed) -> {run_dir}",
        err=True,
    )
    _print_results({cfg.config: summary}, cfg, run_dir, report)


def _restart_local_llm(
    stack: contextlib.ExitStack, previous: LocalLlmRecord, cfg: ExperimentConfig, run_dir: Path
) -> tuple[ExperimentConfig, LocalLlmRecord]:
    """The resumption of a `--llm local` run: its server again (the run's slot count, its log
    appended), and the run's endpoint moved to the new server's port."""
    missing = local_llm_available()
    if missing:
        _fail(f"run {run_dir} was run with --llm local; resuming it needs the local LLM: {missing}")
    slots = _slots_from_env(previous.n_parallel)
    try:
        server = LocalLlm(run_dir / "logs", n_parallel=slots, append_log=True)
        stack.enter_context(server)
    except LaunchFailed as exc:
        _fail(str(exc))
    click.echo(f"local LLM serving {server.base_url} ({slots} slot(s)), resuming", err=True)
    moved = moved_local_endpoint(cfg, previous.base_url, server.base_url)
    return moved, LocalLlmRecord(server.base_url, slots)


def _slots_from_env(slots: int) -> int:
    """The slot count a local LLM server gets: a LOCAL_LLM_N_PARALLEL in the environment wins
    (LocalLlm leaves it as it is), so say and record what runs."""
    from_env = os.environ.get("LOCAL_LLM_N_PARALLEL", "")
    return int(from_env) if from_env.isascii() and from_env.isdigit() and int(from_env) > 0 else slots


def _print_results(
    summaries: dict[str, dict[str, Any]], first: ExperimentConfig, out_dir: Path, report: bool
) -> None:
    labels = {slot.robot_id: slot.model for slot in first.robots}
    click.echo("\nTable II: overall performance (ours, with the paper's values beneath)\n")
    click.echo(table_ii(summaries, reference=True))
    click.echo("\nTable III: complementary efficiency and slow-tail summaries\n")
    click.echo(table_iii(summaries, reference=True))
    click.echo("\nTable IV: successful completion-tick medians by robot\n")
    click.echo(table_iv(summaries, labels, reference=True))
    if report:
        _report([out_dir], None)
    click.echo(f"\nOutputs: {out_dir.resolve()}")


def _run_with_local_llm(ctx: click.Context) -> None:
    """`--llm local`: start llama.cpp with the shipped SmolLM2 on loopback, point every robot at
    it, run, stop it. A tiny model: this proves the real plumbing, not the paper's results."""
    missing = local_llm_available()
    if missing:
        _fail(missing)
        return
    out = ctx.params["out"] or Path("runs") / "local-llm"
    p = ctx.params
    flags = (
        {"roster": [s.model_dump(mode="json") for s in generated_roster(p["robots"])]} if p["robots"] else {}
    )
    try:  # a slot per robot the server answers (not one with its own endpoint), most over the configs
        configs = build_configs(
            p["config"], p["config_file"], _local_sets("http://127.0.0.1:1/v1", p["sets"]), flags
        )
    except (ConfigError, ValueError) as exc:
        _fail(str(exc))
        return
    wanted = max(max(1, sum(slot.llm is None for slot in cfg.robots)) for cfg in configs)
    slots = _slots_from_env(min(wanted, MAX_LOCAL_SLOTS))  # KV cache ~190 MB a slot: past the cap calls queue
    try:
        with LocalLlm(out / "logs", n_parallel=slots) as server:
            sets = _local_sets(server.base_url, p["sets"])
            click.echo(f"local LLM serving {server.base_url} ({slots} slot(s))", err=True)
            ctx.meta[LOCAL_LLM_META] = LocalLlmRecord(server.base_url, slots)  # run.json keeps it
            ctx.invoke(run, **{**ctx.params, "llm": "config", "sets": tuple(sets)})
    except LaunchFailed as exc:
        _fail(str(exc))


LOCAL_LLM_META = "crossllm.local_llm"
"""ctx.meta key: the LocalLlmRecord of the server `--llm local` started, for the run's run.json."""

MAX_LOCAL_SLOTS = 16
"""At most this many llama.cpp slots for `--llm local` (each holds an 8,192-token KV cache, ~190 MB
for SmolLM2); a roster of more robots shares them, its extra calls waiting in the server's queue."""


def _local_sets(base_url: str, user_sets: Sequence[str]) -> list[str]:
    """The --set items of a `--llm local` run: every robot at `base_url`, the history as a table
    (a K = 30 prompt fits the slot and the prefix cache serves it); the user's --set still wins."""
    local = [f"{key}={json.dumps(value)}" for key, value in local_llm_config_overrides(base_url)]
    local.append(f"llm.prompt_history={LOCAL_PROMPT_HISTORY}")
    return [*local, *user_sets]


def _replay(replay_dir: Path, out: Path | None) -> None:
    from crossllm.replay_llm import recorded_runs, replay
    from shared.llm.recorded import RecordingMismatch

    try:
        sources = recorded_runs(replay_dir)
    except FileNotFoundError as exc:
        _fail(str(exc))
        return
    target_root = out or replay_dir / "replay"
    ok = True
    for source in sources:
        target = target_root / source.name if len(sources) > 1 else target_root
        try:
            outcome = replay(source, target)
        except (RecordingMismatch, FileNotFoundError, ConfigError) as exc:
            click.echo(f"{source}: replay failed: {exc}", err=True)
            ok = False
            continue
        same = all(outcome.identical.values())
        ok = ok and same
        verdict = (
            "identical"
            if same
            else "DIFFERENT: " + ", ".join(k for k, v in outcome.identical.items() if not v)
        )
        replayed = f"{outcome.calls_replayed} LLM replies replayed"
        click.echo(f"{source} -> {target}: {replayed}, records and ticks {verdict}")
    sys.exit(0 if ok else 1)


@main.command("campaign")
@click.option("--config", "config", default="all", show_default=True,
              help="Presets: a comma list, 'all' (C1-C4) or 'ablations'.")  # fmt: skip
@click.option("--seeds", default="0-4", show_default=True, help="Seeds: '0-4', '0,2,5' or '3'.")
@click.option("--variant", "variants", multiple=True, metavar="NAME:KEY=V[,KEY=V]",
              help="A factor-override variant of every configuration, e.g. c2.8:ucb_c=2.8.")  # fmt: skip
@click.option("--rounds", type=click.IntRange(min=1), help="K [30].")
@click.option("--max-ticks", type=click.IntRange(min=1), help="T_max [1000].")
@click.option("--assignments", default=None, metavar="all|K",
              help="LLM-to-start assignments: every permutation of the models over the starts ('all'),"
                   " or the identity plus K-1 seeded others.")  # fmt: skip
@click.option("--name", default="campaign", show_default=True, help="Campaign name (prefix of every run id).")
@click.option("--spec", "spec_file", type=click.Path(path_type=Path, dir_okay=False, exists=True),
              help="The grid from a campaign.spec.json (replaces --config, --seeds, ...).")  # fmt: skip
@click.option("--out", type=click.Path(path_type=Path, file_okay=False),
              help="Campaign directory (not with --collect; --emit: the out dir in the pods).")  # fmt: skip
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Experiments at once [cores; a Ray cluster: its CPUs; --emit: parallelism].")  # fmt: skip
@click.option(
    "--in-process", is_flag=True, help="Each experiment in one process instead of services over Zenoh."
)
@click.option(
    "--endpoint", default=DEFAULT_ENDPOINT, show_default=True, help="Zenoh router shared by all runs."
)
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="Where cells run: local processes, or Ray tasks (RAY_ADDRESS: a cluster).")  # fmt: skip
@click.option("--cell-index", type=click.IntRange(min=0), default=None,
              help="Run only cell INDEX of the grid (idempotent, no report): a Job pod.")  # fmt: skip
@click.option("--collect", "collect_dir", type=click.Path(path_type=Path, file_okay=False, exists=True),
              help="Build the report from the cells already in DIR (any executor); run nothing.")  # fmt: skip
@click.option("--emit", type=click.Choice(["k8s-job"]), default=None,
              help="Write a Kubernetes Indexed Job (a pod per cell); run nothing.")  # fmt: skip
@click.option("--emit-out", default="-", show_default=True, metavar="FILE|-", help="Where --emit writes.")
@click.option("--pvc", default="crossllm-results", show_default=True,
              help="--emit: the PersistentVolumeClaim mounted at --out in every pod.")  # fmt: skip
@click.option("--image", default="crossllm:latest", show_default=True, help="--emit: the container image.")
@click.option("--namespace", default="crossllm", show_default=True, help="--emit: the Job's namespace.")
@click.option("--backoff-per-index", type=click.IntRange(min=0), default=2, show_default=True,
              help="--emit: retries of a failed cell (backoffLimitPerIndex).")  # fmt: skip
@_file_option
@_set_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
def campaign_cmd(
    config: str,
    seeds: str,
    variants: tuple[str, ...],
    rounds: int | None,
    max_ticks: int | None,
    assignments: str | None,
    name: str,
    spec_file: Path | None,
    out: Path | None,
    jobs: int | None,
    in_process: bool,
    endpoint: str,
    executor: str,
    cell_index: int | None,
    collect_dir: Path | None,
    emit: str | None,
    emit_out: str,
    pvc: str,
    image: str,
    namespace: str,
    backoff_per_index: int,
    config_file: Path | None,
    sets: tuple[str, ...],
    quiet: bool,
) -> None:
    """Configurations x seeds (x variants) as independent runs, resumable, with 95 % bootstrap CIs.

    Cells run on local worker processes or Ray (--executor), one by index (--cell-index), or as a
    Kubernetes Indexed Job (--emit k8s-job); --collect DIR reports on whatever cells DIR holds."""
    from crossllm import campaign as camp

    modes = [flag for flag, on in (("--cell-index", cell_index is not None), ("--collect", collect_dir),
                                   ("--emit", emit)) if on]  # fmt: skip
    if len(modes) > 1:
        _fail(f"{' and '.join(modes)} cannot be combined")
    if collect_dir is not None:
        try:
            collected = camp.collect_campaign(collect_dir)
        except (ConfigError, ValueError) as exc:
            _fail(str(exc))
        missing = collected.count("missing")
        failed = collected.count("failed")
        files = ", ".join(str(p) for p in collected.files.values())
        click.echo(f"Campaign: {files} ({collected.count('done')} done, {missing} missing, {failed} failed)")
        sys.exit(0 if collected.ok else 1)
    if out is None:
        _fail("--out is required (the campaign directory), except with --collect")
    grid = {"config", "seeds", "variants", "rounds", "max_ticks", "assignments", "name", "config_file"}
    grid |= {"sets"}  # the flags a --spec replaces
    ctx = click.get_current_context()
    given = [param.opts[0] for param in ctx.command.params if param.name in grid
             and ctx.get_parameter_source(param.name) is not click.core.ParameterSource.DEFAULT]  # fmt: skip
    if spec_file is not None and given:
        _fail(f"--spec {spec_file} defines the grid: drop {', '.join(given)}")
    try:
        if spec_file is not None:
            spec = camp.load_spec(spec_file)
        else:
            overrides = [parse_override(item) for item in sets]
            overrides += [(k, v) for k, v in (("rounds", rounds), ("max_ticks", max_ticks)) if v is not None]
            spec = camp.CampaignSpec(
                name,
                preset_names(config),
                camp.parse_seeds(seeds),
                variants=dict(camp.parse_variant(v) for v in variants),
                overrides=overrides,
                file_values=load_config_file(config_file) if config_file else {},
                assignments=camp.parse_assignments(assignments) if assignments is not None else None,
            )
        spec.validate()
        if emit is not None:
            from crossllm.campaign import k8s_job_yaml

            text = k8s_job_yaml(spec, out.as_posix(), parallelism=jobs or 1, pvc=pvc, image=image,
                                namespace=namespace, in_process=in_process,
                                backoff_per_index=backoff_per_index)  # fmt: skip
        elif cell_index is None:
            camp.check_executor(executor)
    except (ConfigError, ValueError, camp.ExecutorUnavailable) as exc:
        _fail(str(exc))
    if emit is not None:
        if emit_out == "-":
            click.echo(text, nl=False)
        else:
            try:
                Path(emit_out).write_text(text, encoding="utf-8")
            except OSError as exc:
                _fail(f"--emit-out {emit_out}: {exc}")
            click.echo(f"Kubernetes Job: {emit_out} ({len(spec.cells())} cells)", err=True)
        return
    if cell_index is not None:
        try:
            cell = camp.run_cell_index(spec, out, cell_index, distributed=not in_process, endpoint=endpoint)
        except (ConfigError, ValueError) as exc:
            _fail(str(exc))
        except KeyboardInterrupt:
            sys.exit(130)
        error = f": {cell.outcome.error}" if cell.outcome.error else ""
        click.echo(f"cell {cell_index} {cell.cell.key}: {cell.status}{error} ({cell.run_dir})")
        sys.exit(0 if cell.status in camp.FINISHED else 1)
    try:
        distributed = not in_process
        result = camp.run_campaign(
            spec, out, jobs, distributed=distributed, endpoint=endpoint, progress=not quiet, executor=executor
        )
    except camp.ExecutorUnavailable as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        click.echo(
            "crossllm: campaign interrupted; finished runs are kept, rerun the same command to resume",
            err=True,
        )
        sys.exit(130)
    click.echo(f"Campaign: {', '.join(str(p) for p in result.files.values())} ({len(result.failed)} failed)")
    sys.exit(0 if result.ok else 1)


@main.command("report")
@click.argument(
    "run_dirs", nargs=-1, required=True, type=click.Path(path_type=Path, file_okay=False, exists=True)
)
@click.option(
    "--out", type=click.Path(path_type=Path, file_okay=False), help="Report directory [RUN_DIR/report]."
)
def report_cmd(run_dirs: tuple[Path, ...], out: Path | None) -> None:
    """The paper's Tables II-IV, Figures 2-3 and an LLM section from one or more run directories."""
    paths = _report(list(run_dirs), out)
    if paths is None:
        sys.exit(2)


def _report(run_dirs: list[Path], out: Path | None) -> Any:
    from crossllm.report import ReportError, build_report, default_out_dir

    try:
        paths = build_report(run_dirs, out or default_out_dir(run_dirs))
    except ReportError as exc:
        click.echo(f"crossllm: error: {exc}", err=True)
        return None
    for warning in paths.warnings:
        click.echo(f"warning: {warning}", err=True)
    click.echo("Report: " + ", ".join(str(p.resolve()) for p in paths.files))
    return paths


@main.command("config")
@_config_option
@_file_option
@_set_option
def show_config(config: str | None, config_file: Path | None, sets: tuple[str, ...]) -> None:
    """Print the fully resolved configuration as JSON (nothing is run)."""
    try:
        configs = build_configs(config, config_file, sets, {})
    except (ConfigError, ValueError) as exc:
        _fail(str(exc))
        return
    for cfg in configs:
        data = cfg.model_dump(mode="json")
        data["roster"] = [slot.model_dump(mode="json") for slot in cfg.robots]
        click.echo(orjson.dumps(data, option=orjson.OPT_INDENT_2).decode())


@main.command(
    "serve",
    context_settings={"ignore_unknown_options": True, "allow_extra_args": True, "help_option_names": []},
)
@click.argument("role", required=False, metavar="ROLE")
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def serve_cmd(role: str | None, args: tuple[str, ...]) -> None:
    """Run one service alone: `crossllm serve ROLE [FLAGS]` is `python -m services.ROLE [FLAGS]`
    (what docker compose and Kubernetes call; `crossllm serve ROLE --help` lists its flags)."""
    if role is None or role in ("-h", "--help"):
        click.echo(click.get_current_context().get_help())
        click.echo(
            "\nRoles:\n" + "\n".join(f"  {r:<10} python -m {mod}" for r, mod in SERVICE_MODULES.items())
        )
        sys.exit(0 if role else 2)  # no role at all is a usage error
    if role not in SERVICE_MODULES:
        _fail(f"no service {role!r}: choose one of {', '.join(sorted(SERVICE_MODULES))}")
    argv = [sys.executable, "-m", SERVICE_MODULES[role], *args]
    os.execv(sys.executable, argv)  # the service replaces this process: signals and exit code are its own


_secure_option = click.option(
    "--secure", "secure_dir", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="DIR",
    help=f"Connect as the secure profile's {LAUNCHER_IDENTITY!r} identity (a profile directory, or"
    f" its {LAUNCHER_IDENTITY}/; else {SECURE_DIR_ENV} and {IDENTITY_ENV}, if set); --connect tls/HOST:PORT.",
)  # fmt: skip


def _as_launcher(secure_dir: Path | None) -> None:
    """This process connects as the launcher identity (read-only watcher, world/stop querier)."""
    if secure_dir is not None:
        os.environ[SECURE_DIR_ENV] = str(secure_dir)
        os.environ[IDENTITY_ENV] = LAUNCHER_IDENTITY


@main.group("secure")
def secure_group() -> None:
    """The secure deployment profile: mutual TLS, a password per service, the router's ACL."""


@secure_group.command("init")
@click.argument("directory", type=click.Path(path_type=Path, file_okay=False))
@click.option("--robots", type=click.IntRange(min=1, max=64), default=3, show_default=True,
              help="Roster size N: identities r1..rN (robot rK pins slot K-1).")  # fmt: skip
@click.option("--run-id", default=None, help="Scope the ACL to this run's keys [any run: crossllm/*/...].")
@click.option("--days", type=click.IntRange(min=1), default=365, show_default=True,
              help="Validity of the CA and the certificates.")  # fmt: skip
@click.option("--listen", default="tls/127.0.0.1:7447", show_default=True,
              help="The router's listen endpoint(s) in router/router.json5 (comma-separated).")  # fmt: skip
@click.option("--force", is_flag=True, help="Replace a profile already in DIRECTORY.")
def secure_init(
    directory: Path, robots: int, run_id: str | None, days: int, listen: str, force: bool
) -> None:
    """Generate a secure profile into DIRECTORY (0700; every file 0600): a CA, the router's certificate
    (SAN 127.0.0.1, localhost, router, zenoh), a client certificate, key and random password per
    identity (world, board, metrics, launcher, r1..rN), the router's usrpwd dictionary and its
    Zenoh configuration with access control derived from the topic map.

    Run with it: `crossllm run --secure DIRECTORY`, or per service `CROSSLLM_SECURE_DIR=DIRECTORY
    CROSSLLM_IDENTITY=world crossllm serve world --connect tls/127.0.0.1:7447` (the router:
    `CROSSLLM_SECURE_DIR=DIRECTORY crossllm serve router --listen tls/127.0.0.1:7447`)."""
    from crossllm.secure import SecureError, init_profile

    try:
        profile = init_profile(directory, robots, run_id, days, endpoints(listen), force)
    except (SecureError, ValueError) as exc:
        _fail(str(exc))
        return
    names = ", ".join(i.name for i in profile.identities)
    scope = f"run {run_id}" if run_id else "any run"
    rules = len(profile.acl["rules"])
    click.echo(f"secure profile for {scope} in {directory.resolve()}: identities {names}; "
               f"{rules} ACL rules in {directory / 'router' / 'router.json5'}")  # fmt: skip


@main.command("watch")
@click.option(
    "--run-id", default=None, help="Only this run (default: every run on the network, until Ctrl-C)."
)
@connect_option
@_secure_option
def watch_cmd(run_id: str | None, connect: str, secure_dir: Path | None) -> None:
    """Live per-robot progress of a run, from any machine that reaches the Zenoh router."""
    from crossllm.watch import run_watch

    _as_launcher(secure_dir)
    sys.exit(run_watch(endpoints(connect), run_id, lambda line: click.echo(line)))


@main.command("stop")
@click.option("--run-id", required=True, help="The run to stop (its id, as in `crossllm watch`).")
@connect_option
@click.option(
    "--timeout", type=click.FloatRange(min=0.1), default=10.0, show_default=True, metavar="SECONDS",
    help="How long to wait for the world's answer.",
)  # fmt: skip
@click.option("--reason", default="crossllm stop", show_default=True, help="Recorded by the world.")
@_secure_option
def stop_cmd(run_id: str, connect: str, timeout: float, reason: str, secure_dir: Path | None) -> None:
    """Ask a run's world to stop cleanly at the next round commit (resume it later with
    `crossllm run --resume RUN_DIR`). Exit 0 accepted, 1 refused or no answer, 2 bad run id."""
    from contracts import keys
    from crossllm.launcher import request_stop
    from services.runtime import instance_name

    try:
        key = keys.world_stop(run_id)
    except ValueError as exc:
        _fail(str(exc))
        return
    _as_launcher(secure_dir)
    reply = request_stop(endpoints(connect), run_id, f"crossllm-stop-{instance_name()}", reason, timeout)
    if reply is None:
        click.echo(f"crossllm: no world answered {key} within {timeout:g} s (via {connect})", err=True)
        sys.exit(1)
    if not reply.accepted:
        click.echo(f"crossllm: the world of run {run_id} refused to stop: {reply.message}", err=True)
        sys.exit(1)
    click.echo(reply.message or f"run {run_id} stops at the next round commit")


@main.command()
def presets() -> None:
    """List the named presets and their factor values."""
    for name, factors in PRESETS.items():
        click.echo(f"{name}: " + ", ".join(f"{k}={v}" for k, v in factors.items()))


main.add_command(view)  # `crossllm view`: the live page of a run (crossllm/view/)

if __name__ == "__main__":
    main()
