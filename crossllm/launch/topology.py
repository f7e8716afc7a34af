"""The services of one run (what docker compose and the launcher both start) and who each one is
under a secure profile (`crossllm secure init`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from services.bus.credentials import IDENTITY_ENV, SECURE_DIR_ENV
from services.run_dir import ROS2_BAG_FILE
from shared.config import ExperimentConfig

LAUNCHER_IDENTITY = "launcher"
"""The launcher's (and `crossllm watch` / `crossllm stop`'s) identity in a secure profile."""
SUBSCRIBED_FIRST = ("recorder", "ros2-bridge")
"""Started before the world, each in turn, the next only once it says it is subscribed."""


class SecureProfileError(ValueError):
    """`--secure DIR` does not fit the run (a usage error: exit 2)."""


@dataclass(frozen=True)
class Ros2Export:
    """`crossllm run --ros2`: the ROS 2 bridge on `domain`; with `record`, its ros2.mcap too."""

    domain: int = 0
    record: bool = False


@dataclass
class ServiceSpec:
    """One service of the topology: what compose and the launcher both start."""

    name: str
    args: list[str]
    env: dict[str, str] = field(default_factory=dict)


def topology(
    cfg: ExperimentConfig, run_id: str, config_file: Path, out_dir: Path, endpoint: str, stub_url: str | None,
    secure_dir: Path | None = None, robots_per_process: int = 1, ros2: Ros2Export | None = None,
    record: bool = False,
) -> list[ServiceSpec]:  # fmt: skip
    """The services of one run, in start order (robots pin their slots here). With `secure_dir`
    (a profile of `crossllm secure init`) each service is its own identity: world, board,
    metrics, and every robot its robot id. `robots_per_process` > 1 groups consecutive roster
    slots into one robot process each (`robots-<first>-<last>`, sharing one Zenoh session);
    a secure profile needs one process per robot, as each robot is its own identity. With `record`
    the recorder comes first (services/recorder.py: RUN_DIR/recording.mcap), then with `ros2` the
    ROS 2 bridge (services/ros2_bridge; not under a secure profile): the launcher starts the rest
    only once each says it is subscribed (SUBSCRIBED_FIRST), so neither misses a tick."""
    check_grouping(robots_per_process, secure_dir)
    common = {"CROSSLLM_RUN_ID": run_id, "ZENOH_CONNECT": endpoint}

    def who(identity: str) -> dict[str, str]:
        return secure_env(secure_dir, identity) if secure_dir else {}

    specs = [recorder_spec(common, out_dir)] if record else []
    if ros2 is not None:
        bridge_env = {**common, "ROS_DOMAIN_ID": str(ros2.domain)}
        if ros2.record:
            bridge_env["CROSSLLM_ROS2_BAG"] = str(out_dir / ROS2_BAG_FILE)
        specs.append(ServiceSpec("ros2-bridge", ["ros2-bridge"], bridge_env))
    specs += [
        ServiceSpec("board", ["board"], {**common, **who("board")}),
        ServiceSpec("metrics", ["metrics"], {**common, "CROSSLLM_OUT_DIR": str(out_dir), **who("metrics")}),
        ServiceSpec("world", ["world"], {**common, "CROSSLLM_CONFIG_FILE": str(config_file), **who("world")}),
    ]
    robot_env = {**common, "CHECKPOINT_DIR": str(out_dir / "checkpoints")}
    if stub_url:
        robot_env["LLM_STUB_URL"] = stub_url
    for first in range(0, len(cfg.robots), robots_per_process):
        group = list(range(first, min(first + robots_per_process, len(cfg.robots))))
        ids = [cfg.robots[i].robot_id for i in group]
        if robots_per_process == 1:
            env = {**robot_env, "ROBOT_SLOT": str(first), **who(ids[0])}
            specs.append(ServiceSpec(f"robot-{ids[0]}", ["robot"], env))
        else:
            env = {**robot_env, "ROBOT_SLOTS": ",".join(map(str, group))}
            name = f"robots-{ids[0]}-{ids[-1]}" if len(ids) > 1 else f"robots-{ids[0]}"
            specs.append(ServiceSpec(name, ["robot"], env))
    return specs


RECORDING_FILE = "recording.mcap"
RECORD_FILE_ENV = "CROSSLLM_RECORD_FILE"  # what services/recorder.py reads (the tool imports no service)


def recorder_spec(common: dict[str, str], out_dir: Path) -> ServiceSpec:
    """The recorder of `crossllm run --record`: the run's traffic into RUN_DIR/recording.mcap (a
    resumption's into recording.2.mcap, .3, ...: a recording is never overwritten)."""
    path, n = out_dir / RECORDING_FILE, 1
    while path.exists():
        n += 1
        path = out_dir / f"recording.{n}.mcap"
    return ServiceSpec("recorder", ["recorder"], {**common, RECORD_FILE_ENV: str(path)})


def check_grouping(robots_per_process: int, secure_dir: Path | None) -> None:
    """ValueError unless `robots_per_process` is >= 1, and 1 under a secure profile."""
    if robots_per_process < 1:
        raise ValueError(f"robots per process must be >= 1, got {robots_per_process}")
    if secure_dir is not None and robots_per_process > 1:
        raise SecureProfileError(
            "--secure runs one robot per process (each robot its own identity); drop --robots-per-process"
        )


def secure_env(secure_dir: Path, identity: str) -> dict[str, str]:
    """The environment that makes a service `identity` of the secure profile in `secure_dir`."""
    return {SECURE_DIR_ENV: str(secure_dir.resolve()), IDENTITY_ENV: identity}


def check_secure(secure_dir: Path, cfg: ExperimentConfig, run_id: str, endpoint: str) -> None:
    """The profile in `secure_dir` serves this run: its scope, an identity per robot at its slot,
    a tls/ endpoint."""
    from crossllm.secure import SecureError, check_profile

    if not endpoint.startswith("tls/"):
        raise SecureProfileError(f"--secure needs a tls/ endpoint (e.g. tls/127.0.0.1:7447), not {endpoint}")
    try:
        check_profile(secure_dir, run_id, [slot.robot_id for slot in cfg.robots])
    except SecureError as exc:
        raise SecureProfileError(str(exc)) from exc
