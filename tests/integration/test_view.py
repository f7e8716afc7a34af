"""`crossllm view` as a real process against real distributed runs, looked at in headless Chromium.

A Zenoh router, the view (`python -m crossllm.view`, started before the run), Debian's
`/usr/bin/chromium` driven by Playwright, and distributed runs of the launcher's topology (stub
LLM over HTTP, board, metrics, world, one process per robot). While a run goes on the page must
draw the robots (the canvas holds each robot's colour where the page says it drew it, and the
robots move) and its "round k · tick t" text must advance; after the run it must show the final
table, which must equal the run's records.csv; a second run under the same run id must replace
it. Hostile bytes on the run's keys are counted, not shown, and the view keeps serving; a browser
that stops reading gets coalesced updates and costs the view no memory.

Screenshots go to the test's tmp_path; with CROSSLLM_VIEW_DOCS=1 also to docs/view-*.png.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from contracts import keys
from contracts import messages as m
from crossllm.launch import launch_distributed
from shared.config import generated_roster, resolve_config
from shared.policy.parsing import parse_policy_reply
from tests.helpers import REPO, ready_info

RunIds = Callable[[str], str]
CHROMIUM = "/usr/bin/chromium"
ROUND_TICK = re.compile(r"^round (\d+) · tick (\d+)$")
ROBOTS = 5
ROUNDS = 6
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip


def _get(url: str, timeout: float = 2.0) -> tuple[int, Any]:
    with urllib.request.urlopen(url, timeout=timeout) as response:
        return response.status, json.loads(response.read())


@contextmanager
def view_process(run_id: str, router: str, log: Path) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """`python -m crossllm.view --port 0` (it binds a free port and reports it in its ready file);
    yields its base URL once /health answers."""
    ready = log.with_name(f"{log.stem}.ready.json")
    proc = subprocess.Popen(
        [sys.executable, "-m", "crossllm.view", "--run-id", run_id, "--port", "0", "--connect", router],
        cwd=REPO, stdout=log.open("wb"), stderr=subprocess.STDOUT,
        env={**os.environ, "CROSSLLM_READY_FILE": str(ready)},
    )  # fmt: skip
    url = ready_info(ready, proc, "the view")["url"].rstrip("/")
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                status, health = _get(f"{url}/health", 1.0)
                if status == 200 and health["zenoh"] == "connected":
                    break
            except OSError:
                pass
            assert proc.poll() is None, f"the view exited with {proc.returncode}: {log.read_text()}"
            assert time.monotonic() < deadline, (
                f"the view did not serve /health within 60 s: {log.read_text()}"
            )
            time.sleep(0.2)
        yield url, proc
    finally:
        proc.terminate()
        code: int | None
        try:
            code = proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
            code = None
        # SIGTERM (kubernetes, systemd) ends the view cleanly: its Zenoh session closed, exit 0
        assert code == 0, f"after SIGTERM the view exited with {code}: {log.read_text()[-2000:]}"


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    assert Path(CHROMIUM).exists(), f"{CHROMIUM} is missing: apt-get install -y chromium"
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


def _records(run_dir: Path) -> dict[tuple[int, str], str]:
    """(round, robot) -> what the final table must show: the finish tick, or TO."""
    with (run_dir / "records.csv").open() as f:
        return {
            (int(r["round"]), r["robot_id"]): (
                r["finish_tick"] if r["success"] in ("1", "True", "true") else "TO"
            )
            for r in csv.DictReader(f)
        }


def _table(page: Any) -> dict[tuple[int, str], str]:
    """What the page's rounds table shows: (round, robot) -> the cell's first text (tick or TO)."""
    cells = page.evaluate(
        """() => [...document.querySelectorAll('#rounds tbody tr')].flatMap((tr) => {
             const round = Number(tr.querySelector('td.round').textContent);
             return [...tr.querySelectorAll('td[data-robot]')].map((td) =>
               [round, td.dataset.robot, td.firstChild ? td.firstChild.textContent : '']);
           })"""
    )
    return {(int(k), rid): shown for k, rid, shown in cells}


def _open(browser: Any, url: str, width: int, height: int) -> tuple[Any, list[str]]:
    """The view's page at `url` in a new tab of `width` x `height`, once its script has its first
    state; with the list its page errors are collected into."""
    page = browser.new_page(viewport={"width": width, "height": height})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(url)
    page.wait_for_function("() => window.crossllmView && window.crossllmView.state.run !== null",
                           timeout=10_000)  # fmt: skip
    return page, errors


def _sample(page: Any) -> dict[str, Any]:
    """One look at the page (one round trip): the round/tick text, the phase, each robot the page
    says it drew with the canvas's colour at that point, and the LLM calls shown in flight."""
    result: dict[str, Any] = page.evaluate(
        """() => {
             const canvas = document.getElementById('world');
             const ctx = canvas.getContext('2d');
             const dpr = canvas.width / canvas.clientWidth;
             const robots = window.crossllmView.frame.robots.map((r) => {
               const d = ctx.getImageData(Math.round(r.px * dpr), Math.round(r.py * dpr), 1, 1).data;
               return {...r, rgb: [d[0], d[1], d[2]]};
             });
             const calls = [...document.querySelectorAll('#inflight .call')].map((n) =>
               [n.children[0].textContent, n.children[2].textContent]);
             return {shown: document.getElementById('roundtick').textContent,
                     phase: document.getElementById('phase').textContent, robots, calls};
           }"""
    )
    return result


def _rgb(color: str) -> tuple[int, int, int]:
    return int(color[1:3], 16), int(color[3:5], 16), int(color[5:7], 16)


def _save(page: Any, path: Path, name: str) -> None:
    page.screenshot(path=str(path / name), full_page=True)
    if os.environ.get("CROSSLLM_VIEW_DOCS") == "1":
        (REPO / "docs").mkdir(exist_ok=True)
        shutil.copy(path / name, REPO / "docs" / name)


def _asyncio_run(main: Callable[[], Any]) -> None:
    """asyncio.run(main()) in a thread of its own (Playwright's sync API keeps a loop in this one)."""
    import asyncio

    failure: list[BaseException] = []

    def body() -> None:
        try:
            asyncio.run(main())
        except BaseException as exc:  # re-raised below
            failure.append(exc)

    thread = threading.Thread(target=body)
    thread.start()
    thread.join(120)
    assert not thread.is_alive(), "the publisher did not finish within 120 s"
    if failure:
        raise failure[0]


def _run_in_thread(cfg: Any, run_id: str, out: Path, router: str) -> tuple[threading.Thread, dict[str, Any]]:
    result: dict[str, Any] = {}

    def body() -> None:
        try:
            result["summary"] = launch_distributed(cfg, run_id, out, router, timeout_s=300)
        except BaseException as exc:  # reported by the test
            result["error"] = exc

    thread = threading.Thread(target=body, daemon=True)
    thread.start()
    return thread, result


def test_the_page_follows_runs_live_and_keeps_their_final_tables(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds, browser: Any
) -> None:
    run_id = unique_run_id("view")
    # C4 with five robot processes (a round lasts long enough to be watched on two cores); each
    # boundary's stub reply takes 0.8 s, so the calls in flight can be seen too
    roster = [slot.model_dump(mode="json") for slot in generated_roster(ROBOTS)]
    overrides = [("rounds", ROUNDS), ("max_ticks", 400), ("seed", 1), ("roster", roster),
                 ("llm.stub_latency_ms", 800.0)]  # fmt: skip
    cfg = resolve_config("C4", overrides=overrides)
    ids = {f"r{i}" for i in range(1, ROBOTS + 1)}
    with view_process(run_id, zenoh_router, tmp_path / "view.log") as (url, proc):
        page, errors = _open(browser, url, 1600, 1000)
        assert page.text_content("#roundtick") == "round 0 · tick 0"
        assert page.text_content("#phase") == "waiting for the run"

        thread, result = _run_in_thread(cfg, run_id, tmp_path / "run1", zenoh_router)
        seen: list[tuple[int, int]] = []  # (round, tick) shown while the phase is `running`
        phases: set[str] = set()
        drawn: list[list[dict[str, Any]]] = []
        inflight_seen: list[list[str]] = []
        shot = False
        deadline = time.monotonic() + 300
        while thread.is_alive():
            assert time.monotonic() < deadline, "the run did not end within 300 s"
            look = _sample(page)
            shown, phase = look["shown"], look["phase"]
            match = ROUND_TICK.match(shown or "")
            assert match, f"round/tick text {shown!r}"
            phases.add(phase)
            if phase == "running":
                pair = (int(match[1]), int(match[2]))
                if not seen or seen[-1] != pair:
                    seen.append(pair)
                robots = look["robots"]
                if robots:
                    drawn.append(robots)
                moving = sum(not r["done"] for r in robots)
                if not shot and pair[1] >= 5 and len(robots) == ROBOTS and moving >= 3:
                    # the page's pause (Space) holds the picture while the screenshot is taken
                    assert page.evaluate("window.crossllmView.pause(true)") is True
                    shot = _sample(page)["phase"] == "running"
                    if shot:
                        _save(page, tmp_path, "view-running.png")
                    assert page.evaluate("window.crossllmView.pause(false)") is False
            inflight_seen.extend(look["calls"])
            time.sleep(0.02)
        thread.join()
        assert "error" not in result, result.get("error")

        # while it ran: the round/tick text advanced, never backwards, through several rounds
        assert len(seen) >= 4, seen
        assert seen == sorted(seen), seen
        assert len({k for k, _ in seen}) >= 2 and max(t for _, t in seen) > 0, seen
        # "joining" lasts a few ms now that the services start forked (tests/unit/test_view_state.py
        # and this file's health check see it); the page's 20 ms samples need not catch it
        assert {"boundary", "running"} <= phases, phases
        assert shot, f"no mid-run screenshot taken: {seen}"
        # the robots were drawn where the page says, in their colours, and they moved
        assert drawn and all(len(frame) == ROBOTS for frame in drawn)
        assert {r["id"] for r in drawn[-1]} == ids
        checked = 0
        for frame in drawn:
            for r in frame:
                alone = all(abs(o["px"] - r["px"]) + abs(o["py"] - r["py"]) > 30 for o in frame if o is not r)
                if alone:
                    assert max(abs(a - b) for a, b in zip(r["rgb"], _rgb(r["color"]), strict=True)) <= 40, r
                    checked += 1
        assert checked >= ROBOTS, drawn
        r1_positions = {(round(f[0]["px"]), round(f[0]["py"])) for f in drawn if f[0]["id"] == "r1"}
        assert len(r1_positions) >= 3, r1_positions
        # LLM calls were seen in flight, with their elapsed time
        assert inflight_seen, "no LLM call was shown in flight"
        for label, elapsed in inflight_seen:
            assert re.fullmatch(r"r[1-5] (init|refine) → p[1-6]", label), label
            assert re.fullmatch(r"\d+ ms|\d+(\.\d)? s", elapsed), elapsed

        # after the run: phase done, the final table equals records.csv, the exports are named
        page.wait_for_function(
            "() => document.getElementById('phase').textContent === 'done'", timeout=20_000
        )
        expected = _records(tmp_path / "run1")
        assert len(expected) == ROUNDS * ROBOTS
        filled = f"() => document.querySelectorAll('#rounds td[data-tick]').length === {len(expected)}"
        page.wait_for_function(filled, timeout=10_000)
        assert _table(page) == expected
        assert str(tmp_path / "run1") in (page.text_content("#exports") or "")
        arms = page.eval_on_selector_all(
            "#robots tbody tr", "(rows) => rows.map((r) => r.cells[4].textContent)"
        )
        assert len(arms) == ROBOTS and all("→" in a for a in arms), arms  # each robot's UCB arm -> next arm
        sources = page.eval_on_selector_all(
            "#robots tbody tr", "(rows) => rows.map((r) => r.cells[3].textContent)"
        )
        assert all(s.startswith(f"p{ROUNDS} · ") for s in sources), sources  # the last policy, its source
        time.sleep(0.5)
        _save(page, tmp_path, "view-final.png")
        status, health = _get(f"{url}/health")
        assert (
            status == 200 and health["phase"] == "done" and health["round"] == ROUNDS and health["runs"] == 1
        )
        assert health["rejected"] == 0, health
        assert errors == []

        # a second run under the same run id: the page starts over and ends with that run's table
        cfg2 = resolve_config("C4", overrides=[("rounds", 2), ("max_ticks", 300), ("seed", 2)])
        thread, result = _run_in_thread(cfg2, run_id, tmp_path / "run2", zenoh_router)
        thread.join(300)
        assert not thread.is_alive() and "error" not in result, result.get("error")
        expected2 = _records(tmp_path / "run2")
        assert len(expected2) == 6
        page.wait_for_function(
            f"() => document.getElementById('phase').textContent === 'done' && "
            f"document.querySelectorAll('#rounds td[data-tick]').length === {len(expected2)}",
            timeout=20_000,
        )
        assert _table(page) == expected2
        assert "run 2 under this id" in (page.text_content("#meta") or "")
        status, health = _get(f"{url}/health")
        assert health["runs"] == 2 and health["round"] == 2
        assert errors == []
        page.close()
        assert proc.poll() is None


def test_a_flood_of_bad_messages_is_counted_and_the_view_keeps_serving(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    import asyncio

    from services.bus.zenoh_bus import ZenohBus

    run_id = unique_run_id("viewflood")
    garbage = [b"", b"\xff\xfe", b"not json", b"[" * 5000, b'{"schema_version": 2}', b"NaN",
               b'{"round": 1, "tick": "x", "robots": []}', b"{" + b'"a":1,' * 20000 + b'"b":1}']  # fmt: skip
    # reliable keys only (progress is best effort: the router may drop some of a burst)
    targets = [keys.world_status(run_id), keys.world_round_end(run_id), keys.robot_policy(run_id, "r1"),
               keys.telemetry_ticks(run_id, "r2"), keys.board_round(run_id),
               keys.telemetry_llm(run_id, "r3")]  # fmt: skip
    sent = 2400

    async def flood(endpoint: str) -> None:
        bus = await ZenohBus.connect([endpoint])
        try:
            for i in range(sent):
                bus.publish_raw(targets[i % len(targets)], garbage[i % len(garbage)])
                if i % 200 == 0:
                    await asyncio.sleep(0.01)
            # then a valid status: the view still follows the run
            await bus.publish(
                keys.world_status(run_id), m.RunStatus(phase="waiting", message="waiting for robot/r1")
            )
            await asyncio.sleep(0.5)
        finally:
            await bus.close()

    with view_process(run_id, zenoh_router, tmp_path / "view.log") as (url, proc):
        _asyncio_run(lambda: flood(zenoh_router))
        deadline = time.monotonic() + 15
        while True:
            status, health = _get(f"{url}/health")
            if health["rejected"] >= sent or time.monotonic() > deadline:
                break
            time.sleep(0.3)
        assert status == 200
        assert health["rejected"] == sent, health  # every one counted once (a rejection each)
        assert health["phase"] == "joining", health
        _, state = _get(f"{url}/state")
        reasons = state["run"]["rejected"]["by_reason"]
        assert (
            set(reasons) <= {"not_json", "too_deep", "schema_version", "invalid"}
            and sum(reasons.values()) == sent
        )
        assert state["run"]["message"] == "waiting for robot/r1"
        assert proc.poll() is None
        log = (tmp_path / "view.log").read_text()
        assert len(log.splitlines()) < 40, log  # rejections are logged at a bounded rate, not one line each


def test_a_browser_that_stops_reading_gets_coalesced_updates(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds
) -> None:
    import asyncio

    from services.bus.zenoh_bus import ZenohBus

    run_id = unique_run_id("viewslow")
    updates = 3000
    robots = [f"r{i}" for i in range(1, 4)]

    def rss_kib(pid: int) -> int:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    async def publish(endpoint: str) -> None:
        bus = await ZenohBus.connect([endpoint])
        try:
            await bus.publish(keys.world_status(run_id), m.RunStatus(phase="running", round=1))
            for t in range(1, updates + 1):
                progress = m.TickProgress(round=1, tick=t, robots=[
                    m.RobotProgress(robot_id=rid, x=float(t % 50), y=float(i), distance=1.0, action="FORWARD",
                                    done=False) for i, rid in enumerate(robots)])  # fmt: skip
                await bus.publish(keys.telemetry_progress(run_id), progress)
                if t % 100 == 0:
                    await asyncio.sleep(0.05)
            await asyncio.sleep(0.5)
        finally:
            await bus.close()

    with view_process(run_id, zenoh_router, tmp_path / "view.log") as (url, proc):
        port = int(url.rsplit(":", 1)[1])
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small window: the server must wait
        sock.settimeout(5)
        sock.connect(("127.0.0.1", port))
        sock.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n")
        head = sock.recv(1024)
        assert head.startswith(b"HTTP/1.1 200"), head
        before = rss_kib(proc.pid)
        started = time.monotonic()
        _asyncio_run(lambda: publish(zenoh_router))  # meanwhile the client reads nothing
        elapsed = time.monotonic() - started
        grown = rss_kib(proc.pid) - before
        _, health = _get(f"{url}/health")
        assert health["tick"] == updates and health["clients"] == 1, health
        # now read what the stream holds: a bounded number of events, the last with the last tick
        sock.settimeout(1.0)
        data = b""
        while True:
            try:
                chunk = sock.recv(1 << 16)
            except TimeoutError:
                break
            if not chunk:
                break
            data += chunk
        sock.close()
        events = [json.loads(line[6:]) for line in data.split(b"\n") if line.startswith(b"data: ")]
        ticks = [e["run"]["tick"] for e in events if "run" in e]
        print(f"\n{updates} updates in {elapsed:.1f} s: {len(events)} events read, RSS +{grown} KiB")
        assert ticks and ticks[-1] == updates, ticks[-5:]
        assert len(events) <= elapsed * 10 + 20, len(events)  # at most 10 a second, everything coalesced
        assert grown < 30_000, grown


def _advice_rows(page: Any) -> dict[str, dict[str, Any]]:
    """The advice table as shown: robot -> policy cell, reply result, the texts (unfolded) and the
    changes listed."""
    rows: list[dict[str, Any]] = page.evaluate(
        """() => [...document.querySelectorAll('#advice tbody tr[data-robot]')].map((tr) => {
             const td = tr.children;
             const texts = {};
             for (const node of td[3].querySelectorAll('.advice-text')) {
               const full = node.tagName === 'DETAILS' ? node.querySelector('div') : node;
               texts[node.dataset.field] = full.textContent.replace(/^(summary|why)/, '');
             }
             return {robot: tr.dataset.robot, policy: td[1].firstChild.textContent,
                     mode: td[1].querySelector('.sub').textContent, result: td[2].textContent, texts,
                     changed: [...td[4].querySelectorAll('.diff')].map((d) =>
                       d.firstChild.textContent.trim())};
           })"""
    )
    return {row["robot"]: row for row in rows}


def test_the_view_shows_each_robots_advice_and_fits_1280_px(
    tmp_path: Path, zenoh_router: str, unique_run_id: RunIds, browser: Any
) -> None:
    """Issue #23 item 5: per robot the latest reply's texts (escaped, folded, unfoldable), the mode,
    the parse result and the policy's changes against the policy before, as records.csv and the
    transcripts have them; the run's cost at its price table; the robots table fits 1280 px."""
    run_id = unique_run_id("advice")
    prices = {
        "Llama-3.3-70B-Instruct": {"input": 0.13, "output": 0.40},
        "Phi-4": {"input": 0.07, "output": 0.14},
    }
    overrides = [("rounds", 3), ("max_ticks", 60), ("seed", 2), ("llm.prices", prices)]
    cfg = resolve_config("C4", overrides=overrides)
    with view_process(run_id, zenoh_router, tmp_path / "view.log") as (url, _proc):
        page, errors = _open(browser, url, 1280, 800)
        thread, result = _run_in_thread(cfg, run_id, tmp_path / "run", zenoh_router)
        thread.join(300)
        assert not thread.is_alive() and "error" not in result, result.get("error")
        page.wait_for_function(
            "() => [...document.querySelectorAll('#advice tbody tr[data-robot]')].filter((tr) =>"
            " tr.children[1].firstChild.textContent === 'p3').length === 3", timeout=20_000,
        )  # fmt: skip
        run = tmp_path / "run"
        with (run / "records.csv").open() as f:
            records = {(int(r["round"]), r["robot_id"]): r for r in csv.DictReader(f)}
        lines = (run / "llm_transcripts.jsonl").read_text().splitlines()
        replies = {(t["robot_id"], t["round"]): parse_policy_reply(t["reply"]) or {}
                   for t in map(json.loads, lines)}  # fmt: skip
        policy = ("step_size", "near_step_size", "max_turn_deg", "align_threshold_deg", "near_distance",
                  "far_misaligned", "far_aligned", "near_misaligned", "near_aligned")  # fmt: skip
        for details in page.query_selector_all("#advice details"):  # unfold every folded text
            details.click()
        page.wait_for_timeout(300)
        shown = _advice_rows(page)
        assert set(shown) == {"r1", "r2", "r3"}
        for rid, row in shown.items():
            last, before = records[(3, rid)], records[(2, rid)]
            assert row["policy"] == "p3" and row["mode"] == last["ucb_arm"]
            assert row["result"] == "parsed" and last["policy_source"] == "llm"
            reply = replies[(rid, 3)]
            assert " ".join(row["texts"]["summary"].split()) == " ".join(reply["cross_llm_summary"].split())
            assert " ".join(row["texts"]["rationale"].split()) == " ".join(reply["rationale"].split())
            want = [f for f in policy if float_or(last[f]) != float_or(before[f])]
            assert row["changed"] == want, (rid, row["changed"], want)
        # the unfolded texts stay unfolded while the page redraws
        assert page.evaluate("document.querySelectorAll('#advice details[open]').length") == len(
            page.query_selector_all("#advice details")
        )
        # the cost of the run at its price table (r3's Llama-3.1 is not priced), beside the calls
        calls = [json.loads(line) for line in (run / "llm_calls.jsonl").read_text().splitlines()]
        total = sum(c["cost_usd"] for c in calls)
        assert total > 0 and f"${total:.4f}" in page.text_content("#llm-stats")
        # both tables fit the 1280 px window: nothing wider than its card, no page scrolling sideways
        widths = page.evaluate(
            """() => ({page: document.documentElement.scrollWidth,
                      robots: [document.getElementById('robots').scrollWidth,
                               document.querySelector('.robots-card').clientWidth],
                      advice: [document.getElementById('advice').scrollWidth,
                               document.querySelector('.advice-card').clientWidth]})"""
        )
        assert widths["page"] <= 1280, widths
        assert widths["robots"][0] <= widths["robots"][1], widths
        assert widths["advice"][0] <= widths["advice"][1], widths
        for details in page.query_selector_all("#advice details[open]"):  # fold them again for the picture
            details.click()
        page.wait_for_timeout(300)
        _save(page, tmp_path, "view-advice.png")
        # remote text is text: an advice carrying markup is shown as written, never parsed
        hostile = '<img src=x onerror="window.pwned=1"><b>bold</b>'
        page.evaluate(
            "(t) => { const v = window.crossllmView; v.pause(true);"
            " v.state.robots[0].advice.summary = t; v.pause(false); }", hostile,
        )  # fmt: skip
        page.wait_for_timeout(300)
        assert page.evaluate("document.querySelectorAll('#advice img').length") == 0
        assert hostile in (page.text_content("#advice") or "")
        assert page.evaluate("window.pwned === undefined")
        assert not errors, errors
        page.close()


def float_or(value: str) -> float | str:
    try:
        return float(value)
    except ValueError:
        return value
