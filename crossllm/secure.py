"""`crossllm secure init DIR`: the secure deployment profile (issue #9).

One directory holds everything a secured deployment needs: a certificate authority, the router's
certificate (SAN 127.0.0.1, localhost and the compose/Kubernetes service names), one client
certificate, key and random password per identity (world, board, metrics, launcher, r1..rN), the
router's usrpwd dictionary and its Zenoh configuration with an `access_control` section that
denies by default. Every file is written 0600, every directory 0700.

    DIR/ca.pem, DIR/ca.key              the CA (keep ca.key offline once the profile is made)
    DIR/router/{ca,cert}.pem, key.pem   the router's TLS identity (mTLS: it verifies clients)
    DIR/router/users.txt                `user:password` per line (Zenoh's usrpwd dictionary_file)
    DIR/router/router.json5             the router's Zenoh configuration (TLS, usrpwd, ACL)
    DIR/<identity>/{ca,cert}.pem, key.pem, user, password
    DIR/manifest.json                   run scope, identities, roles, robot slots
    DIR/k8s-secrets.yaml                the same files as Kubernetes Secrets (deploy/k8s/secure/)

Each DIR/<identity>/ is self-contained: it is what one service mounts (compose, Kubernetes). A
service finds its files through CROSSLLM_SECURE_DIR (the profile or its own identity directory)
and CROSSLLM_IDENTITY (services/bus/zenoh_bus.py); the router through CROSSLLM_SECURE_DIR alone.

The ACL is derived from the topic map (`contracts.registry.TOPICS`): the producer of a topic may
put on it (a robot only on its own per-robot keys), its consumers may subscribe to it and receive
it, a query's producer may declare the queryable and reply, its consumers may query. A subject
is matched by its certificate's common name AND its username over TLS links, so both the key and
the password of an identity are needed to act as it.
"""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import json
import os
import secrets
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from contracts import keys
from contracts.registry import TOPICS, Topic

SERVICES = ("world", "board", "metrics", "launcher")
"""The non-robot identities; `launcher` is also `crossllm watch` and `crossllm stop`."""
ROUTER = "router"
ROUTER_NAMES = ("localhost", "router", "zenoh")
"""DNS names in the router certificate: loopback, and the service name in compose and Kubernetes
(`router`, and `zenoh`, the name the plain profile gives it)."""
DEFAULT_ROBOTS = 3
DEFAULT_DAYS = 365
DEFAULT_LISTEN = "tls/127.0.0.1:7447"
MANIFEST = "manifest.json"
K8S_SECRETS = "k8s-secrets.yaml"
USERS_FILE = "users.txt"
ROUTER_CONFIG = "router.json5"

ANYONE = "anyone"
# The consumer names TOPICS uses that are not identities of their own.
CONSUMER_ALIASES = {"watch": "launcher", "crossllm stop": "launcher", "launcher": "launcher"}
EVERY_SERVICE = "every service"  # a producer column: each service on its own key (its rejection counts)
# Liveliness: every service holds a token under alive/; the world watches every token (and metrics,
# for the last rejection reports of the services as they exit: services/metrics.py), the others
# the world's (runtime.world_watchdog). Not in TOPICS: tokens carry no message.
PRESENCE_WATCH = {"world": "all", "board": "world", "metrics": "all", "robot": "world"}

Flow = Literal["ingress", "egress"]
_PLACEHOLDER_RUN = "_"
_PLACEHOLDER_ROBOT = "_robot_"


class SecureError(ValueError):
    """The profile cannot be made as asked (bad roster size, directory not empty)."""


@dataclass(frozen=True)
class Identity:
    """One authenticated principal: certificate common name = username = `name`."""

    name: str
    role: str  # world, board, metrics, launcher, robot
    slot: int | None = None  # robots: the roster slot this identity must pin (ROBOT_SLOT)


def identities(robots: int = DEFAULT_ROBOTS) -> list[Identity]:
    """world, board, metrics, launcher and r1..rN (slot i is robot r{i+1}, as generated_roster)."""
    if not 1 <= robots <= 64:
        raise SecureError(f"--robots must be between 1 and 64, got {robots}")
    out = [Identity(name, name) for name in SERVICES]
    out += [Identity(f"r{i + 1}", "robot", i) for i in range(robots)]
    return out


# -- the ACL, from the topic map --------------------------------------------------------------
def _roles(names: str) -> set[str]:
    """TOPICS' consumer column (`robot, board, watch`) as identity roles; `anyone` kept."""
    out = set()
    for raw in names.split(","):
        name = raw.strip()
        if name:
            out.add(CONSUMER_ALIASES.get(name, name))
    return out


def _tail(topic: Topic) -> str:
    """The pattern after `crossllm/@v1/*/`."""
    return topic.pattern.split("/", 3)[3]


def consumers(topic: Topic) -> set[str]:
    return _roles(topic.consumers)


def _per_robot(tail: str) -> bool:
    """True when the pattern's one `*` chunk is a robot id (robot/*/action, board/summary/*)."""
    if tail.count("*") != 1:
        return False
    key = f"{keys.SPACE}/{_PLACEHOLDER_RUN}/{tail.replace('*', _PLACEHOLDER_ROBOT)}"
    try:
        return keys.robot_of(key) == _PLACEHOLDER_ROBOT
    except ValueError:
        return False


def _key(tail: str, run_id: str | None, who: Identity | None) -> str:
    """A topic's key expression scoped to one run (or `*`) and, for a robot, to its own id."""
    run = keys.check_chunk(run_id, "run id") if run_id else keys.ANY
    if who is not None and who.role == "robot" and _per_robot(tail):
        tail = tail.replace("*", who.name)
    return f"{keys.SPACE}/{run}/{tail}"


def _run_key(builder_key: str, run_id: str | None) -> str:
    """A key built for the placeholder run, moved to `run_id` (or every run)."""
    one = f"{keys.SPACE}/{_PLACEHOLDER_RUN}/"
    assert builder_key.startswith(one), builder_key
    return f"{keys.SPACE}/{run_id or keys.ANY}/{builder_key[len(one) :]}"


@dataclass
class Grants:
    """What one identity may do: (message, flow) -> key expressions."""

    by_action: dict[tuple[str, Flow], set[str]] = field(default_factory=dict)

    def add(self, messages: Iterable[str], flow: Flow, key: str) -> None:
        for message in messages:
            self.by_action.setdefault((message, flow), set()).add(key)

    def keys_for(self, message: str, flow: Flow) -> set[str]:
        return self.by_action.get((message, flow), set())


def service_name(who: Identity) -> str:
    """The name a service reports under (`keys.telemetry_rejections`): robots as `robot.<id>`."""
    return f"robot.{who.name}" if who.role == "robot" else who.name


def grants(who: Identity, run_id: str | None = None) -> Grants:
    """Every permission of `who`, derived from TOPICS (plus the liveliness tokens)."""
    g = Grants()
    for topic in TOPICS:
        tail = _tail(topic)
        key = _key(tail, run_id, who)
        pattern = _key(tail, run_id, None)  # every robot's: how subscribers declare themselves
        produces = topic.producer == who.role
        own = key
        if topic.producer == EVERY_SERVICE and who.role != "launcher":  # on its own key only
            produces = True
            own = _key(tail.replace("*", service_name(who)), run_id, None)
        consumes = ANYONE in consumers(topic) or who.role in consumers(topic)
        if topic.kind == "pub":
            if produces:
                g.add(["put"], "ingress", own)
                # a publisher learns of its subscribers (the client sends nothing on a key it knows
                # no subscriber of), declared as they subscribed: `robot/*/joined`, not its own key
                g.add(["declare_subscriber"], "egress", pattern)
            if consumes:
                g.add(["declare_subscriber"], "ingress", key)
                g.add(["put"], "egress", key)
        else:
            if produces:  # the queryable: declared by it, queries to it, its replies
                g.add(["declare_queryable", "reply"], "ingress", key)
                g.add(["query"], "egress", key)
            if consumes:  # a querier: its queries, the replies to it
                g.add(["query"], "ingress", key)
                g.add(["reply"], "egress", key)
                g.add(["declare_queryable"], "egress", pattern)
    token_key = keys.alive(_PLACEHOLDER_RUN, who.role, who.name if who.role == "robot" else None)
    if who.role != "launcher":
        g.add(["liveliness_token"], "ingress", _run_key(token_key, run_id))
    if who.role != "launcher":  # the wire-version check of every service (services/bus/zenoh_tap.py)
        run = run_id or keys.ANY
        g.add(
            ["liveliness_token"],
            "ingress",
            keys.wire_token(_PLACEHOLDER_RUN, who.role).replace(f"/{_PLACEHOLDER_RUN}/", f"/{run}/", 1),
        )
        for tokens in (keys.wire_tokens, keys.legacy_tokens):
            key = tokens(_PLACEHOLDER_RUN).replace(f"/{_PLACEHOLDER_RUN}/", f"/{run}/", 1)
            g.add(["liveliness_query"], "ingress", key)
            g.add(["liveliness_token"], "egress", key)
    watched = PRESENCE_WATCH.get(who.role)
    if watched is not None:
        one = _PLACEHOLDER_RUN
        key = _run_key(keys.alive_all(one) if watched == "all" else keys.alive(one, watched), run_id)
        g.add(["declare_liveliness_subscriber", "liveliness_query"], "ingress", key)
        g.add(["liveliness_token"], "egress", key)
    return g


def acl_config(people: Sequence[Identity], run_id: str | None = None) -> dict[str, Any]:
    """The router's `access_control` section: default deny, one subject per identity (its
    certificate common name and its username, over TLS), one rule per (identity, flow) and
    allowed message set, one policy per identity."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for who in people:
        g = grants(who, run_id)
        grouped: dict[tuple[Flow, tuple[str, ...]], set[str]] = {}
        # one rule per (flow, key set): messages that share their keys share a rule
        by_flow_key: dict[tuple[Flow, str], set[str]] = {}
        for (message, flow), key_set in g.by_action.items():
            for key in key_set:
                by_flow_key.setdefault((flow, key), set()).add(message)
        for (flow, key), message_set in by_flow_key.items():
            grouped.setdefault((flow, tuple(sorted(message_set))), set()).add(key)
        ids = []
        for n, ((flow, messages), key_set) in enumerate(sorted(grouped.items())):
            rule_id = f"{who.name}-{flow}-{n}"
            ids.append(rule_id)
            rules.append({"id": rule_id, "permission": "allow", "flows": [flow],
                          "messages": list(messages), "key_exprs": sorted(key_set)})  # fmt: skip
        subject_id = f"subject-{who.name}"
        subjects.append({"id": subject_id, "cert_common_names": [who.name], "usernames": [who.name],
                         "link_protocols": ["tls"]})  # fmt: skip
        policies.append({"id": f"policy-{who.name}", "rules": ids, "subjects": [subject_id]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}  # fmt: skip


def allowed(acl: dict[str, Any], identity: str, message: str, flow: Flow, key: str) -> bool:
    """Whether `acl` lets `identity` do `message` on `key` in `flow` (Zenoh's decision: some
    allowing rule's key expression includes `key`; the default denies). For tests and docs."""
    subjects = {s["id"] for s in acl["subjects"] if identity in s.get("cert_common_names", ())}
    rule_ids = {r for p in acl["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    for rule in acl["rules"]:
        applies = rule["id"] in rule_ids and message in rule["messages"] and flow in rule["flows"]
        if applies and any(_includes(pattern, key) for pattern in rule["key_exprs"]):
            return bool(rule["permission"] == "allow")
    return bool(acl["default_permission"] == "allow")


def _includes(pattern: str, key: str) -> bool:
    """Zenoh's inclusion: every key `key` (a key or a pattern) matches, `pattern` matches."""
    return _incl(tuple(pattern.split("/")), tuple(key.split("/")))


def _incl(p: tuple[str, ...], k: tuple[str, ...]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_incl(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k or k[0] == "**":
        return False
    if p[0] == "*":
        return _incl(p[1:], k[1:])
    return p[0] == k[0] and _incl(p[1:], k[1:])


# -- certificates -------------------------------------------------------------------------------
def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "crossllm"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])  # fmt: skip


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _usage(ca: bool) -> x509.KeyUsage:
    """A CA signs certificates; a leaf signs its TLS handshakes (ECDSA: digital signature only)."""
    return x509.KeyUsage(
        digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
        key_agreement=False, key_cert_sign=ca, crl_sign=ca, encipher_only=False, decipher_only=False,
    )  # fmt: skip


def _ca(days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    now = dt.datetime.now(dt.UTC)
    name = _name("crossllm secure profile CA")
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage(ca=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _leaf(
    ca_key: ec.EllipticCurvePrivateKey, ca: x509.Certificate, common_name: str, server: bool, days: int
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    now = dt.datetime.now(dt.UTC)
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_usage(ca=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
    )
    if server:
        names: list[x509.GeneralName] = [x509.DNSName(n) for n in ROUTER_NAMES]
        names.append(x509.IPAddress(ipaddress.ip_address("127.0.0.1")))
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


# -- writing the profile ------------------------------------------------------------------------
def _write(path: Path, data: bytes | str) -> None:
    """A file readable by its owner only, created so (never world-readable, not even briefly)."""
    raw = data.encode() if isinstance(data, str) else data
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, raw)
    finally:
        os.close(fd)


def _mkdir(path: Path) -> Path:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    path.chmod(0o700)
    return path


def router_config(
    directory: Path, acl: dict[str, Any], listen: Sequence[str] = (DEFAULT_LISTEN,)
) -> dict[str, Any]:
    """The router's Zenoh configuration: mTLS listener, usrpwd dictionary, ACL. The paths are
    absolute for `directory`; `crossllm serve router` re-points them where the profile is mounted."""
    r = directory.resolve() / ROUTER
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(r / "ca.pem"),
                    "listen_certificate": str(r / "cert.pem"),
                    "listen_private_key": str(r / "key.pem"),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            },
            "auth": {"usrpwd": {"dictionary_file": str(r / USERS_FILE)}},
        },
        "access_control": acl,
    }


@dataclass(frozen=True)
class Profile:
    directory: Path
    run_id: str | None
    identities: tuple[Identity, ...]
    acl: dict[str, Any]

    def identity_dir(self, name: str) -> Path:
        return self.directory / name


def init_profile(
    directory: Path,
    robots: int = DEFAULT_ROBOTS,
    run_id: str | None = None,
    days: int = DEFAULT_DAYS,
    listen: Sequence[str] = (DEFAULT_LISTEN,),
    force: bool = False,
) -> Profile:
    """Generate the whole profile into `directory` (see the module docstring)."""
    people = identities(robots)
    if run_id is not None:
        keys.check_chunk(run_id, "run id")
    if days < 1:
        raise SecureError(f"--days must be positive, got {days}")
    if directory.exists() and any(directory.iterdir()):
        if not force:
            raise SecureError(f"{directory} is not empty (a profile is there already?); --force replaces it")
        if not (directory / MANIFEST).is_file():
            raise SecureError(f"{directory} is not empty and holds no secure profile: not replacing it")
        shutil.rmtree(directory)  # a profile: nothing of the old one (keys, identities) survives
    _mkdir(directory)
    ca_key, ca = _ca(days)
    ca_pem = _cert_pem(ca)
    _write(directory / "ca.pem", ca_pem)
    _write(directory / "ca.key", _key_pem(ca_key))
    router_dir = _mkdir(directory / ROUTER)
    key, cert = _leaf(ca_key, ca, ROUTER, server=True, days=days)
    _write(router_dir / "ca.pem", ca_pem)
    _write(router_dir / "cert.pem", _cert_pem(cert))
    _write(router_dir / "key.pem", _key_pem(key))
    users = []
    for who in people:
        where = _mkdir(directory / who.name)
        key, cert = _leaf(ca_key, ca, who.name, server=False, days=days)
        password = secrets.token_urlsafe(24)  # [A-Za-z0-9_-]: no ':' or space (the file's syntax)
        _write(where / "ca.pem", ca_pem)
        _write(where / "cert.pem", _cert_pem(cert))
        _write(where / "key.pem", _key_pem(key))
        _write(where / "user", who.name + "\n")
        _write(where / "password", password + "\n")
        _write(where / "identity.json", json.dumps({"name": who.name, "role": who.role, "slot": who.slot,
                                                    "run_id": run_id}) + "\n")  # fmt: skip
        users.append(f"{who.name}:{password}")
    _write(router_dir / USERS_FILE, "\n".join(users) + "\n")
    acl = acl_config(people, run_id)
    _write(router_dir / ROUTER_CONFIG, json.dumps(router_config(directory, acl, listen), indent=2) + "\n")
    manifest = {
        "run_id": run_id,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "valid_days": days,
        "identities": {w.name: {"role": w.role, "slot": w.slot} for w in people},
    }
    _write(directory / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    _write(directory / K8S_SECRETS, k8s_secrets(directory, [ROUTER, *(w.name for w in people)]))
    return Profile(directory, run_id, tuple(people), acl)


def k8s_secrets(directory: Path, names: Sequence[str], namespace: str = "crossllm") -> str:
    """One Kubernetes Secret per identity (and the router), `crossllm-secure-<name>`, holding the
    files of DIR/<name>/: what deploy/k8s/secure/ mounts at /secure. `kubectl apply -f` it."""
    docs = []
    for name in names:
        lines = [
            "apiVersion: v1",
            "kind: Secret",
            "metadata:",
            f"  name: crossllm-secure-{name}",
            f"  namespace: {namespace}",
            "  labels:",
            "    app.kubernetes.io/part-of: crossllm",
            "    crossllm/profile: secure",
            "type: Opaque",
            "data:",
        ]
        for path in sorted((directory / name).iterdir()):
            lines.append(f"  {path.name}: {base64.b64encode(path.read_bytes()).decode()}")
        docs.append("\n".join(lines) + "\n")
    header = "# Generated by `crossllm secure init`: the profile's Secrets (keys, passwords: keep private)\n"
    return header + "---\n".join(docs)


def load_manifest(directory: Path) -> dict[str, Any]:
    try:
        doc: dict[str, Any] = json.loads((directory / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SecureError(f"{directory} is not a secure profile (crossllm secure init): {exc}") from exc
    return doc


def check_profile(directory: Path, run_id: str, robot_ids: Sequence[str]) -> dict[str, Any]:
    """The manifest of a profile usable for `run_id` with these robots (SecureError says why not)."""
    doc = load_manifest(directory)
    scope = doc.get("run_id")
    if scope is not None and scope != run_id:
        raise SecureError(f"the secure profile {directory} is for run {scope!r}, not {run_id!r}")
    people = doc.get("identities", {})
    missing = [r for r in (*SERVICES, *robot_ids) if r not in people]
    if missing:
        raise SecureError(
            f"the secure profile {directory} has no identity for {', '.join(missing)} "
            f"(crossllm secure init --robots N makes r1..rN)"
        )
    for slot, rid in enumerate(robot_ids):
        if people[rid].get("slot") != slot:
            raise SecureError(f"robot {rid} is slot {slot} of the roster but slot {people[rid].get('slot')} "
                              f"in the secure profile {directory}")  # fmt: skip
    try:
        people_now = [Identity(n, p["role"], p.get("slot")) for n, p in people.items()]
    except (KeyError, TypeError, AttributeError) as exc:
        raise SecureError(f"the secure profile {directory} has a malformed manifest ({exc!r})") from exc
    _check_rules(directory, people_now, scope)
    return doc


def _check_rules(directory: Path, people: Sequence[Identity], run_id: str | None) -> None:
    """The router's access rules must be the ones this version writes: a profile made before a topic
    was added (the evaluation topics of issue #11, say) would deny it, and the run would stall on a
    silently dropped message instead of failing here with the remedy."""
    path = directory / ROUTER / ROUTER_CONFIG
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))["access_control"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SecureError(f"the secure profile {directory}: {path} is unreadable ({exc!r})") from exc
    current = acl_config(people, run_id)
    if stored == current:
        return

    def grants_of(acl: Any) -> set[tuple[str, str, str, str]]:  # (rule owner, flow, message, key)
        out: set[tuple[str, str, str, str]] = set()
        for rule in acl.get("rules", []) if isinstance(acl, dict) else []:
            owner = str(rule.get("id", "")).rsplit("-", 2)[0]
            for flow in rule.get("flows", []):
                for message in rule.get("messages", []):
                    out.update((owner, flow, message, k) for k in rule.get("key_exprs", []))
        return out

    lacking = sorted(grants_of(current) - grants_of(stored))
    if not lacking:  # written another way, or granting more: nothing this version needs is denied
        return
    what = f"lack {len(lacking)} grant(s) this version needs, e.g. " + "; ".join(
        f"{o} {m} {f} {k}" for o, f, m, k in lacking[:3]
    )
    raise SecureError(
        f"the secure profile {directory} is out of date: its router's access rules ({path}) {what}. "
        f"Make it again with `crossllm secure init` (new keys and passwords), then redeploy its Secrets"
    )
