"""Record a ``make train`` run in ``benchmarks/results/make_train.json``.

    python -m benchmarks.make_train_record RUN_DIR --started UNIX_SECONDS [--out PATH]

Reads RUN_DIR's ``config.json`` and ``final_eval.json`` (the trained team's final greedy
evaluation beside the random and scripted policies) and writes ``{"scenario", "decisions",
"episodes", "wall_s", "trained", "random", "scripted", "beats_random"}`` where each policy has
``cubes``, ``time_cost``, ``collisions`` and ``return`` as ``{"mean", "std"}`` over episodes,
``wall_s`` is the time from ``--started`` to now, and ``beats_random`` says whether the team
delivered more cubes than random play with a lower time cost.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from experiments import run_dir as rdir
from experiments.tasks import GRID


def _policy(row: dict[str, Any]) -> dict[str, dict[str, float]]:
    metrics = GRID.metrics.items()
    return {m: {"mean": row[f"{k}_mean"], "std": row[f"{k}_std"]} for m, k in metrics}


def record(run: Path, started: float) -> dict[str, Any]:
    rd = rdir.RunDir(run)
    cfg, final = rd.read_config(), json.loads(rd.final_json.read_text())
    base = final.get("baselines")
    if not base:
        raise ValueError(
            f"{rd.final_json} has no random/scripted baselines (--baseline-episodes 0?)"
        )
    trained = _policy(final["pooled"][0])
    rand = _policy(base["random"])
    return {
        "scenario": cfg["scenario"],
        "algo": cfg["algo"],
        "decisions": cfg["steps"],
        "episodes": final["pooled"][0]["episodes"],
        "wall_s": round(time.time() - started, 1),
        "git_commit": cfg.get("versions", {}).get("git_commit"),
        "trained": trained,
        "random": rand,
        "scripted": _policy(base["scripted"]),
        "beats_random": bool(
            trained["cubes"]["mean"] > rand["cubes"]["mean"]
            and trained["time_cost"]["mean"] < rand["time_cost"]["mean"]
        ),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.make_train_record", description=__doc__)
    p.add_argument("run", type=Path, help="the run directory make train wrote")
    p.add_argument("--started", type=float, required=True, help="start time (Unix seconds)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/make_train.json"))
    args = p.parse_args(argv)
    try:
        result = record(args.run, args.started)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: cannot record {args.run}: {e}", file=sys.stderr)
        return 2
    rdir.write_json(args.out, result)
    t, r = result["trained"], result["random"]
    print(
        f"make train: {result['wall_s']:.0f} s; cubes {t['cubes']['mean']:.1f} (random "
        f"{r['cubes']['mean']:.1f}), time cost {t['time_cost']['mean']:.1f} s (random "
        f"{r['time_cost']['mean']:.1f}); beats random: {result['beats_random']} -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
