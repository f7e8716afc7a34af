"""zenohd's command line in front of `crossllm serve router` (services/router.py): the stand-in for the
official `eclipse/zenoh` image where no registry is reachable (deploy/compose/e2e.sh builds it under
that name). docker-compose.yml's `zenoh` service runs `--listen tcp/0.0.0.0:7447
--no-multicast-scouting --rest-http-port none`; every other zenohd flag is refused by name.
"""

from __future__ import annotations

import argparse
import os
import sys


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="zenohd (crossllm serve router)", allow_abbrev=False)
    parser.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable or comma-separated)")  # fmt: skip
    parser.add_argument("--no-multicast-scouting", action="store_true",
                        help="accepted: the crossllm router never scouts")  # fmt: skip
    parser.add_argument("--rest-http-port", default="none", metavar="PORT",
                        help="only 'none' (the crossllm router has no REST plugin)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.rest_http_port != "none":
        parser.error(f"--rest-http-port {args.rest_http_port!r}: this router has no REST plugin, give 'none'")
    listen = ",".join(e for item in args.listen for e in item.split(",") if e) or "tcp/0.0.0.0:7447"
    command = ["crossllm", "serve", "router", "--listen", listen]
    print(f"zenohd stand-in: {' '.join(command)}", file=sys.stderr, flush=True)
    os.execvp(command[0], command)
    return 127  # not reached: execvp replaces the process or raises


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
