"""`python -m tests.oracle RUN_DIR...`: check run directories against the oracle; exit 1 on a problem."""

from __future__ import annotations

import sys
from pathlib import Path

from tests.oracle.check import check_run
from tests.oracle.exports import OracleInputError


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: python -m tests.oracle RUN_DIR...", file=sys.stderr)
        return 2
    status = 0
    for arg in argv:
        try:
            verdict = check_run(Path(arg))
        except OracleInputError as exc:
            print(f"{arg}: {exc}", file=sys.stderr)
            status = 2
            continue
        print(verdict.text(limit=50))
        status = max(status, 1 if verdict.problems else 0)
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
