"""What `crossllm run` runs: its configurations one after another (in this process, or each as
supervised services over Zenoh), or the resumption of a stopped or interrupted distributed run.

The command line only parses options into configurations and `RunSettings`, calls `run_configs`
or `resume_run`, and turns their exceptions into exit codes: `ConfigFailed` (1, or 128 + signal),
RunStopped (3), ResumeError, RunDirBusy, SecureProfileError and LocalLlmError (2: usage errors).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from crossllm.launch.launcher import RunInterrupted, launch_distributed
from crossllm.launch.local_llm import restart_local_llm
from crossllm.launch.processes import PRIVATE_ENDPOINT, DiskFull, LaunchFailed
from crossllm.launch.run_identity import LocalLlmRecord, read_run_identity
from crossllm.launch.run_lock import owning
from crossllm.launch.topology import Ros2Export
from crossllm.progress import ProgressDisplay, RunProgress, choose_mode
from services.health import is_disk_full
from services.run_dir import resolved_config_dict, summary_document
from shared.config import ExperimentConfig

if TYPE_CHECKING:
    from shared.llm.writers import PolicyWriter

Echo = Callable[[str], None]
"""Where a line for the person at the terminal goes (the command line's stderr)."""


@dataclass(frozen=True)
class RunSettings:
    """How `crossllm run` runs its configurations (what is not the configuration itself)."""

    in_process: bool = False
    endpoint: str = PRIVATE_ENDPOINT
    """A router of the run's own on a free port (port 0), unless `--endpoint` names a shared one."""
    run_timeout: float | None = None
    """None: sized from the run (`run_deadline_s`)."""
    secure_dir: Path | None = None
    quiet: bool = False
    robots_per_process: int = 1
    local_llm: LocalLlmRecord | None = None
    """The server `--llm local` started (run.json keeps it, so that --resume starts its like)."""
    ros2: Ros2Export | None = None
    """`--ros2`: the ROS 2 bridge (its domain, and with `--record` its ros2.mcap)."""
    record: bool = False
    """`--record`: the run's bus traffic into RUN_DIR/recording.mcap (services/recorder.py)."""


class ConfigFailed(Exception):
    """One configuration's distributed run did not finish: it failed (LaunchFailed, exit 1) or was
    interrupted (RunInterrupted, exit 128 + signal)."""

    def __init__(self, config: str, cause: LaunchFailed | RunInterrupted) -> None:
        self.config = config
        self.cause = cause
        self.exit_code = cause.exit_code if isinstance(cause, RunInterrupted) else 1
        if isinstance(cause, DiskFull):  # the line names the folder, and how to go on
            super().__init__(str(cause))
            return
        verb = "" if isinstance(cause, RunInterrupted) else " failed:"
        super().__init__(f"{config}{verb} {cause}")


def progress_display(cfg: ExperimentConfig, quiet: bool) -> ProgressDisplay:
    """One configuration's live progress: a bar on a terminal, a line per round elsewhere."""
    progress = RunProgress(cfg.config, cfg.rounds, [slot.robot_id for slot in cfg.robots])
    return ProgressDisplay(progress, choose_mode(quiet))


def run_configs(
    configs: Sequence[ExperimentConfig], writers: Sequence[PolicyWriter | None], base_id: str, out_dir: Path,
    settings: RunSettings, echo: Echo,
) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Run every configuration (its policy writer beside it: needed in-process only, where None is
    its `roster_writer`) and return their summaries. One
    configuration is run `base_id` in `out_dir`; several are `<base_id>-<config>` in
    `out_dir/<config>`, with a summary.json of them all in `out_dir`."""
    with owning(out_dir):  # the whole invocation owns its directory (run_lock)
        return _run_configs(configs, writers, base_id, out_dir, settings, echo)


def _run_configs(
    configs: Sequence[ExperimentConfig], writers: Sequence[PolicyWriter | None], base_id: str, out_dir: Path,
    settings: RunSettings, echo: Echo,
) -> dict[str, dict[str, Any]]:  # fmt: skip
    several = len(configs) > 1
    summaries: dict[str, dict[str, Any]] = {}
    for cfg, writer in zip(configs, writers, strict=True):
        rid = f"{base_id}-{cfg.config}" if several else base_id
        target = out_dir / cfg.config if several else out_dir
        started = time.perf_counter()
        display = progress_display(cfg, settings.quiet)
        try:
            if settings.in_process:
                summaries[cfg.config] = _in_process(cfg, writer, rid, target, display)
            else:
                summaries[cfg.config] = _launch(cfg, rid, target, settings, display, resume=False)
        finally:
            display.close()
        s = summaries[cfg.config]
        echo(
            f"{cfg.config}: {s['successes']}/{s['records']} successes, median {s['median']}, "
            f"{time.perf_counter() - started:.1f} s -> {target}"
        )
    if several:
        from shared.exports import render_json
        from shared.llm.advisor import describe_advisor

        advisors = {cfg.config: describe_advisor(resolved_config_dict(cfg)) for cfg in configs}
        doc = summary_document(base_id, configs[0].seed, summaries, advisors)
        (out_dir / "summary.json").write_bytes(render_json(doc))
    return summaries


def _in_process(
    cfg: ExperimentConfig, writer: PolicyWriter | None, run_id: str, target: Path, display: ProgressDisplay
) -> dict[str, Any]:
    """One configuration in this process (the engine is imported here: a distributed run needs none
    of it)."""
    from services.llm_writers import roster_writer
    from services.run_dir import write_run
    from services.tracking import track_result
    from shared.experiment import run_experiment

    with owning(target):
        result = run_experiment(cfg, writer or roster_writer(cfg), run_id, display.on_round)
        summary = write_run(target, result)
        track_result(result, target)
    return summary


def resume_run(run_dir: Path, settings: RunSettings, echo: Echo) -> tuple[ExperimentConfig, dict[str, Any]]:
    """`crossllm run --resume RUN_DIR`: the same run id, configuration and directory, services
    started again; the metrics store and the checkpoints carry the run on from its last commit.
    A `--llm local` run gets a local LLM server again, with the slots it had, on a new port.
    Returns the configuration run and its summary."""
    if not run_dir.is_dir():
        read_run_identity(run_dir)  # ResumeError: no such directory (not created by a lock)
    started = time.perf_counter()
    with contextlib.ExitStack() as stack:
        stack.enter_context(owning(run_dir))  # a live run's directory: refused before anything is read
        identity = read_run_identity(run_dir)
        cfg = identity.config
        local = None
        if identity.local_llm is not None:
            cfg, local = restart_local_llm(stack, identity.local_llm, cfg, run_dir, echo)
        display = progress_display(cfg, settings.quiet)
        try:
            summary = _launch(cfg, identity.run_id, run_dir, settings, display, resume=True, local_llm=local)
        finally:
            display.close()
    echo(
        f"{cfg.config}: {summary['successes']}/{summary['records']} successes, median {summary['median']}, "
        f"{time.perf_counter() - started:.1f} s (resumed) -> {run_dir}"
    )
    return cfg, summary


def _launch(
    cfg: ExperimentConfig, run_id: str, target: Path, settings: RunSettings, display: ProgressDisplay,
    *, resume: bool, local_llm: LocalLlmRecord | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One distributed run; ConfigFailed when it failed or was interrupted. `local_llm`: the server
    of a `--llm local` run (by default the one `--llm local` started)."""
    if local_llm is None:
        local_llm = settings.local_llm
    if local_llm is not None and (
        cfg.llm.endpoint is None or cfg.llm.endpoint.base_url != local_llm.base_url
    ):
        local_llm = None  # the user's --set moved the endpoint elsewhere: no local server to restart

    def notify(line: str) -> None:
        display.write(f"crossllm: {line}")

    try:
        return launch_distributed(
            cfg, run_id, target, settings.endpoint, settings.run_timeout, notify=notify,
            resume=resume, handle_signals=True, secure_dir=settings.secure_dir, progress=display,
            local_llm=local_llm, robots_per_process=settings.robots_per_process, ros2=settings.ros2,
            record=settings.record,
        )  # fmt: skip
    except (LaunchFailed, RunInterrupted) as exc:
        raise ConfigFailed(cfg.config, exc) from exc
    except OSError as exc:  # a write of the launcher's own (run.json, its logs): no traceback
        if not is_disk_full(exc):
            raise
        raise ConfigFailed(cfg.config, DiskFull(target)) from exc
