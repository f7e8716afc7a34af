"""The secure profile's files and its ACL, derived from the topic map (crossllm/secure.py), and the
bus side that reads a profile (services/bus/zenoh_bus.py); no router here (tests/integration)."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from click.testing import CliRunner
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from contracts import keys
from contracts.registry import TOPICS
from crossllm import secure
from crossllm.cli import main as cli
from services.bus.credentials import Credentials, SecureConfigError, check_robot_pin, credentials_from_env
from services.bus.zenoh_bus import session_config

RUN = "sec-run"


@pytest.fixture(scope="module")
def profile(tmp_path_factory: pytest.TempPathFactory) -> secure.Profile:
    return secure.init_profile(tmp_path_factory.mktemp("p") / "profile", robots=3, run_id=RUN)


@pytest.fixture(scope="module")
def any_run(tmp_path_factory: pytest.TempPathFactory) -> secure.Profile:
    return secure.init_profile(tmp_path_factory.mktemp("a") / "profile", robots=4)


NAMES = ("world", "board", "metrics", "launcher", "r1", "r2", "r3")


# ---------------------------------------------------------------- files and permissions


def test_every_file_is_0600_and_every_directory_0700(profile: secure.Profile) -> None:
    root = profile.directory
    paths = [root, *root.rglob("*")]
    assert len(paths) > 40
    for path in paths:
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o700 if path.is_dir() else 0o600), f"{path}: {oct(mode)}"


def test_the_layout(profile: secure.Profile) -> None:
    root = profile.directory
    assert {p.name for p in root.iterdir()} == {
        "ca.pem", "ca.key", "manifest.json", "k8s-secrets.yaml", "router", *NAMES,
    }  # fmt: skip
    assert {p.name for p in (root / "router").iterdir()} == {
        "ca.pem", "cert.pem", "key.pem", "users.txt", "router.json5",
    }  # fmt: skip
    for name in NAMES:
        files = {p.name for p in (root / name).iterdir()}
        assert files == {"ca.pem", "cert.pem", "key.pem", "user", "password", "identity.json"}, name
        meta = json.loads((root / name / "identity.json").read_text())
        assert meta["name"] == name and meta["run_id"] == RUN
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["run_id"] == RUN
    assert manifest["identities"]["r2"] == {"role": "robot", "slot": 1}
    assert manifest["identities"]["launcher"] == {"role": "launcher", "slot": None}


def test_the_users_file_is_usrpwd_dictionary_syntax_with_each_identitys_password(
    profile: secure.Profile,
) -> None:
    lines = (profile.directory / "router" / "users.txt").read_text().splitlines()
    entries = dict(line.split(":", 1) for line in lines)
    assert sorted(entries) == sorted(NAMES) and len(lines) == len(NAMES)
    for name, password in entries.items():
        assert (profile.directory / name / "password").read_text().strip() == password
        assert len(password) >= 24 and ":" not in password and password.strip() == password
    assert len(set(entries.values())) == len(entries), "every identity has its own password"


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_certificates_chain_to_the_ca_with_the_right_names_and_usages(profile: secure.Profile) -> None:
    root = profile.directory
    ca = _cert(root / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    router = _cert(root / "router" / "cert.pem")
    router.verify_directly_issued_by(ca)
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"127.0.0.1"} == {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
    assert {"localhost", "router", "zenoh"} <= set(san.get_values_for_type(x509.DNSName))
    eku = router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.SERVER_AUTH in eku
    for name in NAMES:
        cert = _cert(root / name / "cert.pem")
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert (
            ExtendedKeyUsageOID.CLIENT_AUTH
            in cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        )
        key = serialization.load_pem_private_key((root / name / "key.pem").read_bytes(), None)
        assert isinstance(key, ec.EllipticCurvePrivateKey)
        assert key.public_key().public_numbers() == cert.public_key().public_numbers()  # type: ignore[union-attr]
        assert (root / name / "ca.pem").read_bytes() == (root / "ca.pem").read_bytes()


def test_the_router_config_points_at_its_files_and_denies_by_default(profile: secure.Profile) -> None:
    conf = json.loads((profile.directory / "router" / "router.json5").read_text())
    tls = conf["transport"]["link"]["tls"]
    assert conf["mode"] == "router" and tls["enable_mtls"] is True
    for option in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        assert (
            Path(tls[option]).is_file() and Path(tls[option]).parent == profile.directory.resolve() / "router"
        )
    assert Path(conf["transport"]["auth"]["usrpwd"]["dictionary_file"]).name == "users.txt"
    acl = conf["access_control"]
    assert acl == profile.acl and acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(rule["permission"] == "allow" for rule in acl["rules"])  # deny is the default's job
    for subject in acl["subjects"]:
        assert subject["cert_common_names"] == subject["usernames"] and len(subject["usernames"]) == 1
        assert subject["link_protocols"] == ["tls"]
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])


def test_a_second_init_into_the_same_directory_needs_force(profile: secure.Profile, tmp_path: Path) -> None:
    with pytest.raises(secure.SecureError, match="not empty"):
        secure.init_profile(profile.directory)
    secure.init_profile(tmp_path / "p", robots=1)
    (tmp_path / "p" / "r7").mkdir()  # left over: --force replaces the whole profile
    again = secure.init_profile(tmp_path / "p", robots=2, force=True)
    assert [i.name for i in again.identities][-2:] == ["r1", "r2"]
    assert not (tmp_path / "p" / "r7").exists() and (tmp_path / "p" / "r2" / "cert.pem").is_file()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(secure.SecureError, match="holds no secure profile"):
        secure.init_profile(tmp_path / "other", force=True)
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"
    with pytest.raises(secure.SecureError, match="between 1 and 64"):
        secure.init_profile(tmp_path / "q", robots=0)


# ---------------------------------------------------------------- the ACL from the topic map


def _example_key(pattern: str, robot: str) -> str:
    """A concrete key of one TOPICS pattern in run RUN (the robot chunk, if any, = `robot`)."""
    tail = pattern.split("/", 3)[3].replace("*", robot)
    return f"crossllm/@v1/{RUN}/{tail}"


def _identity_for(role: str) -> list[str]:
    return ["r1", "r2", "r3"] if role == "robot" else [role]


def test_every_producer_may_publish_its_topic_and_nobody_else(profile: secure.Profile) -> None:
    acl = profile.acl
    checked = 0
    for topic in TOPICS:
        if topic.kind != "pub":
            continue
        for robot in ("r1", "r2"):
            key = _example_key(topic.pattern, robot)
            per_robot = "*" in topic.pattern.split("/", 3)[3]
            for who in NAMES:
                producer = who in _identity_for(topic.producer)
                own = not per_robot or topic.producer != "robot" or who == robot
                expected = producer and own
                assert secure.allowed(acl, who, "put", "ingress", key) == expected, (who, key)
                checked += 1
    assert checked > 100


def test_consumers_may_subscribe_and_receive_and_nobody_else(profile: secure.Profile) -> None:
    acl = profile.acl
    for topic in TOPICS:
        if topic.kind != "pub":
            continue
        roles = secure.consumers(topic)
        key = _example_key(topic.pattern, "r2")
        per_robot = "*" in topic.pattern.split("/", 3)[3]
        for who in NAMES:
            role = "robot" if who.startswith("r") and who[1:].isdigit() else who
            expected = secure.ANYONE in roles or role in roles
            if role == "robot" and per_robot and expected:
                expected = who == "r2"  # a robot consumes its own step and acks only
            for message, flow in (("declare_subscriber", "ingress"), ("put", "egress")):
                assert secure.allowed(acl, who, message, flow, key) == expected, (who, message, key)


def test_robots_consume_only_their_own_steps_and_acks(profile: secure.Profile) -> None:
    acl = profile.acl
    assert secure.allowed(acl, "r1", "declare_subscriber", "ingress", keys.robot_step(RUN, "r1"))
    assert not secure.allowed(acl, "r1", "declare_subscriber", "ingress", keys.robot_step(RUN, "r2"))
    assert not secure.allowed(acl, "r1", "declare_subscriber", "ingress", keys.robot_step_all(RUN))
    assert secure.allowed(acl, "r1", "put", "egress", keys.metrics_ack(RUN, "r1"))
    assert not secure.allowed(acl, "r1", "put", "egress", keys.metrics_ack(RUN, "r3"))
    # the world subscribes every robot's actions at once
    assert secure.allowed(acl, "world", "declare_subscriber", "ingress", keys.robot_action_all(RUN))
    assert not secure.allowed(acl, "world", "put", "ingress", keys.robot_action(RUN, "r1"))


def test_queries_need_the_serving_and_the_asking_side(profile: secure.Profile) -> None:
    acl = profile.acl
    for topic in TOPICS:
        if topic.kind != "query":
            continue
        key = _example_key(topic.pattern, "r1")
        roles = secure.consumers(topic)
        for who in NAMES:
            role = "robot" if who.startswith("r") and who[1:].isdigit() else who
            serves = role == topic.producer
            asks = secure.ANYONE in roles or role in roles
            assert secure.allowed(acl, who, "declare_queryable", "ingress", key) == serves, (who, key)
            assert secure.allowed(acl, who, "reply", "ingress", key) == serves, (who, key)
            assert secure.allowed(acl, who, "query", "egress", key) == serves, (who, key)
            assert secure.allowed(acl, who, "query", "ingress", key) == asks, (who, key)
            assert secure.allowed(acl, who, "reply", "egress", key) == asks, (who, key)
    assert secure.allowed(acl, "launcher", "query", "ingress", keys.world_stop(RUN))
    assert not secure.allowed(acl, "r1", "query", "ingress", keys.world_stop(RUN))


def test_the_launcher_is_a_read_only_watcher(profile: secure.Profile) -> None:
    acl = profile.acl
    for topic in TOPICS:
        assert not secure.allowed(acl, "launcher", "put", "ingress", _example_key(topic.pattern, "r1"))
    for build in (keys.world_status, keys.world_round_end, keys.telemetry_progress, keys.metrics_done):
        assert secure.allowed(acl, "launcher", "declare_subscriber", "ingress", build(RUN))
    assert not secure.allowed(acl, "launcher", "liveliness_token", "ingress", keys.alive(RUN, "world"))


def test_liveliness_tokens_are_per_identity_and_the_watchers_see_them(profile: secure.Profile) -> None:
    acl = profile.acl
    assert secure.allowed(acl, "r1", "liveliness_token", "ingress", keys.alive(RUN, "robot", "r1"))
    assert not secure.allowed(acl, "r1", "liveliness_token", "ingress", keys.alive(RUN, "robot", "r2"))
    assert not secure.allowed(acl, "r1", "liveliness_token", "ingress", keys.alive(RUN, "world"))
    for who in ("world", "metrics"):  # metrics: the services' last rejection reports as they exit
        assert secure.allowed(acl, who, "declare_liveliness_subscriber", "ingress", keys.alive_all(RUN))
        assert secure.allowed(acl, who, "liveliness_token", "egress", keys.alive(RUN, "robot", "r3"))
    for who in ("board", "metrics", "r2"):  # runtime.world_watchdog
        assert secure.allowed(acl, who, "declare_liveliness_subscriber", "ingress", keys.alive(RUN, "world"))
        assert secure.allowed(acl, who, "liveliness_token", "egress", keys.alive(RUN, "world"))
        everyone = secure.allowed(acl, who, "declare_liveliness_subscriber", "ingress", keys.alive_all(RUN))
        assert everyone == (who == "metrics")


def test_a_run_scoped_profile_covers_its_run_only_and_an_any_run_profile_every_run(
    profile: secure.Profile, any_run: secure.Profile
) -> None:
    assert secure.allowed(profile.acl, "r1", "put", "ingress", keys.robot_action(RUN, "r1"))
    assert not secure.allowed(profile.acl, "r1", "put", "ingress", keys.robot_action("other", "r1"))
    for run in (RUN, "other"):
        assert secure.allowed(any_run.acl, "r4", "put", "ingress", keys.robot_action(run, "r4"))
        assert not secure.allowed(any_run.acl, "r4", "put", "ingress", keys.robot_action(run, "r1"))
    every = keys.every_run(keys.world_status)
    assert secure.allowed(any_run.acl, "launcher", "declare_subscriber", "ingress", every)
    assert not secure.allowed(profile.acl, "launcher", "declare_subscriber", "ingress", every)


def test_an_unknown_identity_may_do_nothing(profile: secure.Profile) -> None:
    for topic in TOPICS:
        key = _example_key(topic.pattern, "r9")
        for message in ("put", "declare_subscriber", "query", "declare_queryable"):
            assert not secure.allowed(profile.acl, "r9", message, "ingress", key)


def test_check_profile(profile: secure.Profile) -> None:
    secure.check_profile(profile.directory, RUN, ["r1", "r2", "r3"])
    with pytest.raises(secure.SecureError, match="for run 'sec-run', not 'x'"):
        secure.check_profile(profile.directory, "x", ["r1"])
    with pytest.raises(secure.SecureError, match="no identity for r4"):
        secure.check_profile(profile.directory, RUN, ["r1", "r2", "r3", "r4"])
    with pytest.raises(secure.SecureError, match="robot r2 is slot 0"):
        secure.check_profile(profile.directory, RUN, ["r2"])


def test_a_profile_whose_rules_predate_the_evaluation_topics_is_refused_with_the_remedy(
    tmp_path: Path,
) -> None:
    """A profile made before issue #11 has no grants on robot/*/eval_step and eval_action: the router
    would drop those messages and the run would stall. check_profile says so and what to do."""
    old = secure.init_profile(tmp_path / "profile", robots=2, run_id=RUN)
    config_path = old.directory / "router" / "router.json5"
    config = json.loads(config_path.read_text())
    rules = config["access_control"]["rules"]
    for rule in rules:
        rule["key_exprs"] = [k for k in rule["key_exprs"] if not k.endswith(("/eval_step", "/eval_action"))]
    config["access_control"]["rules"] = [r for r in rules if r["key_exprs"]]
    config_path.write_text(json.dumps(config))
    with pytest.raises(secure.SecureError) as refused:
        secure.check_profile(old.directory, RUN, ["r1", "r2"])
    text = str(refused.value)
    assert text.startswith(f"the secure profile {old.directory} is out of date: its router's access rules")
    assert "grant(s) this version needs, e.g. " in text and "/eval_" in text
    assert text.endswith(
        "Make it again with `crossllm secure init` (new keys and passwords), then redeploy its Secrets"
    )
    # every grant present, written in another order: accepted
    config["access_control"]["rules"] = list(reversed(secure.acl_config(list(old.identities), RUN)["rules"]))
    config_path.write_text(json.dumps(config))
    assert secure.check_profile(old.directory, RUN, ["r1", "r2"])["run_id"] == RUN
    config_path.write_text("{not json")
    with pytest.raises(secure.SecureError, match=r"router.json5 is unreadable"):
        secure.check_profile(old.directory, RUN, ["r1", "r2"])


# ---------------------------------------------------------------- the bus side


def test_credentials_from_the_profile_or_one_identity_directory(profile: secure.Profile) -> None:
    assert credentials_from_env({}) is None
    whole = credentials_from_env({"CROSSLLM_SECURE_DIR": str(profile.directory), "CROSSLLM_IDENTITY": "r2"})
    own = credentials_from_env({"CROSSLLM_SECURE_DIR": str(profile.directory / "r2")})
    assert whole is not None and own is not None and whole == own
    assert (whole.identity, whole.user, whole.role, whole.slot) == ("r2", "r2", "robot", 1)
    assert whole.password == (profile.directory / "r2" / "password").read_text().strip()
    assert whole.password not in repr(whole)
    with pytest.raises(SecureConfigError, match="no identity 'r9'"):
        credentials_from_env({"CROSSLLM_SECURE_DIR": str(profile.directory), "CROSSLLM_IDENTITY": "r9"})
    with pytest.raises(SecureConfigError, match="holds identity 'r2', not 'r1'"):
        credentials_from_env(
            {"CROSSLLM_SECURE_DIR": str(profile.directory / "r2"), "CROSSLLM_IDENTITY": "r1"}
        )


def test_explicit_tls_files_and_password_file(profile: secure.Profile, tmp_path: Path) -> None:
    d = profile.directory / "board"
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    env = {"ZENOH_TLS_ROOT_CA": str(d / "ca.pem"), "ZENOH_TLS_CERT": str(d / "cert.pem"),
           "ZENOH_TLS_KEY": str(d / "key.pem"), "ZENOH_USER": "board",
           "ZENOH_PASSWORD_FILE": str(pw)}  # fmt: skip
    creds = credentials_from_env(env)
    assert creds is not None and (creds.user, creds.password, creds.cert) == (
        "board",
        "s3cret",
        str(d / "cert.pem"),
    )
    with pytest.raises(SecureConfigError, match="ZENOH_TLS_KEY"):
        credentials_from_env({k: v for k, v in env.items() if k != "ZENOH_TLS_KEY"})
    with pytest.raises(SecureConfigError, match="ZENOH_PASSWORD_FILE"):
        credentials_from_env({k: v for k, v in env.items() if k != "ZENOH_PASSWORD_FILE"})


def test_a_secure_session_is_a_tls_client(profile: secure.Profile) -> None:
    creds = Credentials.load(profile.directory, "world")
    session_config("client", ["tls/127.0.0.1:7447"], secure=creds)
    with pytest.raises(SecureConfigError, match="tls/HOST:PORT"):
        session_config("client", ["tcp/127.0.0.1:7447"], secure=creds)
    with pytest.raises(SecureConfigError, match="as a Zenoh client, not peer"):
        session_config("peer", ["tls/127.0.0.1:7447"], secure=creds)
    transport = creds.transport()
    assert transport["link"]["tls"]["enable_mtls"] is True
    assert transport["auth"]["usrpwd"] == {"user": "world", "password": creds.password}


def test_a_robot_identity_must_pin_its_slot(profile: secure.Profile) -> None:
    r2 = Credentials.load(profile.directory, "r2")
    with pytest.raises(SecureConfigError, match="pin its slot with ROBOT_SLOT=1"):
        check_robot_pin(r2, {})
    with pytest.raises(SecureConfigError, match="roster slot 1, but ROBOT_SLOT=0"):
        check_robot_pin(r2, {"ROBOT_SLOT": "0"})
    check_robot_pin(r2, {"ROBOT_SLOT": "1"})
    check_robot_pin(Credentials.load(profile.directory, "world"), {})  # not a robot: nothing to pin
    check_robot_pin(None, {})


# ---------------------------------------------------------------- the command line


def test_cli_secure_init(tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(
        cli, ["secure", "init", str(tmp_path / "p"), "--robots", "5", "--run-id", "cli-run"]
    )
    assert result.exit_code == 0, result.output
    assert "r1, r2, r3, r4, r5" in result.output and "run cli-run" in result.output
    manifest = json.loads((tmp_path / "p" / "manifest.json").read_text())
    assert manifest["run_id"] == "cli-run" and "r5" in manifest["identities"]
    again = runner.invoke(cli, ["secure", "init", str(tmp_path / "p")])
    assert again.exit_code == 2 and "--force" in again.output
    bad = runner.invoke(cli, ["secure", "init", str(tmp_path / "q"), "--run-id", "a/b"])
    assert bad.exit_code == 2 and "run id" in bad.output
    helped = runner.invoke(cli, ["secure", "init", "--help"])
    assert "--robots" in helped.output and "--run-id" in helped.output and "0600" in helped.output
    assert "secure" in runner.invoke(cli, ["--help"]).output
    assert "--secure DIR" in runner.invoke(cli, ["run", "--help"]).output


def test_cli_run_secure_rejects_what_does_not_fit(tmp_path: Path) -> None:
    secure.init_profile(tmp_path / "p", robots=2, run_id="only-this")
    runner = CliRunner()
    result = runner.invoke(cli, ["run", "--secure", str(tmp_path / "p"), "--run-id", "another", "--out",
                                 str(tmp_path / "o"), "--rounds", "1", "--max-ticks", "10"])  # fmt: skip
    assert result.exit_code == 2 and "is for run 'only-this', not 'another'" in result.output
    result = runner.invoke(cli, ["run", "--secure", str(tmp_path / "p"), "--run-id", "only-this",
                                 "--endpoint", "tcp/127.0.0.1:1", "--out", str(tmp_path / "o")])  # fmt: skip
    assert result.exit_code == 2 and "tls/" in result.output
    result = runner.invoke(cli, ["run", "--secure", str(tmp_path / "p"), "--run-id", "only-this",
                                 "--out", str(tmp_path / "o")])  # fmt: skip
    assert result.exit_code == 2 and "no identity for r3" in result.output  # the paper's N = 3
    result = runner.invoke(cli, ["run", "--secure", str(tmp_path / "p"), "--in-process"])
    assert result.exit_code == 2


def test_every_service_reports_its_rejections_on_its_own_key_only(profile: secure.Profile) -> None:
    acl = profile.acl
    for who, name in (("world", "world"), ("metrics", "metrics"), ("r1", "robot.r1"), ("r2", "robot.r2")):
        assert secure.allowed(acl, who, "put", "ingress", keys.telemetry_rejections(RUN, name)), who
        other = "robot.r3" if name != "robot.r3" else "world"
        assert not secure.allowed(acl, who, "put", "ingress", keys.telemetry_rejections(RUN, other)), who
    assert not secure.allowed(acl, "launcher", "put", "ingress", keys.telemetry_rejections(RUN, "launcher"))
    # metrics and the watcher read every service's counts
    pattern = keys.telemetry_rejections_any(RUN)
    assert secure.allowed(acl, "metrics", "declare_subscriber", "ingress", pattern)
    assert secure.allowed(acl, "launcher", "declare_subscriber", "ingress", pattern)
    assert not secure.allowed(acl, "r1", "declare_subscriber", "ingress", pattern)
