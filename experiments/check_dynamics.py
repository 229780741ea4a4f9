"""Dynamics-match report: the grid world against the pymunk reference (``make check-dynamics``).

    python -m experiments.check_dynamics            # every layout x robot type, 8 actions each,
                                                    # SmallEmpty episodes (4L, 4R): ~5 min here
    python -m experiments.check_dynamics --full     # 20 actions each, every layout x team episode,
                                                    # replayed and closed loop (~26 min here)
    python -m experiments.check_dynamics --quick    # SmallEmpty only
    python -m experiments.check_dynamics --from-json benchmarks/results/dynamics_match.json
        # re-derive causes, summaries and tables from stored records (seconds, no simulation)

Writes ``benchmarks/results/dynamics_match.json`` (every record with its mismatch cause, the
summaries, the tolerances) and ``benchmarks/results/dynamics_match.md`` (the tables), and prints
the markdown. One grid env is compiled per (layout, team) and reused for every seed and action
(persistent compilation cache in ``.cache/jax``, so a second run skips the compiles).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

from gridworld.layouts import LAYOUTS
from gridworld.physics import match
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
DEFAULT_ACTIONS, FULL_ACTIONS = 8, 20
DEFAULT_EPISODES = {("SmallEmpty", "4L"), ("SmallEmpty", "4R")}
CLOSED_LOOP = {("SmallEmpty", "4L"), ("SmallEmpty", "4R")}  # --full: every episode pair
# The reference has no episode cap: an episode ends when every cube is delivered or after 100
# decisions per robot without a delivery (docs/simulation.md §9). This cap only bounds a runaway
# run.
EPISODE_DECISION_CAP = 3000


KNOWN_MISMATCHES = [
    "## Remaining mismatches",
    "",
    "Every macro-action outside the tolerances is given the first cause that applies "
    "(`gridworld.physics.match.MacroRecord.cause`; table above). The pymunk side follows the "
    "reference controller (docs/simulation.md §4): straight drives of "
    "0.0237/0.128/0.222/0.326 m take 24/129/223/327 sim steps (reference 26/130/224/328), "
    "turns add 10/25/40/55 steps for "
    "45/90/135/180° (reference ~10/25/36/54), robot and obstacle collisions are body contacts "
    "(including hook boxes and carried cubes) checked after 5 mm of travel or when stopped. "
    "Every cause except 'unexplained' is a grid-world rule:",
    "",
    *[f"* **{k}**: {v}." for k, v in match.CAUSES.items() if k != "unexplained"],
    "",
    "Episodes: robot-robot collisions are body contacts in physics (the 0.06 m wide, 0.095-0.101 "
    "m long footprints touch at origin distances up to ~0.10 m), origins closer than 0.07 m in "
    "the grid, so physics counts more; a collided action ends early and the open-loop replay "
    "falls out of step with the grid (cubes are no longer where the recorded actions go). "
    "Closed loop, the scripted heuristic acts on the physics state seen through GridView: "
    "lifting, rescue and the mixed teams deliver every cube in both simulators "
    "(tests/test_physics_match.py, slow), while pushing and throwing teams do not:",
    "",
    "* **pushing**: the grid pushes a cube only when two cells behind it are free and moves "
    "it by whole cells along 8 headings, so cubes within about three cells of a wall move "
    "only along it, while physics pushes them at any angle; physics in turn stops robots whose "
    "pushed cube is pinned or slides on a wall (the 'blocked' cause above). Which one delivers "
    "more depends on the layout (table above; `--full` runs every layout).",
    "* **throwing**: a physics thrower driving straight at a cube on a wall cell meets it with "
    "its hook box about 9 mm before its planned stop, short of the 5 mm arrival tolerance, so "
    "it never throws it; the grid takes it. The heuristic also throws some wall cubes away "
    "from the receptacle (its direction home is read from the cells the robot can stand on); "
    "in the grid such cubes are thrown again, in physics they stay on the wall and the "
    "inactivity rule ends the episode.",
]


def _cache() -> None:
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(RESULTS.parents[1] / ".cache" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def summarise_macros(records: list[match.MacroRecord], tol: match.Tolerances = match.TOL) -> dict:
    """Per-group statistics of macro-action records."""
    cell = 1.0 / match.CELLS_PER_METRE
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
        "match": float(np.mean([r.matches(tol) for r in records])) if records else 1.0,
        "causes": cause_counts(records, tol),
    }


def cause_counts(
    records: list[match.MacroRecord], tol: match.Tolerances = match.TOL
) -> dict[str, int]:
    """Number of macro-actions per mismatch cause ('' = matched)."""
    out = {k: 0 for k in ("", *match.CAUSES)}
    for r in records:
        out[r.cause(tol)] += 1
    return out


def cause_table(records: list[match.MacroRecord]) -> list[str]:
    counts = cause_counts(records)
    n = max(len(records), 1)
    lines = ["| outcome | macro-actions | share |", "|---|---|---|"]
    for k, v in counts.items():
        lines.append(f"| {k or 'match (within every tolerance)'} | {v} | {v / n:.2f} |")
    return lines


FAILURES: list[str] = []  # cells whose grid side raised (reported, the rest still runs)


def _failed(what: str, err: Exception) -> None:
    msg = f"{what}: {type(err).__name__}: {str(err).splitlines()[0][:160]}"
    FAILURES.append(msg)
    print(f"  FAILED {msg}", flush=True)


def run_macros(layouts, robot_types, seeds, n_actions) -> list[match.MacroRecord]:
    out = []
    for layout in layouts:
        for robot_type in robot_types:
            t0 = time.time()
            try:
                jitted = match.JittedGridEnv(match.grid_env(layout, (robot_type,)))
                for seed in seeds:
                    out += match.macro_sequence(layout, robot_type, seed, n_actions, jitted)
            except Exception as e:  # noqa: BLE001 - a broken cell must not hide the others
                _failed(f"macro {layout} {robot_type}", e)
            print(f"  macro {layout:12s} {robot_type:8s} {time.time() - t0:5.1f} s", flush=True)
    return out


def run_episodes(
    layouts, teams, seeds, max_decisions, closed_loop=(), only=None
) -> list[match.EpisodeRecord]:
    """Scripted episodes (open-loop replay; also closed loop for ``closed_loop`` pairs, or for
    every pair when it is None);
    ``only`` restricts the (layout, team name) pairs."""
    out = []
    for layout in layouts:
        for name, team in teams.items():
            if "+" in name and layout not in MIXED_LAYOUTS:
                continue
            if only is not None and (layout, name) not in only:
                continue
            t0 = time.time()
            try:
                jitted = match.JittedGridEnv(match.grid_env(layout, team))
                for seed in seeds:
                    out.append(match.episode(layout, team, seed, max_decisions, jitted))
                    if closed_loop is None or (layout, name) in closed_loop:
                        ep = match.episode(layout, team, seed, max_decisions, jitted, replay=False)
                        out.append(ep)
            except Exception as e:  # noqa: BLE001
                _failed(f"episode {layout} {name}", e)
            print(f"  episode {layout:12s} {name:6s} {time.time() - t0:5.1f} s", flush=True)
    return out


def _fmt(x: float, digits: int = 2) -> str:
    return f"{x:.{digits}f}"


def macro_table(records: list[match.MacroRecord]) -> list[str]:
    lines = [
        "| layout | robot | n | same end | both done | end ≤ 1 cell | median / max end (cells) "
        "| median duration ratio | duration within tol | all within tol | same effect | match |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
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
        _fmt(s["match"]),
    ]
    return "| " + " | ".join(cells) + " |"


def episode_table(records: list[match.EpisodeRecord]) -> list[str]:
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


def markdown(macros, episodes, command: str, seconds: float, max_decisions: int) -> str:
    tol = match.TOL
    head = [
        "# Dynamics match: grid world (24 cells/m) vs pymunk reference",
        "",
        f"Command: `{command}` ({seconds:.0f} s on this machine).",
        "",
        "Tolerances (what a 24 cells/m grid can promise): end positions within "
        f"{tol.end_cells:g} cell (4.17 cm); durations within {tol.duration_rel:.0%} plus "
        f"{tol.duration_abs:g} sim steps (stand-off rounding to whole cells and 45° headings); "
        "the same end (normal / obstacle / robot collision / cap) and the same end effector "
        "outcome; per episode the same cubes delivered. A macro-action *matches* when all of "
        "these hold ('match' column); 'all within tol' is the position and duration test over "
        "the actions that ended normally in both.",
        "",
        "## Per macro-action (single robot, fixed seeded sequences; physics started from the "
        "grid's state before every action)",
        "",
        "Durations: physics sim steps / the grid's modelled sim steps (`macro_sim_steps`), for "
        "actions where both ended normally ('done') and the grid took ≥ 50 sim steps.",
        "",
    ]
    body = macro_table(macros) + ["", "### Outcomes by cause", "", *cause_table(macros)]
    body += ["", "## Per episode (four-robot teams, scripted heuristic)", ""]
    body += [
        "replay: the physics robots execute the grid episode's macro-actions (each robot its own "
        "sequence, in order) until one runs out; closed_loop: the heuristic acts on the physics "
        "state through GridView. Both simulators run an episode until every cube is delivered "
        "(terminated) or the reference's inactivity rule ends it (truncated: 100 decisions per "
        f"robot without a delivery); capped: still running at the safety cap of {max_decisions} "
        "decisions.",
        "",
    ]
    failed = (
        ["", "## Cells that failed to run", "", *[f"* {f}" for f in FAILURES]] if FAILURES else []
    )
    tail = episode_table(episodes) + failed + ["", *KNOWN_MISMATCHES]
    return "\n".join(head + body + tail) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    scope = parser.add_mutually_exclusive_group()
    scope.add_argument("--quick", action="store_true", help="SmallEmpty only")
    scope.add_argument(
        "--full",
        action="store_true",
        help=f"{FULL_ACTIONS} actions per sequence and every layout x team episode",
    )
    parser.add_argument("--actions", type=int, default=None, help="macro-actions per sequence")
    parser.add_argument("--seeds", type=int, default=1, help="seeds per sequence / episode")
    parser.add_argument(
        "--max-decisions",
        type=int,
        default=EPISODE_DECISION_CAP,
        help="safety cap on an episode's decisions (the reference has none: episodes end by "
        "delivering every cube or by the inactivity rule)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument(
        "--from-json",
        type=Path,
        default=None,
        metavar="PATH",
        help="re-derive the causes, summaries and tables of the records in PATH (a "
        "dynamics_match.json) with the present classification, without simulating",
    )
    args = parser.parse_args(argv)
    if args.max_decisions < 1:
        parser.error(f"--max-decisions={args.max_decisions}: must be a positive integer")
    if args.from_json is not None:
        if not args.from_json.is_file():
            parser.error(f"--from-json {args.from_json}: no such file")
        write_report(*records_from_json(args.from_json), args.out)
        return
    _cache()
    t0 = time.time()
    layouts = ("SmallEmpty",) if args.quick else LAYOUTS
    n_actions = args.actions or (FULL_ACTIONS if args.full else DEFAULT_ACTIONS)
    max_decisions = args.max_decisions
    seeds = list(range(args.seeds))
    print("macro-actions ...", flush=True)
    macros = run_macros(layouts, ROBOT_TYPES, seeds, n_actions)
    print("episodes ...", flush=True)
    only = None if args.full else DEFAULT_EPISODES
    closed = None if args.full else CLOSED_LOOP  # None: every pair
    episodes = run_episodes(layouts, EPISODE_TEAMS, seeds, max_decisions, closed, only)
    seconds = time.time() - t0
    given = sys.argv[1:] if argv is None else list(argv)
    command = " ".join(["python -m experiments.check_dynamics", *given])
    write_report(macros, episodes, command, seconds, max_decisions, args.out)


def records_from_json(path: Path) -> tuple[list, list, str, float, int]:
    """(macro records, episode records, command, seconds, max decisions) of a stored report.

    The stored causes are dropped: they are recomputed by the present ``MacroRecord.cause``.
    """
    data = json.loads(path.read_text())
    macros = []
    for row in data["macro_actions"]:
        fields = {k: v for k, v in row.items() if k != "cause"}
        fields["grid_end"], fields["physics_end"] = (
            tuple(fields["grid_end"]),
            tuple(fields["physics_end"]),
        )
        macros.append(match.MacroRecord(**fields))
    episodes = [match.EpisodeRecord(**row) for row in data["episodes"]]
    FAILURES[:] = data.get("failures", [])
    return macros, episodes, data["command"], data["seconds"], data["max_decisions"]


def write_report(macros, episodes, command: str, seconds: float, max_decisions: int, out: Path):
    """Write ``dynamics_match.{json,md}`` under ``out`` and print the markdown."""
    md = markdown(macros, episodes, command, seconds, max_decisions)
    out.mkdir(parents=True, exist_ok=True)
    payload = {
        "command": command,
        "seconds": seconds,
        "max_decisions": max_decisions,
        "tolerances": match.as_dict(match.TOL),
        "causes": match.CAUSES,
        "macro_summary": summarise_macros(macros),
        "macro_actions": [match.as_dict(r) | {"cause": r.cause()} for r in macros],
        "episodes": [match.as_dict(r) for r in episodes],
        "failures": FAILURES,
    }
    (out / "dynamics_match.json").write_text(json.dumps(payload, indent=1))
    (out / "dynamics_match.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
