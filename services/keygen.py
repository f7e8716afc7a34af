"""The run key's one-shot service: `python -m services.keygen` (what `crossllm serve keygen`
executes) writes a run key (32 random bytes, mode 0600 from its creation, services/bus/signing.py)
where the others read it, CROSSLLM_RUN_KEY_FILE. Compose runs it before every other service on a
shared volume; the local launcher needs no such service (it creates RUN_DIR/run.key itself).

With `--keep` an existing valid key stays (a `docker compose up -d` that resumes a run restarts
only some services: they must keep speaking with one key); without it a fresh key replaces it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from services import runtime
from services.bus.signing import KEY_FILE_ENV, RunKeyError, create_key_file, load_key


def serve(path: Path, keep: bool) -> int:
    if keep and path.exists():
        try:
            load_key(path)
        except RunKeyError as exc:
            runtime.log.error("%s", exc)
            return runtime.EXIT_USAGE
        runtime.log.info("run key %s kept", path)
        return runtime.EXIT_DONE
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        create_key_file(path)
    except OSError as exc:
        runtime.log.error("cannot write the run key %s: %s", path, exc.strerror or exc)
        return runtime.EXIT_USAGE
    runtime.log.info("run key %s written (mode 0600)", path)  # where, never what
    return runtime.EXIT_DONE


@click.command(context_settings=runtime.CONTEXT)
@click.option("--key-file", envvar=KEY_FILE_ENV, required=True,
              type=click.Path(path_type=Path, dir_okay=False),
              help=f"Where to write the run key [{KEY_FILE_ENV}].")  # fmt: skip
@click.option("--keep", envvar="CROSSLLM_KEEP_RUN_KEY", is_flag=True,
              help="Keep a valid key already there [CROSSLLM_KEEP_RUN_KEY].")  # fmt: skip
@runtime.log_option
def main(key_file: Path, keep: bool, log_level: str) -> None:
    """Write the run key every service of a deployment signs with."""
    runtime.setup_logging(log_level)
    sys.exit(serve(key_file, keep))


if __name__ == "__main__":
    main()
