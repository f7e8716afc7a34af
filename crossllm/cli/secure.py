"""`crossllm secure init`: the secure deployment profile (crossllm/secure.py)."""

from __future__ import annotations

from pathlib import Path

import click

from crossllm.cli.options import fail
from services.runtime import endpoints


@click.group("secure")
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
        fail(str(exc))
    names = ", ".join(i.name for i in profile.identities)
    scope = f"run {run_id}" if run_id else "any run"
    rules = len(profile.acl["rules"])
    click.echo(f"secure profile for {scope} in {directory.resolve()}: identities {names}; "
               f"{rules} ACL rules in {directory / 'router' / 'router.json5'}")  # fmt: skip
