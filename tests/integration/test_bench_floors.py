"""`python -m bench.floors`, as bench/distributed.py runs it: a whole command from a fresh process
per transport, a world and two robot processes exchanging a handful of real-sized ticks, ONE JSON
line on stdout with the interface the fair benchmark reads."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.helpers import REPO

pytestmark = pytest.mark.timeout(300)

KEYS = {"variant", "robots", "ticks", "per_tick_us_median", "per_tick_us_p90", "wall_s"}


@pytest.mark.parametrize("variant", ["bus", "zenoh-peer", "zenoh-client", "pipe"])
def test_a_floor_prints_one_json_line_of_its_ticks(variant: str) -> None:
    argv = [sys.executable, "-m", "bench.floors", "--variant", variant, "--robots", "2", "--ticks", "40"]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=240, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1, done.stdout
    doc = json.loads(lines[0])
    assert set(doc) == KEYS
    assert (doc["variant"], doc["robots"], doc["ticks"]) == (variant, 2, 40)
    assert 0 < doc["per_tick_us_median"] <= doc["per_tick_us_p90"]
    assert doc["wall_s"] > doc["ticks"] * doc["per_tick_us_median"] / 1e6  # the ticks are inside the wall


def test_an_unknown_variant_is_a_usage_error() -> None:
    argv = [sys.executable, "-m", "bench.floors", "--variant", "carrier-pigeon"]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 2
    assert "carrier-pigeon" in done.stderr and "zenoh-peer" in done.stderr
