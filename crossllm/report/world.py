"""The report's world figure (issue #11): the robots' paths in the world, with its obstacles.

Drawn for every run whose config.json has obstacles: one panel per such run, the obstacle
rectangles (inclusive patches, so each covers [x0 - 0.5, x1 + 0.5] x [y0 - 0.5, y1 + 0.5]), the
goal patch, each robot's start, every round's path faintly and the last round's boldly; a round
that timed out ends in a cross.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.artist import Artist
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from contracts import messages as m
from crossllm.report.load import RunData
from shared.exports import read_rows

PATHS_PNG = "fig_world_paths.png"


def obstacles_of(factors: Mapping[str, Any]) -> list[tuple[int, int, int, int]]:
    world = factors.get("world")
    if not isinstance(world, Mapping):
        return []
    out = []
    for o in world.get("obstacles") or ():
        if isinstance(o, Mapping):
            try:
                out.append((int(o["x0"]), int(o["y0"]), int(o["x1"]), int(o["y1"])))
            except (KeyError, TypeError, ValueError):
                continue
    return out


def read_paths(
    run_dir: Path,
) -> tuple[dict[tuple[str, int], list[tuple[float, float]]], set[tuple[str, int]]]:
    """(robot, round) -> the poses of that round from ticks.csv (start, then every x_next), and the
    robot-rounds whose last action ended on the goal patch; none when ticks.csv is missing or is
    not a ticks.csv export."""
    paths: dict[tuple[str, int], list[tuple[float, float]]] = {}
    reached: set[tuple[str, int]] = set()
    file = run_dir / "ticks.csv"
    if not file.is_file():
        return paths, reached
    try:
        rows = read_rows(m.TickRow, file)
    except (OSError, ValueError):
        return paths, reached
    for row in rows:
        key = (row.robot_id, row.round)
        points = paths.setdefault(key, [(row.x, row.y)])
        points.append((row.x_next, row.y_next))
        if row.on_goal_next:
            reached.add(key)
    return paths, reached


def draw_world_paths(runs: Sequence[RunData], path: Path, colors: Sequence[str]) -> bool:
    """Write the figure for the runs with obstacles; False (nothing written) when there are none."""
    chosen = [run for run in runs if obstacles_of(run.factors)]
    if not chosen:
        return False
    fig = Figure(figsize=(max(6.4, 5.0 * len(chosen)), 6.0), layout="constrained")
    axes = fig.subplots(1, len(chosen), squeeze=False)[0]
    for n, (ax, run) in enumerate(zip(axes, chosen, strict=True)):
        world = run.factors.get("world") or {}
        lo, hi = int(world.get("min", -50)) - 0.5, int(world.get("max", 50)) + 0.5
        for x0, y0, x1, y1 in obstacles_of(run.factors):
            ax.add_patch(Rectangle((x0 - 0.5, y0 - 0.5), x1 - x0 + 1, y1 - y0 + 1, facecolor="0.55",
                                   edgecolor="0.25", lw=0.8, zorder=2))  # fmt: skip
        paths, reached = read_paths(run.path)
        order = [rid for rid, _ in run.roster]
        last = max((k for _, k in paths), default=0)
        for (rid, k), points in sorted(paths.items(), key=lambda item: (item[0][1] == last, item[0])):
            color = colors[order.index(rid) % len(colors)] if rid in order else "0.3"
            xs, ys = [p[0] for p in points], [p[1] for p in points]
            bold = k == last
            ax.plot(xs, ys, color=color, lw=1.6 if bold else 0.6, alpha=1.0 if bold else 0.3, zorder=3)
        for (rid, k), points in paths.items():
            if (rid, k) not in reached:  # a timeout: where the robot was stuck
                ax.plot(*points[-1], marker="x", color="k", ms=5, mew=1.2, zorder=4)
            if k == last and rid in order:
                ax.plot(*points[0], marker="o", color=colors[order.index(rid) % len(colors)], ms=6, zorder=4)
        goal = run.factors.get("goal") or (0, 0)
        ax.add_patch(Rectangle((goal[0] - 0.5, goal[1] - 0.5), 1, 1, color="#E69F00", zorder=5))
        ax.plot(goal[0], goal[1], marker="*", color="#E69F00", ms=14, mec="k", zorder=5)
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_aspect("equal")
        ax.set_title(
            f"({chr(ord('a') + n)}) {run.label}: paths in the world, round {last} bold", fontsize=9.5
        )
        ax.set_xlabel("x", fontsize=9)
        ax.set_ylabel("y", fontsize=9)
        ax.tick_params(labelsize=8)
    handles: list[Artist] = [
        Line2D([], [], color=colors[i % len(colors)], lw=1.6) for i in range(len(chosen[0].roster))
    ]
    names = [f"{rid} ({model})" for rid, model in chosen[0].roster]
    handles += [Rectangle((0, 0), 1, 1, facecolor="0.55", edgecolor="0.25"), Line2D([], [], color="#E69F00",
                marker="*", ls="none", ms=10, mec="k")]  # fmt: skip
    handles.append(Line2D([], [], color="k", marker="x", ls="none", ms=5, mew=1.2))
    names += ["obstacle", "goal", "timeout (end)"]
    fig.legend(
        handles, names, loc="outside lower center", ncol=min(len(names), 3), fontsize=8.5, frameon=False
    )
    fig.savefig(path, dpi=130, bbox_inches="tight")
    return True


def world_markdown(runs: Sequence[RunData], fig: str) -> list[str]:
    """The report's section on the world figure, when one was drawn."""
    chosen = [run for run in runs if obstacles_of(run.factors)]
    if not chosen:
        return []
    rects = "; ".join(
        f"{run.label}: " + ", ".join(f"[{a}, {b}]..[{c}, {d}]" for a, b, c, d in obstacles_of(run.factors))
        for run in chosen
    )
    return [
        "## Paths in the world",
        "",
        f"![Paths in the world]({fig})",
        "",
        f"*Every round's path (faint) and the last round's (bold) from ticks.csv; a cross marks where a "
        f"round timed out; obstacles in grey ({rects}).*",
        "",
    ]
