"""`ViewState`, the run as the view shows it (every handler), what browsers get of it (sections,
snapshot, health), and `Cursor`, what one browser has seen."""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from typing import Any

from crossllm.view.state.board import BoardMessages
from crossllm.view.state.bounds import SECTIONS, text
from crossllm.view.state.robots import RobotMessages
from crossllm.view.state.world import WorldMessages


class ViewState(WorldMessages, RobotMessages, BoardMessages):
    """The run as the view shows it. `version` grows with every change; `versions[section]` is
    the version that last changed the section; `generation` grows when a new run starts."""

    # -- what browsers get --------------------------------------------------------------------------
    def section(self, name: str) -> Any:
        if name == "run":
            return self._run_json()
        if name == "robots":
            return [r.public() for r in sorted(self.robots.values(), key=lambda r: r.slot)]
        if name == "rounds":
            return [
                {"round": k, "cells": {rid: c.public() for rid, c in cells.items()}}
                for k, cells in sorted(self.rounds.items())
            ]
        if name == "llm":
            inflight = [{"robot": r.robot_id, **r.pending} for r in self.robots.values() if r.pending]
            lat = list(self.latencies)
            return {
                "inflight": inflight, "recent": list(self.recent)[::-1], "calls": self.calls,
                "fallbacks": self.fallbacks, "tick_calls": self.tick_calls, "cost_usd": self.cost_usd,
                "latency_p50": statistics.median(lat) if lat else None,
                "latency_max": max(lat) if lat else None,
            }  # fmt: skip
        raise KeyError(name)

    def _run_json(self) -> dict[str, Any]:
        cfg = self.cfg
        config = None
        if cfg is not None:
            spec = cfg.world_spec
            config = {
                "config": text(cfg.config, 80), "seed": cfg.seed, "rounds": cfg.rounds,
                "max_ticks": cfg.max_ticks, "goal": list(cfg.goal),
                "world": {"min": spec.min_pcor, "max": spec.max_pcor, "topology": spec.topology,
                          # issue #11: drawn by the page; absent for the paper's open world
                          **({"obstacles": [[b.x0, b.y0, b.x1, b.y1] for b in spec.obstacles]}
                             if spec.obstacles else {})},
                "controller": cfg.controller, "board": cfg.board, "ucb": cfg.ucb, "llm": cfg.llm.backend,
            }  # fmt: skip
        return {
            "run_id": self.run_id, "phase": self.phase, "world_phase": self.world_phase,
            "message": self.message, "round": self.round, "tick": self.tick,
            "last_ended": max(self.ended, default=0), "committed": self.committed,
            "config": config, "exports": self.exports, "runs": self.runs, "generation": self.generation,
            "messages": self.messages, "link": self.link, "link_detail": self.link_detail,
            "rejected": self.rejected, "services": dict(sorted(self.services.items())),
            "presence": sorted(self.presence), "started_ms": self.started_ms, "updated_ms": self.updated_ms,
        }  # fmt: skip

    def snapshot(self) -> dict[str, Any]:
        """Everything (what `/state` returns and a new browser's first message holds)."""
        return Cursor().diff(self, 0.0) or {}

    def health(self) -> dict[str, Any]:
        return {
            "status": "ok", "run_id": self.run_id, "phase": self.phase, "round": self.round,
            "tick": self.tick, "zenoh": self.link, "messages": self.messages,
            "rejected": self.rejected["total"], "runs": self.runs,
        }  # fmt: skip


@dataclass
class Cursor:
    """What one browser has seen: section versions, the run generation and per robot the trail
    generation and length. `diff` returns only what changed since (None when nothing did)."""

    generation: int = -1
    seen: dict[str, int] = field(default_factory=dict)
    trails: dict[str, tuple[int, int]] = field(default_factory=dict)
    version: int = -1

    def diff(self, state: ViewState, now: float) -> dict[str, Any] | None:
        out: dict[str, Any] = {}
        if state.generation != self.generation:
            out["reset"] = True
            self.generation, self.seen, self.trails = state.generation, {}, {}
        for name in SECTIONS:
            if self.seen.get(name) != state.versions[name]:
                out[name] = state.section(name)
                self.seen[name] = state.versions[name]
        trails: dict[str, Any] = {}
        for rid, robot in state.robots.items():
            gen, have = self.trails.get(rid, (-1, 0))
            if gen != robot.trail_gen:
                trails[rid] = {"gen": robot.trail_gen, "from": 0, "points": [list(p) for p in robot.trail]}
            elif len(robot.trail) > have:
                trails[rid] = {"gen": gen, "from": have, "points": [list(p) for p in robot.trail[have:]]}
            else:
                continue
            self.trails[rid] = (robot.trail_gen, len(robot.trail))
        for rid in [rid for rid in self.trails if rid not in state.robots]:
            del self.trails[rid]
        if trails:
            out["trails"] = trails
        self.version = state.version
        if not out:
            return None
        out["version"] = state.version
        out["server_ms"] = now * 1000
        return out
