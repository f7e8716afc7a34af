"""The secure profile's identity of a process (`crossllm secure init`, crossllm/secure.py): its
mTLS files and usrpwd credentials, from a profile directory or explicit files (pure: no zenoh
import; services/bus/zenoh_bus.py builds the session configuration from them)."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.bus.core import BusError

SECURE_DIR_ENV = "CROSSLLM_SECURE_DIR"
"""The profile directory, or one identity's directory of it (what a container mounts)."""
IDENTITY_ENV = "CROSSLLM_IDENTITY"
"""Which identity of the profile this process is (world, board, metrics, launcher, r1, ...)."""
TLS_ENV = {"root_ca": "ZENOH_TLS_ROOT_CA", "cert": "ZENOH_TLS_CERT", "key": "ZENOH_TLS_KEY"}
"""Explicit files instead of (or over) the profile directory's; with ZENOH_USER and
ZENOH_PASSWORD_FILE (or ZENOH_PASSWORD). Passwords are read from files or the environment only."""


class SecureConfigError(BusError):
    """The secure profile's settings are missing or wrong (a configuration error, not a fault)."""


@dataclass(frozen=True)
class Credentials:
    """One identity of the secure profile: its mTLS files and its usrpwd user and password."""

    identity: str
    root_ca: str
    cert: str
    key: str
    user: str
    password: str = field(repr=False)
    role: str | None = None
    slot: int | None = None  # a robot identity's roster slot (it must pin it: ROBOT_SLOT)

    @classmethod
    def load(cls, directory: str | Path, identity: str | None = None) -> Credentials:
        """The identity's files in a profile (`directory/identity/`) or in its own directory."""
        base = Path(directory)
        if identity and (base / identity / "cert.pem").is_file():
            base = base / identity
        elif not (base / "cert.pem").is_file():
            what = f"no identity {identity!r} in it" if identity else f"set {IDENTITY_ENV}"
            raise SecureConfigError(f"{SECURE_DIR_ENV}={directory}: not a secure profile directory ({what})")
        meta: dict[str, Any] = {}
        with contextlib.suppress(OSError, ValueError):
            meta = json.loads((base / "identity.json").read_text(encoding="utf-8"))
        name = str(meta.get("name") or identity or base.name)
        if identity and name != identity:
            raise SecureConfigError(f"{base} holds identity {name!r}, not {identity!r}")
        user = _read_secret(base / "user", "user") if (base / "user").is_file() else name
        slot = meta.get("slot")
        return cls(name, str(base / "ca.pem"), str(base / "cert.pem"), str(base / "key.pem"), user,
                   _read_secret(base / "password", "password"), meta.get("role"),
                   int(slot) if slot is not None else None)  # fmt: skip

    def transport(self) -> dict[str, Any]:
        """The `transport` section of a client session: TLS with a client certificate, usrpwd."""
        for what, path in (("CA certificate", self.root_ca), ("certificate", self.cert), ("key", self.key)):
            if not Path(path).is_file():
                raise SecureConfigError(f"secure profile of {self.identity}: no {what} at {path}")
        tls = {"root_ca_certificate": self.root_ca, "connect_certificate": self.cert,
               "connect_private_key": self.key, "enable_mtls": True,
               "verify_name_on_connect": True}  # fmt: skip
        return {"link": {"tls": tls}, "auth": {"usrpwd": {"user": self.user, "password": self.password}}}


def _read_secret(path: Path, what: str) -> str:
    try:
        value = path.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise SecureConfigError(f"cannot read the {what} file {path}: {exc}") from exc
    if not value:
        raise SecureConfigError(f"the {what} file {path} is empty")
    return value


def credentials_from_env(env: Mapping[str, str] | None = None) -> Credentials | None:
    """This process's identity: CROSSLLM_SECURE_DIR (+ CROSSLLM_IDENTITY), each file overridable
    by ZENOH_TLS_ROOT_CA / ZENOH_TLS_CERT / ZENOH_TLS_KEY / ZENOH_USER / ZENOH_PASSWORD_FILE /
    ZENOH_PASSWORD; None when none of them is set (the plain profile)."""
    env = os.environ if env is None else env
    directory, identity = env.get(SECURE_DIR_ENV), env.get(IDENTITY_ENV) or None
    explicit = {name: env[var] for name, var in TLS_ENV.items() if env.get(var)}
    if not directory and not explicit:
        return None
    if directory:
        base = Credentials.load(directory, identity)
    else:
        missing = [var for name, var in TLS_ENV.items() if name not in explicit]
        if missing:
            raise SecureConfigError(f"TLS needs {', '.join(missing)} too (or {SECURE_DIR_ENV})")
        if env.get("ZENOH_PASSWORD_FILE"):
            password = _read_secret(Path(env["ZENOH_PASSWORD_FILE"]), "password")
        elif env.get("ZENOH_PASSWORD"):
            password = env["ZENOH_PASSWORD"]
        else:
            raise SecureConfigError("the secure profile needs ZENOH_PASSWORD_FILE (or ZENOH_PASSWORD)")
        user = env.get("ZENOH_USER") or identity
        if not user:
            raise SecureConfigError(f"the secure profile needs ZENOH_USER (or {IDENTITY_ENV})")
        return Credentials(user, explicit["root_ca"], explicit["cert"], explicit["key"], user, password)
    password = base.password
    if env.get("ZENOH_PASSWORD_FILE"):
        password = _read_secret(Path(env["ZENOH_PASSWORD_FILE"]), "password")
    elif env.get("ZENOH_PASSWORD"):
        password = env["ZENOH_PASSWORD"]
    return Credentials(
        base.identity, explicit.get("root_ca", base.root_ca), explicit.get("cert", base.cert),
        explicit.get("key", base.key), env.get("ZENOH_USER") or base.user, password, base.role, base.slot,
    )  # fmt: skip


def require_tls(endpoints: Sequence[str], who: str) -> None:
    plain = [e for e in endpoints if not e.startswith("tls/")]
    if plain:
        raise SecureConfigError(
            f"{who}: the secure profile talks TLS only; use tls/HOST:PORT endpoints, not {', '.join(plain)}"
        )


def check_robot_pin(secure: Credentials | None, env: Mapping[str, str] | None = None) -> None:
    """A robot identity is one robot id: its process must pin that robot's slot (ROBOT_SLOT)."""
    if secure is None or secure.role != "robot":
        return
    env = os.environ if env is None else env
    pinned = env.get("ROBOT_SLOT", "").strip()
    if not pinned:
        raise SecureConfigError(
            f"the secure profile's identity {secure.identity} belongs to one robot: pin its slot with "
            f"ROBOT_SLOT={secure.slot} (a robot that claims any free slot would need every robot's identity)"
        )
    if secure.slot is not None and pinned != str(secure.slot):
        raise SecureConfigError(
            f"identity {secure.identity} is roster slot {secure.slot}, but ROBOT_SLOT={pinned}"
        )
