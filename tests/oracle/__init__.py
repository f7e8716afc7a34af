"""An independent test oracle: a run directory's exports re-derived from SPEC and config.json.

Imports only the standard library, numpy and itself: nothing of crossllm (tests/unit/test_oracle.py
asserts it), so a wrong rule in the world, rewards, UCB, policy, metrics or learning code shows up
as a disagreement instead of being reproduced. Entry points: `check_run(path) -> Verdict` and
`report_problems(report_md, {config: oracle_summary})`.
"""

from tests.oracle.check import Verdict, check_run, report_problems
from tests.oracle.exports import OracleInputError

__all__ = ["OracleInputError", "Verdict", "check_run", "report_problems"]
