"""The world service: `WorldService.run` is the run (wait for the roster, restore, then per round
the boundary, the rollout, the evaluation episodes, the commit); `python -m services.world` runs it.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import time
from pathlib import Path

import click

from contracts import keys
from contracts import messages as m
from services import health, options, runtime
from services.bus import Bus, Subscription, query_handler
from services.world.evals import EvalFailed, run_evals
from services.world.rounds import WorldRounds
from services.world.state import Phase, RollBack, RunFailed, Unrecoverable
from shared.config import ConfigError, ExperimentConfig
from shared.evaluation import evaluates_after
from shared.prices import NANO
from shared.wire import outcome_msg

log = logging.getLogger("crossllm.world")


class WorldService(WorldRounds):
    """The coordinator: runs rounds as transactions. Round k+1 starts only after metrics
    committed round k (holds every row of it) and its board is out; the run is done only after
    the exports are written. A participant that vanishes is waited for (`recover_s`): a robot
    that comes back restored to the start of the round it lost has that round replayed."""

    async def run(self) -> Phase:
        """The whole experiment ("done", or "stopped" on request at a commit); raises RunFailed
        with a clear message when it cannot finish."""
        rid, rounds = self.run_id, self.cfg.rounds
        served = [
            self.bus.serve(keys.world_config(rid), query_handler(m.ConfigQuery, self._on_config)),
            self.bus.serve(keys.world_stop(rid), query_handler(m.StopRequest, self._on_stop)),
        ]
        token = self.bus.token(keys.alive(rid, "world"))
        self._inbox = {
            robot: self.bus.subscribe(
                keys.robot_action(rid, robot),
                keys.robot_eval_action(rid, robot),
                keys.robot_joined(rid, robot),
            )
            for robot in self.order
        }
        policies = self.bus.subscribe(keys.robot_policy_all(rid), keys.robot_joined_all(rid))
        after = self.bus.subscribe(
            keys.board_round(rid),
            keys.metrics_committed(rid),
            keys.metrics_done(rid),
            keys.robot_joined_all(rid),
        )
        subs = [*self._inbox.values(), policies, after]
        presence = asyncio.create_task(self._watch_presence())
        try:
            await runtime.until_alive(self.bus, keys.alive(rid, "metrics"))  # it serves its state first
            first = await self._recovery_point() + 1
            # every round committed (a world restarted after the last commit): nothing to roll back
            self.restore_point = ("policy", first) if first <= rounds else ("round", rounds)
            if first > 1:
                log.warning("resuming run %s: rounds 1..%d committed, %d tokens spent", rid, first - 1,
                            self.tokens_spent)  # fmt: skip
            served.append(self.bus.serve(keys.world_claim(rid), query_handler(m.SlotClaim, self._on_claim)))
            await self._wait_for_participants()
            health.mark_up()
            self.running = True
            while True:
                try:
                    return await self._rounds(first, policies, after)
                except RollBack as back:  # a robot restored an older stage: everyone goes back to it
                    first = await self._roll_back(back)
        except RunFailed as exc:
            self.running = False
            await self._status("failed", 0, str(exc))
            raise
        finally:
            presence.cancel()
            for sub in subs:
                sub.close()
            for handle in served:
                handle.close()
            await runtime.leave(self.bus, rid, token)  # its last rejection report first

    async def _rounds(self, first: int, policies: Subscription, after: Subscription) -> Phase:
        """Rounds `first`..K from the restore point (the policies of round `first` first), then the
        exports; "stopped" on request at a commit. A RollBack leaves it for `run` to start again."""
        rid, rounds = self.run_id, self.cfg.rounds
        await self.bus.publish(keys.world_restore(rid), self._restore_msg())
        if first <= rounds:
            await self._status("running", first - 1, f"boundary writing the policy of round {first}")
            await self._collect_policies(policies, first, announce=True)
        for k in range(first, rounds + 1):
            log.info("round %d starts", k)
            self.restore_point = ("policy", k)
            await self._status("running", k)
            finished = await self._run_round(k)
            if evaluates_after(self.cfg, k):  # greedy episodes with theta^k, part of round k
                try:
                    self._evals = await run_evals(self, finished, k)
                except EvalFailed as exc:
                    raise RunFailed(str(exc)) from None
                await self.bus.publish(keys.world_evals(rid), self._evals)
            outcomes = []
            for robot_id in self.order:
                outcome = finished.outcome(robot_id)
                assert outcome is not None
                outcomes.append(outcome_msg(outcome))
            log.info("round %d rollout done after %d ticks", k, finished.ticks)
            boundary_started = time.perf_counter()
            self.restore_point = ("round", k)
            end = m.RoundEnd(round=k, outcomes=outcomes, tokens_spent=self.tokens_spent,
                             cost_spent_usd=self.cost_nano / NANO)  # fmt: skip
            await self.bus.publish(keys.world_round_end(rid), end)
            await self._await_commit(after, finished, end)
            log.info("round %d committed, board %d published", k, k)
            if k < rounds:
                self.restore_point = ("policy", k + 1)
                # a replayed round's board was out before: no new one triggers the boundary
                await self._collect_policies(policies, k + 1, announce=k <= self.replay_until)
                elapsed_ms = (time.perf_counter() - boundary_started) * 1000
                self.boundary_ms.append(elapsed_ms)
                log.info("boundary %d -> %d took %.1f ms", k, k + 1, elapsed_ms)
            if self.stop_requested and k < rounds:  # after the boundary the commit started:
                self.running = False  # its LLM replies (paid for) are in the checkpoints
                message = f"stopped after round {k} committed ({self.stop_requested}); resumable"
                await self._status("stopped", k, message)
                return "stopped"
        await self._await_exports(after)
        self.running = False
        await self._status("done", rounds, "all rounds complete, exports written")
        return "done"


# -- the process: `python -m services.world` (what `crossllm serve world` executes) ----------
def serve(cfg: ExperimentConfig, run_id: str, connect: list[str], join_timeout_s: float = 120.0) -> int:
    async def body(bus: Bus) -> int:
        world = WorldService(bus, cfg, run_id)
        world.timeouts.join_s = join_timeout_s
        try:
            phase = await world.run()
        except RunFailed as exc:
            log.error("run %s failed: %s", run_id, exc)
            return runtime.EXIT_FATAL if isinstance(exc, Unrecoverable) else runtime.EXIT_FAILED
        finally:
            log.info("lock-step: %d robot samples handled on the network thread, %d through the worker",
                     world.inline_samples, world.worker_samples)  # fmt: skip
        return runtime.finished("world", run_id, phase)

    return runtime.run_on_bus(connect, body, run_id, "world")


@click.command(context_settings=runtime.CONTEXT)
@runtime.run_id_option
@runtime.connect_option
@runtime.log_option
@options.config_preset_option(several=False, envvar="CROSSLLM_CONFIG")
@options.config_file_option(envvar="CROSSLLM_CONFIG_FILE")
@options.set_option
@click.option("--join-timeout", envvar="CROSSLLM_JOIN_TIMEOUT", type=float, default=120.0, show_default=True)
@click.option("--robots", envvar="CROSSLLM_ROBOTS", type=click.IntRange(min=1, max=64), default=None,
              help="Roster of N generated robots [CROSSLLM_ROBOTS].")  # fmt: skip
def main(run_id: str, connect: str, log_level: str, config: str | None, config_file: Path | None,
         sets: tuple[str, ...], join_timeout: float, robots: int | None) -> None:  # fmt: skip
    """The world: owns poses, ticks and rounds; waits for its roster."""
    runtime.setup_logging(log_level)
    try:
        cfg = runtime.config_from_flags(config, config_file, sets, robots)
    except ConfigError as exc:
        runtime.fail_usage(str(exc))
    sys.exit(serve(cfg, run_id, runtime.endpoints(connect), join_timeout))
