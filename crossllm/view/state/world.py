"""The world's messages: its configuration (the roster, K and T_max, its restore point), its
status, boundaries, tick progress and round ends."""

from __future__ import annotations

from contracts import messages as m
from crossllm.view.state.bounds import MAX_ROBOTS, SECTIONS, TRAIL_POINTS, heading_of, text
from crossllm.view.state.core import StateCore
from crossllm.view.state.tables import Cell, RobotView
from shared.config import ConfigError, resolve_config
from shared.robot.agent import start_pose


class WorldMessages(StateCore):
    """What the world says: configuration, status, boundary, progress, round end."""

    # -- the world's configuration ------------------------------------------------------------------
    def on_config(self, key: str, reply: m.ConfigReply, now: float) -> None:
        """The world's answer to a ConfigQuery: the roster, the world, K and T_max, and its
        restore point. A new epoch whose restore point is the run's start means a new run (or a
        world restarted before round 1 committed: that round is run again anyway); a new epoch
        restoring policy c+1 is a restarted or resumed world: rounds past c will be run again."""
        if reply.run_id != self.run_id:
            self.reject(key, "wrong_sender", f"view: configuration of run {text(reply.run_id, 64)}")
            return
        try:
            cfg = resolve_config(file_values=reply.config, where="world configuration")
        except (ConfigError, ValueError) as exc:
            self.reject(key, "invalid", f"view: {text(exc, 300)}")
            return
        if len(cfg.robots) > MAX_ROBOTS:
            self.reject(key, "invalid", f"view: a roster of {len(cfg.robots)} robots")
            return
        self._arrived(now)
        restore = reply.restore
        fresh_start = restore is None or (restore.stage == "policy" and restore.round == 1)
        changed_config = self.config_doc is not None and self.config_doc != reply.config
        new_epoch = restore is not None and self.epoch is not None and restore.epoch != self.epoch
        has_data = bool(self.rounds) or any(r.policy_round for r in self.robots.values())
        # a new run only when the last one left data: a boundary of policy 1 may have started it
        # already (new_run kept the old configuration until this reply replaces it: then this
        # reply is that run's, whatever of it arrived first)
        if self.config_kept:
            self.config_kept = False
        elif has_data and (changed_config or (new_epoch and fresh_start)):
            self.new_run(now)
        elif new_epoch and restore is not None:  # the same run, its world restarted (or resumed)
            last_kept = restore.round - 1 if restore.stage == "policy" else restore.round
            for k in [k for k in self.rounds if k > last_kept]:
                del self.rounds[k]
            self.ended = {k for k in self.ended if k <= last_kept}
            if self.terminal:
                self._set_phase("joining")
            self._touch("rounds", "run")
        self.want_config = False
        if restore is not None:
            self.epoch = restore.epoch
        if self.cfg is not None and self.config_doc == reply.config:
            return
        self.cfg, self.config_doc = cfg, reply.config
        old = self.robots
        self.robots = {}
        for slot_index, slot in enumerate(cfg.robots):
            pose = start_pose(cfg, slot)
            robot = old.get(slot.robot_id) or RobotView(slot.robot_id, slot_index)
            robot.slot, robot.model = slot_index, text(slot.model, 80)
            robot.start, robot.start_heading = (pose.x, pose.y), pose.heading
            if slot.robot_id not in old:
                robot.to_start()
                robot.new_trail(0, [robot.start])
            self.robots[slot.robot_id] = robot
        for gone in set(old) - set(self.robots):
            self.reject(key, "unknown_robot", f"view: {text(gone, 64)} is not in the world's roster")
        for cells in self.rounds.values():
            for rid in [rid for rid in cells if rid not in self.robots]:
                del cells[rid]
        self._touch(*SECTIONS)

    # -- the world ----------------------------------------------------------------------------------
    def on_status(self, key: str, msg: m.RunStatus, now: float) -> None:
        self._arrived(now)
        self.world_phase, self.message = msg.phase, text(msg.message)
        if msg.phase == "waiting":
            # after an end: a new run under this id, or this one resumed (the configuration says which)
            if self.terminal or self.phase in ("idle", "joining"):
                self._set_phase("joining")
            self.want_config = True
        elif msg.phase == "running":
            if msg.message.startswith("boundary"):  # the world collects the policies of round+1
                p = msg.round + 1
                if p == 1 and (self.rounds or self.round > 1):
                    self.new_run(now, keep_config=True)  # round 1's boundary again: a new run
                    self.world_phase, self.message = msg.phase, text(msg.message)
                    self.want_config = True
                self._set_phase("boundary")
                self.round = max(self.round, msg.round)
                self._start_calls(p, "init" if p == 1 else "refine", now)
            elif self._round_ok(key, msg.round, "RunStatus"):
                self._begin_round(msg.round)
                self._set_phase("running")
        else:
            if msg.phase == "done" and self.cfg is not None:
                self.round = max(self.round, msg.round)
            self._set_phase(msg.phase)
            for robot in self.robots.values():
                robot.pending = None
            self._touch("robots", "llm")
        self._touch("run")

    def _begin_round(self, k: int) -> None:
        """Round k's ticks start (or its first progress arrived): trails start at the starts."""
        if k <= self.round and (k != self.round or self.phase == "running" or k in self.ended):
            return
        self.round, self.tick = k, 0
        for robot in self.robots.values():
            robot.to_start()
            robot.new_trail(k, [robot.start])
            robot.pending = None
        self._touch("run", "robots", "llm")

    def on_boundary(self, key: str, msg: m.BoundaryStart, now: float) -> None:
        if not self._round_ok(key, msg.policy_round, "BoundaryStart"):
            return
        self._arrived(now)
        p = msg.policy_round
        if p == 1 and (self.rounds or self.round > 1):
            self.new_run(now, keep_config=True)
            self.want_config = True
        if self.round >= p and self.phase == "running":
            return  # a repeat after its round started
        self._set_phase("boundary")
        self._start_calls(p, msg.stage, now)

    def on_progress(self, key: str, msg: m.TickProgress, now: float) -> None:
        if not self._round_ok(key, msg.round, "TickProgress"):
            return
        if self.cfg is not None and not 0 <= msg.tick <= self.cfg.max_ticks:
            self.reject(key, "invalid", f"view: TickProgress at tick {msg.tick}")
            return
        if msg.round < self.round or (msg.round == self.round and msg.tick < self.tick):
            return  # droppable telemetry, overtaken by a newer snapshot
        self._arrived(now)
        if msg.round > self.round or (self.phase != "running" and msg.round not in self.ended):
            self._begin_round(msg.round)
            if not self.terminal:
                self._set_phase("running")
        self.tick = msg.tick
        world = self.cfg.world_spec if self.cfg is not None else None
        for r in msg.robots[:MAX_ROBOTS]:
            robot = self._robot(key, r.robot_id, "TickProgress")
            if robot is None:
                continue
            exact = getattr(r, "heading", None)  # published by worlds that send it (see the report)
            if isinstance(exact, float | int):
                robot.heading, robot.heading_from = float(exact) % 360.0, "world"
            else:
                moved = heading_of(world.size if world else 101.0, bool(world and world.topology == "torus"),
                                   robot.x, robot.y, r.x, r.y)  # fmt: skip
                if moved is not None:
                    robot.heading, robot.heading_from = moved, "motion"
            robot.x, robot.y, robot.distance = r.x, r.y, r.distance
            robot.action, robot.done = r.action, r.done
            if robot.trail_round != msg.round:
                robot.new_trail(msg.round, [robot.start])
            if not robot.trail or robot.trail[-1] != (r.x, r.y):
                robot.trail.append((r.x, r.y))
                if len(robot.trail) > TRAIL_POINTS:
                    robot.new_trail(msg.round, robot.trail[::2], robot.trail_exact)
        self._touch("run", "robots")

    def on_round_end(self, key: str, msg: m.RoundEnd, now: float) -> None:
        if not self._round_ok(key, msg.round, "RoundEnd"):
            return
        self._arrived(now)
        k = msg.round
        cells = self._cells(k)
        for o in msg.outcomes[:MAX_ROBOTS]:
            robot = self._robot(key, o.robot_id, "RoundEnd")
            if robot is None:
                continue
            cell = cells.setdefault(o.robot_id, Cell())
            cell.success, cell.finish_tick = o.success, o.finish_tick
            if k >= self.round:
                robot.x, robot.y, robot.distance, robot.done = o.final_x, o.final_y, o.final_distance, True
                robot.heading, robot.heading_from = o.final_heading % 360.0, "exact"
                if robot.trail_round == k and robot.trail and robot.trail[-1] != (o.final_x, o.final_y):
                    robot.trail.append((o.final_x, o.final_y))
        self.ended.add(k)
        if k >= self.round and not self.terminal:
            self.round = k
            self.tick = max(self.tick, max((o.finish_tick for o in msg.outcomes), default=self.tick))
            last = self.cfg is not None and k >= self.cfg.rounds
            self._set_phase("finishing" if last else "committing")
        self._touch("run", "robots", "rounds")
