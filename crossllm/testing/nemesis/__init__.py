"""The nemeses: faults injected into real runs, and the checkers that hold the runs to their reference.

- `suite` (`python -m crossllm.testing.nemesis`, `make chaos`): kill -9, SIGSTOP and router restarts
  against short distributed runs; `observe` finds a run's processes and tails its world.log;
  `checker` compares a run's exports with the reference's row by row.
- `flood` (`python -m crossllm.testing.nemesis.flood`): hostile messages on every key of one run.
- `llm_faults` (`python -m crossllm.testing.nemesis.llm_faults`, `make llm-faults`): hostile LLM
  replies at volume against in-process runs, every call checked.

Test harness only: nothing in contracts/, shared/, services/ or the rest of crossllm/ imports it.
"""

from crossllm.testing.nemesis.checker import FileDiff, check_run
from crossllm.testing.nemesis.observe import LogTail, progress_after, service_pids
from crossllm.testing.nemesis.suite import (
    KINDS,
    Fault,
    RunResult,
    Workload,
    check_against,
    fault_schedule,
    main,
    parse_kinds,
    run_line,
    run_suite,
    run_workload,
    table,
)

__all__ = [
    "KINDS",
    "Fault",
    "FileDiff",
    "LogTail",
    "RunResult",
    "Workload",
    "check_against",
    "check_run",
    "fault_schedule",
    "main",
    "parse_kinds",
    "progress_after",
    "run_line",
    "run_suite",
    "run_workload",
    "service_pids",
    "table",
]
