"""The secure profile against a REAL router: `crossllm serve router --secure DIR` as its own process
on a free 127.0.0.1 port (mTLS, usrpwd, access control), clients with the profile's identities.

Every ACL denial the router makes is in its log (RUST_LOG=...access_control=trace); `denials`
reads them back, so the tests both see a message not arrive and see the router refuse it.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from contracts import keys
from crossllm import secure
from crossllm.launch import launch_distributed, service_command, spawn, stop_processes
from crossllm.launch.topology import ServiceSpec, topology
from services.bus import BusError
from services.bus.credentials import Credentials
from services.bus.zenoh_bus import open_session, router_reachable
from shared.config import resolve_config
from tests.helpers import REPO, ready_info

RUN = "sec-it"
ACL_TRACE = "zenoh::net::routing::interceptor::access_control=trace"
WAIT_S = 5.0  # for a sample that must arrive; one that must not gets the same time to show up
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_CN = re.compile(r"CertCommonName\(([^)]*)\)")
_CACHE_ENTRIES = 9  # permissions the ACL computes (and logs) for each new key expression


def denials(log: Path) -> collections.Counter[tuple[str, str]]:
    """(identity, "Put (ingress) on KEY") for every message the router's ACL refused. The ACL logs
    a decision when it decides for a message, and nine per key expression it caches permissions
    for (not a refusal of anything yet); a cached decision logs the transport's zid, mapped back to
    the identity through the transport's earlier lines."""
    pending: collections.Counter[str] = collections.Counter()
    zids: dict[str, str] = {}
    out: collections.Counter[tuple[str, str]] = collections.Counter()
    for raw in log.read_text(errors="replace").splitlines():
        line = _ANSI.sub("", raw)
        thread = _THREAD.search(line)
        if not thread or "access_control" not in line:
            continue
        if "caching permissions for" in line:
            pending[thread.group(1)] = _CACHE_ENTRIES
            continue
        if " authorized to " not in line and " unauthorized to " not in line:
            continue
        body = line.split("access_control: ", 1)[-1]
        cached = body.startswith("Using cached result: ")
        cn = _CN.search(body)
        zid = body.removeprefix("Using cached result: ").split(" ", 1)[0]
        if cn:
            zids[zid] = cn.group(1)
        if not cached and pending[thread.group(1)] > 0:
            pending[thread.group(1)] -= 1
            continue
        if " unauthorized to " in body:
            out[(zids.get(zid, zid), body.split(" unauthorized to ", 1)[1].strip())] += 1
    return out


@dataclasses.dataclass
class SecureRouter:
    endpoint: str
    profile: secure.Profile
    log: Path

    def creds(self, identity: str) -> Credentials:
        return Credentials.load(self.profile.directory, identity)

    @contextlib.contextmanager
    def session(self, identity: str | Credentials) -> Iterator[zenoh.Session]:
        creds = self.creds(identity) if isinstance(identity, str) else identity
        session = open_session("client", [self.endpoint], secure=creds)
        try:
            yield session
        finally:
            session.close()


@contextlib.contextmanager
def secure_router(profile: secure.Profile, log: Path) -> Iterator[SecureRouter]:
    argv = service_command("router", "--listen", "tls/127.0.0.1:0", "--secure", str(profile.directory))
    ready = log.with_name(f"{log.stem}.ready.json")
    env = {**os.environ, "RUST_LOG": ACL_TRACE, "PYTHONUNBUFFERED": "1", "CROSSLLM_READY_FILE": str(ready)}
    for var in ("CROSSLLM_SECURE_DIR", "CROSSLLM_IDENTITY"):
        env.pop(var, None)
    with log.open("wb") as out:
        proc = spawn(argv, env, out)  # its own process group: the stop ladder reaches it
    try:
        [endpoint] = ready_info(ready, proc, "the secure router")["endpoints"]
        assert endpoint.startswith("tls/127.0.0.1:") and not endpoint.endswith(":0"), endpoint
        launcher = Credentials.load(profile.directory, "launcher")
        deadline = time.monotonic() + 30
        while not router_reachable(endpoint, launcher):
            assert proc.poll() is None, f"the secure router exited: {log.read_text()[-2000:]}"
            assert time.monotonic() < deadline, "the secure router did not come up in 30 s"
            time.sleep(0.2)
        yield SecureRouter(endpoint, profile, log)
    finally:
        stop_processes([proc], grace_s=10.0)


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureRouter]:
    base = tmp_path_factory.mktemp("secure")
    profile = secure.init_profile(base / "profile", robots=3, run_id=RUN)
    with secure_router(profile, base / "router.log") as r:
        yield r


class Inbox:
    """Samples a subscriber callback received, waited for with a bound."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.keys.append(str(sample.key_expr))
            self._cond.notify_all()

    def wait_for(self, key: str, timeout: float = WAIT_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: key in self.keys, timeout)

    def clear(self) -> None:
        with self._cond:
            self.keys.clear()


def _settled(probe: Callable[[], bool], what: str, timeout_s: float = 30.0) -> None:
    """Until `probe` (an allowed put or query) succeeds: the declarations before it have reached
    the router and its clients, so a denied message sent next had every chance to arrive."""
    deadline = time.monotonic() + timeout_s
    while not probe():
        assert time.monotonic() < deadline, f"{what}: no probe got through in {timeout_s:.0f} s"


def _delivered(session: zenoh.Session, key: str, inbox: Inbox) -> Callable[[], bool]:
    """A probe: `session` puts on `key` until `inbox` has it; the inbox is then emptied."""

    def probe() -> bool:
        session.put(key, b"probe")
        if not inbox.wait_for(key, 0.25):
            return False
        time.sleep(0.25)  # the probes still in flight land now, not among the test's samples
        inbox.clear()
        return True

    return probe


# ---------------------------------------------------------------- authentication


def test_a_client_without_certificate_or_password_cannot_connect(router: SecureRouter) -> None:
    with pytest.raises(BusError):
        open_session("client", [router.endpoint], from_env=False).close()  # nothing at all
    r1 = router.creds("r1")
    no_password = {"link": r1.transport()["link"]}
    no_cert = {"link": {"tls": {"root_ca_certificate": r1.root_ca}}, "auth": r1.transport()["auth"]}
    for transport in (no_password, no_cert):
        conf = {"mode": "client", "connect": {"endpoints": [router.endpoint]},
                "scouting": {"multicast": {"enabled": False}}, "transport": transport}  # fmt: skip
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh.Config.from_json5(json.dumps(conf))).close()
    # the control: the same identity with both connects
    with router.session("r1"):
        pass


def test_a_wrong_password_or_a_foreign_certificate_cannot_connect(
    router: SecureRouter, tmp_path: Path
) -> None:
    wrong = dataclasses.replace(router.creds("r1"), password="not-the-password")
    with pytest.raises(BusError, match="as r1"):
        open_session("client", [router.endpoint], secure=wrong).close()
    foreign = secure.init_profile(tmp_path / "other", robots=1, run_id=RUN)  # another CA, same names
    stranger = Credentials.load(foreign.directory, "r1")
    with pytest.raises(BusError):
        open_session("client", [router.endpoint], secure=dataclasses.replace(stranger, root_ca=wrong.root_ca))
    with pytest.raises(BusError):  # and it does not trust the real router either
        open_session("client", [router.endpoint], secure=dataclasses.replace(
            router.creds("r1"), root_ca=stranger.root_ca))  # fmt: skip


# ---------------------------------------------------------------- authorization


def test_r1_cannot_publish_on_r2s_action_key_but_on_its_own(router: SecureRouter) -> None:
    inbox = Inbox()
    with router.session("world") as world, router.session("r1") as r1:
        sub = world.declare_subscriber(keys.robot_action_all(RUN), inbox)
        _settled(_delivered(r1, keys.robot_action(RUN, "r1"), inbox), "r1's own action")
        r1.put(keys.robot_action(RUN, "r2"), b"{}")  # forged: r2's key
        r1.put(keys.robot_action(RUN, "r1"), b"{}")  # the control: its own key, sent after
        assert inbox.wait_for(keys.robot_action(RUN, "r1")), "r1's own action was not delivered"
        time.sleep(1.0)  # the forged one, sent first, had more than enough time
        sub.undeclare()
    assert keys.robot_action(RUN, "r2") not in inbox.keys
    assert ("r1", f"Put (ingress) on {keys.robot_action(RUN, 'r2')}") in denials(router.log)


def test_r1_cannot_subscribe_to_r2s_steps(router: SecureRouter) -> None:
    mine, theirs, r2_inbox = Inbox(), Inbox(), Inbox()
    with router.session("world") as world, router.session("r1") as r1, router.session("r2") as r2:
        subs = [
            r1.declare_subscriber(keys.robot_step(RUN, "r2"), theirs),  # denied at the router
            r1.declare_subscriber(keys.robot_step(RUN, "r1"), mine),
            r2.declare_subscriber(keys.robot_step(RUN, "r2"), r2_inbox),
        ]
        _settled(_delivered(world, keys.robot_step(RUN, "r1"), mine), "r1's own step")
        _settled(_delivered(world, keys.robot_step(RUN, "r2"), r2_inbox), "r2's own step")
        world.put(keys.robot_step(RUN, "r2"), b"{}")
        world.put(keys.robot_step(RUN, "r1"), b"{}")
        assert r2_inbox.wait_for(keys.robot_step(RUN, "r2")), "r2 did not get its own step"
        assert mine.wait_for(keys.robot_step(RUN, "r1")), "r1 did not get its own step"
        time.sleep(1.0)
        for sub in subs:
            sub.undeclare()
    assert theirs.keys == []
    found = denials(router.log)
    assert ("r1", f"Declare Subscriber (ingress) on {keys.robot_step(RUN, 'r2')}") in found


def test_a_robot_cannot_impersonate_the_world_or_read_everything(router: SecureRouter) -> None:
    robot_inbox, spy = Inbox(), Inbox()
    # r1 spies from a session of its own: a session delivers its own puts to itself, router or not
    with (
        router.session("r2") as r2, router.session("r1") as r1, router.session("r1") as r1_spy,
        router.session("world") as world,
    ):  # fmt: skip
        subs = [r2.declare_subscriber(keys.world_status(RUN), robot_inbox),
                r1_spy.declare_subscriber(keys.everything(RUN), spy)]  # fmt: skip
        _settled(_delivered(world, keys.world_status(RUN), robot_inbox), "the world's status")
        r1.put(keys.world_status(RUN), b"{}")  # r1 is not the world
        r1.put(keys.telemetry_record(RUN, "r2"), b"{}")  # nor r2
        world.put(keys.world_status(RUN), b"{}")  # the control
        assert robot_inbox.wait_for(keys.world_status(RUN))
        time.sleep(1.0)
        for sub in subs:
            sub.undeclare()
    assert robot_inbox.keys == [keys.world_status(RUN)], "only the world's status arrived"
    assert spy.keys == [], "crossllm/<run>/** is no robot's to subscribe to"
    found = denials(router.log)
    assert ("r1", f"Put (ingress) on {keys.world_status(RUN)}") in found
    assert ("r1", f"Put (ingress) on {keys.telemetry_record(RUN, 'r2')}") in found
    assert ("r1", f"Declare Subscriber (ingress) on {keys.everything(RUN)}") in found


def test_mixed_credentials_match_no_subject(router: SecureRouter) -> None:
    """r1's certificate with r2's password: authenticated twice, but as nobody the ACL knows."""
    r2_password = (router.profile.directory / "r2" / "password").read_text().strip()
    mixed = dataclasses.replace(router.creds("r1"), user="r2", password=r2_password)
    inbox = Inbox()
    with router.session("world") as world, router.session(mixed) as chimera, router.session("r1") as r1:
        sub = world.declare_subscriber(keys.robot_action_all(RUN), inbox)
        _settled(_delivered(r1, keys.robot_action(RUN, "r1"), inbox), "the real r1's action")
        chimera.put(keys.robot_action(RUN, "r1"), b"{}")
        chimera.put(keys.robot_action(RUN, "r2"), b"{}")
        time.sleep(1.5)
        sub.undeclare()
    assert inbox.keys == []


def _serve(session: zenoh.Session, key: str, calls: list[str]) -> Any:
    def on_query(query: zenoh.Query) -> None:
        calls.append(str(query.key_expr))
        query.reply(key, b"{}")

    return session.declare_queryable(key, on_query)


def _ask(session: zenoh.Session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=2.0) if r.ok is not None]


def test_queries_reach_the_server_only_from_who_may_ask(router: SecureRouter) -> None:
    stop_calls: list[str] = []
    with router.session("world") as world:
        served = [_serve(world, keys.world_stop(RUN), stop_calls)]
        with router.session("launcher") as launcher, router.session("r1") as r1:
            # the launcher may stop the run (asked until the world's queryable is known)
            _settled(lambda: _ask(launcher, keys.world_stop(RUN)) == [b"{}"], "the launcher's stop")
            asked = len(stop_calls)
            assert _ask(r1, keys.world_stop(RUN)) == []  # a robot may not
            assert len(stop_calls) == asked, "r1's query reached the world"
        for q in served:
            q.undeclare()
    assert set(stop_calls) == {keys.world_stop(RUN)}
    with router.session("r1") as r1, router.session("board") as board:
        fake = r1.declare_queryable(keys.board_history(RUN), lambda q: q.reply(keys.board_history(RUN), b"x"))
        time.sleep(1.0)  # a denied declaration has no probe: the time an allowed one takes, many times over
        assert _ask(board, keys.board_history(RUN)) == [], "r1 cannot pose as the board's history"
        fake.undeclare()
    found = denials(router.log)
    assert ("r1", f"Query (ingress) on {keys.world_stop(RUN)}") in found
    assert ("r1", f"Declare Queryable (ingress) on {keys.board_history(RUN)}") in found


def test_crossllm_stop_connects_as_the_launcher_identity(router: SecureRouter) -> None:
    from contracts import messages as m
    from contracts.registry import encode

    reply = encode(m.StopReply(accepted=True, message="stopping at the next commit (test)"))
    calls: list[str] = []

    def on_query(query: zenoh.Query) -> None:
        calls.append(str(query.key_expr))
        query.reply(keys.world_stop(RUN), reply)

    argv = [sys.executable, "-m", "crossllm", "stop", "--run-id", RUN, "--connect", router.endpoint,
            "--timeout", "10", "--secure", str(router.profile.directory)]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k not in ("CROSSLLM_SECURE_DIR", "CROSSLLM_IDENTITY")}
    with router.session("world") as world, router.session("launcher") as launcher:
        served = world.declare_queryable(keys.world_stop(RUN), on_query)
        _settled(lambda: _ask(launcher, keys.world_stop(RUN)) != [], "the launcher's stop")
        calls.clear()
        proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=60)
        plain = subprocess.run(argv[:-2], env=env, capture_output=True, text=True, timeout=60)
        served.undeclare()
    assert proc.returncode == 0, proc.stderr
    assert "stopping at the next commit (test)" in proc.stdout
    assert plain.returncode == 1 and "no world answered" in plain.stderr  # no identity: no session
    assert calls == [keys.world_stop(RUN)]


def test_liveliness_tokens_are_checked_too(router: SecureRouter) -> None:
    seen: list[str] = []
    with router.session("world") as world:
        watch = world.liveliness().declare_subscriber(
            keys.alive_all(RUN), lambda s: seen.append(str(s.key_expr))
        )
        with router.session("r1") as r1:
            forged = r1.liveliness().declare_token(keys.alive(RUN, "robot", "r2"))
            own = r1.liveliness().declare_token(keys.alive(RUN, "robot", "r1"))
            deadline = time.monotonic() + WAIT_S
            while keys.alive(RUN, "robot", "r1") not in seen and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)
            forged.undeclare()
            own.undeclare()
        watch.undeclare()
    assert keys.alive(RUN, "robot", "r1") in seen and keys.alive(RUN, "robot", "r2") not in seen


def test_report_the_denials(router: SecureRouter, capsys: pytest.CaptureFixture[str]) -> None:
    """Not a property of its own: prints what the router refused over this module (-s shows it).
    Runs after the tests above (file order)."""
    found = denials(router.log)
    assert found, "the tests above provoked refusals; the router logged none"
    with capsys.disabled():
        print(f"\nACL denials logged by the secure router ({sum(found.values())} in all):")
        for (who, what), n in sorted(found.items()):
            print(f"  {n:3d}  {who:<8} {what}")


# ---------------------------------------------------------------- the robots must pin their slots


def test_a_robot_without_its_slot_fails_clearly(router: SecureRouter) -> None:
    env = {k: v for k, v in os.environ.items() if k != "ROBOT_SLOT"}
    env.update(CROSSLLM_SECURE_DIR=str(router.profile.directory), CROSSLLM_IDENTITY="r2",
               CROSSLLM_RUN_ID=RUN, ZENOH_CONNECT=router.endpoint)  # fmt: skip
    proc = subprocess.run(service_command("robot"), env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "pin its slot with ROBOT_SLOT=1" in proc.stderr


# ---------------------------------------------------------------- the whole run


RunIds = Callable[[str], str]


def test_the_distributed_run_under_the_profile_equals_the_plain_one(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_id = unique_run_id("secure-run")
    cfg = resolve_config("C4", overrides=[("rounds", 3), ("max_ticks", 200), ("seed", 4)])
    profile = secure.init_profile(tmp_path / "profile", robots=3, run_id=run_id)
    monkeypatch.setenv("RUST_LOG", ACL_TRACE)  # inherited by the launcher's router
    endpoint = "tls/127.0.0.1:0"  # the launcher's own router, on the port it binds itself
    safe = launch_distributed(cfg, run_id, tmp_path / "secure", endpoint, timeout_s=240,
                              secure_dir=profile.directory)  # fmt: skip
    monkeypatch.delenv("RUST_LOG")
    plain = launch_distributed(cfg, run_id, tmp_path / "plain", zenoh_router, timeout_s=240)
    assert safe == plain and safe["records"] == 9
    for name in ("records.csv", "ticks.csv"):
        assert (tmp_path / "secure" / name).read_bytes() == (tmp_path / "plain" / name).read_bytes(), name
    logs = tmp_path / "secure" / "logs"
    status = json.loads((logs / "services.json").read_text())
    assert "router" in status, "the launcher started the profile's router"
    assert all(child["restarts"] == 0 for child in status.values()), status
    router_log = logs / "router.log"
    assert "access_control" in router_log.read_text(errors="replace"), "ACL tracing was on"
    assert denials(router_log) == collections.Counter(), "a legitimate run hits no ACL denial"


# ---------------------------------------------------------------- compose and Kubernetes


COMPOSE = REPO / "docker-compose.yml"
K8S_SECURE = REPO / "deploy" / "k8s" / "secure"


def _tool(name: str) -> str | None:
    found = shutil.which(name)
    beside = Path(sys.executable).parent / name
    return found or (str(beside) if beside.exists() else None)


def _secure_topology(tmp: Path) -> list[ServiceSpec]:
    profile = secure.init_profile(tmp / "profile", robots=3)
    cfg = resolve_config("C4")
    return topology(cfg, "t-run", tmp / "world.json", tmp / "run", "tls/127.0.0.1:7447",
                    "http://127.0.0.1:1/v1", profile.directory)  # fmt: skip


def test_compose_secure_profile_mirrors_the_launchers_secure_topology(tmp_path: Path) -> None:
    yaml = pytest.importorskip("yaml")
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    ours = {n: s for n, s in services.items() if "secure" in s.get("profiles", [])}
    assert set(ours) == {"router", "secure-world", "secure-board", "secure-metrics",
                         "secure-robot-1", "secure-robot-2", "secure-robot-3"}  # fmt: skip
    router = ours.pop("router")
    assert router["command"] == ["serve", "router"]
    assert router["environment"]["ZENOH_LISTEN"].startswith("tls/")
    assert router["volumes"] == ["${CROSSLLM_SECURE_PROFILE:-./secure}/router:/secure:ro"]
    for spec in _secure_topology(tmp_path):
        identity = spec.env["CROSSLLM_IDENTITY"]
        slot = spec.env.get("ROBOT_SLOT")
        name = f"secure-robot-{int(slot) + 1}" if slot is not None else f"secure-{spec.name}"
        service = ours[name]
        env = {k: str(v) for k, v in service["environment"].items()}
        assert service["command"] == ["serve", spec.args[0]], name
        assert set(spec.env) <= set(env), f"{name} lacks {sorted(set(spec.env) - set(env))}"
        assert env["CROSSLLM_IDENTITY"] == identity and env["ZENOH_CONNECT"] == "tls/router:7447", name
        assert env.get("ROBOT_SLOT") == spec.env.get("ROBOT_SLOT"), name
        mounts = [v for v in service["volumes"] if v.endswith(":/secure:ro")]
        assert mounts == [f"${{CROSSLLM_SECURE_PROFILE:-./secure}}/{identity}:/secure:ro"], name
        assert "router" in service["depends_on"] and "zenoh" not in service["depends_on"], name
        assert not service.get("ports"), name


def test_the_http_servers_bind_loopback_unless_told() -> None:
    from services.llm_stub.settings import StubServerSettings
    from services.local_llm import LocalLlmSettings

    assert StubServerSettings.model_fields["host"].default == "127.0.0.1"
    assert LocalLlmSettings.model_fields["host"].default == "127.0.0.1"


def test_compose_secure_profile_is_valid() -> None:
    compose = _tool("docker-compose")
    if compose is None:
        pytest.skip("docker-compose not installed")
    proc = subprocess.run([compose, "-f", str(COMPOSE), "--profile", "secure", "config", "--quiet"],
                          capture_output=True, text=True, timeout=120, cwd=REPO)  # fmt: skip
    assert proc.returncode == 0, proc.stderr


def test_k8s_secure_manifests_and_generated_secrets(tmp_path: Path) -> None:
    yaml = pytest.importorskip("yaml")
    profile = secure.init_profile(tmp_path / "profile", robots=3)
    secrets_file = profile.directory / secure.K8S_SECRETS
    docs = [d for p in sorted(K8S_SECURE.glob("*.yaml")) for d in yaml.safe_load_all(p.read_text()) if d]
    secrets = {d["metadata"]["name"]: d for d in yaml.safe_load_all(secrets_file.read_text()) if d}
    names = ["router", *(i.name for i in profile.identities)]
    assert set(secrets) == {f"crossllm-secure-{n}" for n in names}
    for name, secret in secrets.items():
        identity = name.removeprefix("crossllm-secure-")
        files = {p.name for p in (profile.directory / identity).iterdir()}
        assert set(secret["data"]) == files, name
    jobs = [d for d in docs if d["kind"] in ("Job", "Deployment")]
    assert {d["metadata"]["name"] for d in jobs} == {"router", "world", "board", "metrics",
                                                     "robot-r1", "robot-r2", "robot-r3"}  # fmt: skip
    for doc in jobs:
        pod = doc["spec"]["template"]["spec"]
        [container] = pod["containers"]
        env = {e["name"]: e["value"] for e in container["env"]}
        [volume] = [v for v in pod["volumes"] if "secret" in v]
        assert volume["secret"]["secretName"] in secrets, doc["metadata"]["name"]
        assert env["CROSSLLM_SECURE_DIR"] == "/secure"
        if container["args"] == ["serve", "router"]:
            assert env["ZENOH_LISTEN"].startswith("tls/")
            continue
        assert env["ZENOH_CONNECT"] == "tls/router:7447"
        assert volume["secret"]["secretName"] == f"crossllm-secure-{env['CROSSLLM_IDENTITY']}"
        if container["args"] == ["serve", "robot"]:
            assert env["ROBOT_SLOT"] == str(int(env["CROSSLLM_IDENTITY"][1:]) - 1)
    validate = _tool("kubernetes-validate")
    if validate is None:
        pytest.skip("kubernetes-validate not installed")
    proc = subprocess.run([validate, "--strict", "--quiet", *map(str, sorted(K8S_SECURE.glob("*.yaml"))),
                           str(secrets_file)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
