"""Dynamics-match report: the grid world against the pymunk reference (``make check-dynamics``).

    python -m experiments.check_dynamics            # full matrix (every layout x robot type)
    python -m experiments.check_dynamics --quick    # SmallEmpty only (a minute or two)

Writes ``benchmarks/results/dynamics_match.json`` (every record, the summaries, the tolerances)
and ``benchmarks/results/dynamics_match.md`` (the tables), and prints the markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from gridworld.layouts import LAYOUTS
from gridworld.physics import match as M
from gridworld.physics.world import ROBOT_TYPES

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
EPISODE_TEAMS = {
    "4L": ("lifting",) * 4,
    "4P": ("pushing",) * 4,
    "4T": ("throwing",) * 4,
    "4R": ("rescue",) * 4,
    "2L+2P": ("lifting", "lifting", "pushing", "pushing"),
    "2L+2T": ("lifting", "lifting", "throwing", "throwing"),
}
MIXED_LAYOUTS = ("LargeEmpty",)  # mixed teams only here (each team/layout costs a compile)


KNOWN_MISMATCHES = [
    "## Known mismatches (why the tolerances are not met everywhere)",
    "",
    "1. Durations: the grid charges every 45° heading change separately ((45° − 15°)/3 + 3 "
    "settle = 13 sim steps, plus a final face-the-target turn and settle), where the "
    "reference turns once, continuously, towards the next waypoint (15° free) and drives; "
    "its 8-connected paths are also up to 8% longer than the any-angle line. So the grid is "
    "slower on short and turning moves (median ratio ≈ 0.9, ≈ −27 sim steps); long moves "
    "(≥ 300 sim steps) mostly fall inside the tolerance.",
    "2. Obstacle collisions the grid misses: the grid stops 2 cells (8.3 cm) from the target "
    "instead of 7.35-7.95 cm, checks only the cells ahead of the origin, and does not model "
    "the 7 mm hook box. A physics robot sent to a target within ~3 cm of a wall touches it "
    "(as the reference does) and the action ends as an obstacle collision; the grid "
    "reports a normal end. Never the other way round.",
    "3. End positions beyond one cell: mostly pushing and throwing robots driving to points "
    "near cubes or walls (physical cube contact, sliding along walls), and actions whose ends "
    "differ because of point 2.",
    "4. Episodes: robot-robot collisions are bodies in contact in physics, origins closer "
    "than 0.07 m in the grid; robots 0.08-0.10 m apart front to back already touch, so "
    "physics counts 1.5-5x more robot collisions, collided actions end early and the "
    "open-loop replay falls out of step with the grid (cubes are no longer where the "
    "recorded actions go). Closed loop, the scripted heuristic transfers for rescue but not "
    "for lifting: most likely its 'ready to lift' test needs the exact grid cell and "
    "heading, the physics robot stops 1.76 instead of 2 cells short, and the heuristic "
    "repeats a no-op staging move (~2 sim steps in the reference, one 41.7-step primitive "
    "step in the grid) until the inactivity cutoff.",
]


def _cache() -> None:
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(RESULTS.parents[1] / ".cache" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def summarise_macros(records: list[M.MacroRecord], tol: M.Tolerances = M.TOL) -> dict:
    """Per-group statistics of macro-action records."""
    cell = 1.0 / M.CELLS_PER_METRE
    same = [r for r in records if r.same_end]
    done = [r for r in same if r.grid_end_kind == "done"]
    dist = np.array([r.end_distance_m / cell for r in done]) if done else np.zeros(0)
    ratio = np.array([r.duration_ratio for r in done if r.grid_sim_steps >= 50])
    return {
        "n": len(records),
        "same_end": len(same) / max(len(records), 1),
        "n_done_both": len(done),
        "within_tolerance": float(np.mean([r.within(tol) for r in done])) if done else 1.0,
        "end_within_1_cell": float(np.mean(dist <= tol.end_cells + 1e-9)) if done else 1.0,
        "end_median_cells": float(np.median(dist)) if done else 0.0,
        "end_max_cells": float(dist.max()) if done else 0.0,
        "duration_ratio_median": float(np.median(ratio)) if ratio.size else 1.0,
        "duration_within": float(
            np.mean(
                [
                    abs(r.physics_sim_steps - r.grid_sim_steps)
                    <= tol.duration_rel * max(r.grid_sim_steps, r.physics_sim_steps)
                    + tol.duration_abs
                    for r in done
                ]
            )
        )
        if done
        else 1.0,
        "same_effect": float(np.mean([r.grid_effect == r.physics_effect for r in records]))
        if records
        else 1.0,
    }


def run_macros(layouts, robot_types, seeds, n_actions) -> list[M.MacroRecord]:
    out = []
    for layout in layouts:
        for robot_type in robot_types:
            t0 = time.time()
            jitted = M._Jitted(M.grid_env(layout, (robot_type,)))
            for seed in seeds:
                out += M.macro_sequence(layout, robot_type, seed, n_actions, jitted)
            print(f"  macro {layout:12s} {robot_type:8s} {time.time() - t0:5.1f} s", flush=True)
    return out


def run_episodes(layouts, teams, seeds, max_decisions, closed_loop=()) -> list[M.EpisodeRecord]:
    out = []
    for layout in layouts:
        for name, team in teams.items():
            if "+" in name and layout not in MIXED_LAYOUTS:
                continue
            t0 = time.time()
            jitted = M._Jitted(M.grid_env(layout, team))
            for seed in seeds:
                out.append(M.episode(layout, team, seed, max_decisions, jitted))
                if (layout, name) in closed_loop:
                    out.append(M.episode(layout, team, seed, max_decisions, jitted, replay=False))
            print(f"  episode {layout:12s} {name:6s} {time.time() - t0:5.1f} s", flush=True)
    return out


def _fmt(x: float, digits: int = 2) -> str:
    return f"{x:.{digits}f}"


def macro_table(records: list[M.MacroRecord]) -> list[str]:
    lines = [
        "| layout | robot | n | same end | both done | end ≤ 1 cell | median / max end (cells) "
        "| median duration ratio | duration within tol | all within tol | same effect |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple[str, str], list] = {}
    for r in records:
        groups.setdefault((r.layout, r.robot_type), []).append(r)
    for (layout, robot_type), recs in groups.items():
        lines.append(_macro_row(layout, robot_type, summarise_macros(recs)))
    lines.append(_macro_row("**all**", "", summarise_macros(records)))
    return lines


def _macro_row(layout: str, robot_type: str, s: dict) -> str:
    cells = [
        layout,
        robot_type,
        str(s["n"]),
        _fmt(s["same_end"]),
        str(s["n_done_both"]),
        _fmt(s["end_within_1_cell"]),
        f"{_fmt(s['end_median_cells'])} / {_fmt(s['end_max_cells'])}",
        _fmt(s["duration_ratio_median"]),
        _fmt(s["duration_within"]),
        _fmt(s["within_tolerance"]),
        _fmt(s["same_effect"]),
    ]
    return "| " + " | ".join(cells) + " |"


def episode_table(records: list[M.EpisodeRecord]) -> list[str]:
    lines = [
        "| layout | team | mode | time grid / physics (s) | Δ time "
        "| robot collisions grid / physics | Δ | cubes grid / physics | Δ "
        "| decisions grid / physics | end grid / physics |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        cells = [
            r.layout,
            r.team,
            r.mode,
            f"{_fmt(r.grid_time_s, 1)} / {_fmt(r.physics_time_s, 1)}",
            _fmt(r.physics_time_s - r.grid_time_s, 1),
            f"{r.grid_robot_collisions} / {r.physics_robot_collisions}",
            str(r.physics_robot_collisions - r.grid_robot_collisions),
            f"{r.grid_cubes} / {r.physics_cubes}",
            str(r.physics_cubes - r.grid_cubes),
            f"{r.grid_decisions} / {r.physics_decisions}",
            f"{r.grid_end} / {r.physics_end}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def markdown(macros, episodes, command: str, seconds: float) -> str:
    tol = M.TOL
    head = [
        "# Dynamics match: grid world (24 cells/m) vs pymunk reference",
        "",
        f"Command: `{command}` ({seconds:.0f} s on this machine).",
        "",
        "Tolerances (what a 24 cells/m grid can promise): end positions within "
        f"{tol.end_cells:g} cell (4.17 cm); durations within {tol.duration_rel:.0%} plus "
        f"{tol.duration_abs:g} sim steps (stand-off rounding to whole cells and 45° headings); "
        "the same end effector outcome; per episode the same cubes delivered.",
        "",
        "## Per macro-action (single robot, fixed seeded sequences; physics started from the "
        "grid's state before every action)",
        "",
        "Durations: physics sim steps / the grid's modelled sim steps (`macro_sim_steps`), for "
        "actions where both ended normally ('done') and the grid took ≥ 50 sim steps.",
        "",
    ]
    body = macro_table(macros) + ["", "## Per episode (four-robot teams, scripted heuristic)", ""]
    body += [
        "replay: the physics robots execute the grid episode's macro-actions (each robot its own "
        "sequence, in order) until one runs out; closed_loop: the heuristic acts on the physics "
        "state through GridView.",
        "",
    ]
    return "\n".join(head + body + episode_table(episodes) + ["", *KNOWN_MISMATCHES]) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="SmallEmpty only")
    parser.add_argument("--actions", type=int, default=20, help="macro-actions per sequence")
    parser.add_argument("--seeds", type=int, default=1, help="seeds per sequence / episode")
    parser.add_argument("--max-decisions", type=int, default=1200)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    _cache()
    t0 = time.time()
    layouts = ("SmallEmpty",) if args.quick else LAYOUTS
    seeds = list(range(args.seeds))
    print("macro-actions ...", flush=True)
    macros = run_macros(layouts, ROBOT_TYPES, seeds, args.actions)
    print("episodes ...", flush=True)
    closed = {("SmallEmpty", "4L"), ("SmallEmpty", "4R")}
    episodes = run_episodes(layouts, EPISODE_TEAMS, seeds, args.max_decisions, closed)
    seconds = time.time() - t0
    command = "python -m experiments.check_dynamics" + (" --quick" if args.quick else "")
    md = markdown(macros, episodes, command, seconds)
    args.out.mkdir(parents=True, exist_ok=True)
    payload = {
        "command": command,
        "seconds": seconds,
        "tolerances": M.as_dict(M.TOL),
        "macro_summary": summarise_macros(macros),
        "macro_actions": [M.as_dict(r) for r in macros],
        "episodes": [M.as_dict(r) for r in episodes],
    }
    (args.out / "dynamics_match.json").write_text(json.dumps(payload, indent=1))
    (args.out / "dynamics_match.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
