"""Re-evaluate the latest good checkpoint of a run and draw its policies' trajectories.

    python -m experiments.evaluate RUN_DIR [--episodes 20] [--render N] [--sim grid|pymunk]

Writes ``RUN_DIR/eval/<checkpoint>/``: ``table.md`` and ``results.json`` (mean ± std over the
episodes of time cost, robot collisions, cubes delivered, return, win rate, per seed and pooled)
and, with ``--render N``, ``trajectories_<member>_ep<i>.png`` for N episodes of every (setting,
seed): each robot's path over the layout, robot collisions as red crosses
(:func:`gridworld.render.render_episode`). Damaged checkpoints are reported and skipped.

``--sim`` chooses the simulator the policy is evaluated in: ``grid`` (the training grid
world) or ``pymunk`` (the physics reference, :mod:`gridworld.physics`): the same episodes count
in the grid world, then every member's greedy policy runs ``--episodes`` episodes in the
pymunk environment, acting on the grid world's observation of the physics state
(:mod:`gridworld.physics.policy_eval`); ``table.md`` and ``results.json`` give both, side by
side (``results.json["pymunk"]`` holds the physics summary). ``--max-decisions`` caps a physics
episode (capped episodes are counted in ``capped``; their numbers are lower bounds).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments import checkpoint as ckpt
from experiments import logging_utils as lu
from experiments import run_dir as rdir
from experiments import settings as st

EVAL_SALT = 1 << 29
# simulator name -> None while not available, else make_env(resolved) -> (env, env_params)
SIMULATORS: dict[str, Any] = {"grid": "training", "pymunk": "physics reference"}
PYMUNK_SALT = 1 << 28


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description="Re-evaluate the latest good checkpoint of a training run and render "
        "trajectories (robot collisions marked) into RUN_DIR/eval/<checkpoint>/.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run directory")
    p.add_argument(
        "--episodes", default="20", metavar="N", help="episodes per seed/setting (default: 20)"
    )
    p.add_argument(
        "--render",
        default="0",
        metavar="N",
        help="render N episodes per seed/setting (default: 0)",
    )
    p.add_argument(
        "--render-steps",
        default="1000",
        metavar="T",
        help="macro-steps recorded per rendered episode (default: 1000)",
    )
    p.add_argument(
        "--sim",
        default="grid",
        metavar="SIM",
        help=f"simulator: {', '.join(SIMULATORS)} (default: grid)",
    )
    p.add_argument("--seed", default="0", metavar="S", help="evaluation seed (default: 0)")
    p.add_argument(
        "--max-decisions",
        default="2000",
        metavar="D",
        help="robot decisions per pymunk episode at most (default: 2000)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing evaluation of the same checkpoint (default: refuse)",
    )
    return p


def _int(flag: str, text: str, lo: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise st.ConfigError(f"{flag}={text!r} must be an integer >= {lo}") from None
    if v < lo:
        raise st.ConfigError(f"{flag}={v} must be an integer >= {lo}")
    return v


def _check(args: argparse.Namespace) -> dict[str, int]:
    if args.sim not in SIMULATORS:
        raise st.ConfigError(f"unknown --sim {args.sim!r}; allowed: {', '.join(SIMULATORS)}")
    if SIMULATORS[args.sim] is None:
        ready = [k for k, v in SIMULATORS.items() if v is not None]
        raise st.ConfigError(
            f"--sim {args.sim} is not available yet; available: {', '.join(ready)}"
        )
    rdir.check_resume(args.run_dir)
    return {
        "episodes": _int("--episodes", args.episodes, 1),
        "render": _int("--render", args.render, 0),
        "render_steps": _int("--render-steps", args.render_steps, 1),
        "seed": _int("--seed", args.seed, 0),
        "max_decisions": _int("--max-decisions", args.max_decisions, 1),
    }


def main(argv: Sequence[str] | None = None, backend: Any = None) -> int:
    args = st.parse_cli(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a bad option (2)
        return args
    from experiments.train import load_backend

    try:
        opts = _check(args)
        rd = rdir.RunDir(args.run_dir)
        resolved = rd.read_config()
        backend = backend or load_backend(resolved["scenario"])
        from experiments.program import Program

        program = Program(resolved, backend)
        view = _pymunk_view(program) if args.sim == "pymunk" else None
    except (ValueError, rdir.RunDirError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    def report(msg: str) -> None:
        print(msg, file=sys.stderr)

    found = ckpt.restore_latest(rd.checkpoints, program.template(), report)
    if found.runner is None:
        print(f"error: no complete checkpoint in {rd.checkpoints}", file=sys.stderr)
        return 1
    out = rd.eval_dir / found.path.name
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        print(f"error: {out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    report(f"evaluating {found.path} ({opts['episodes']} episodes per seed/setting) ...")
    metrics = program.evaluate(found.runner, EVAL_SALT + opts["seed"], opts["episodes"])
    summary = lu.eval_summary(metrics, program.seeds, resolved["settings"])
    summary |= {"checkpoint": str(found.path), "chunk": found.chunk, "sim": args.sim}
    summary["decisions"] = found.host.get("decisions")
    labels = [st.setting_label(s) for s in resolved["settings"]] or ["default"]
    title = (
        f"{resolved['scenario']} {resolved['algo']}: {found.path.name}, "
        f"{opts['episodes']} episodes per seed (--sim {args.sim})"
    )
    table = lu.eval_markdown(summary, labels, title.replace(f"--sim {args.sim}", "grid world"))
    if view is not None:
        physics = evaluate_pymunk(program, view, found.runner, opts, backend, report)
        summary["pymunk"] = lu.eval_summary(physics, program.seeds, resolved["settings"])
        summary["pymunk"]["episode_ends"] = {
            k: int(physics[k].sum()) for k in ("terminated", "truncated", "capped")
        }
        table += "\n" + lu.eval_markdown(
            summary["pymunk"], labels, title.replace(f"--sim {args.sim}", "pymunk physics")
        )
        ends = summary["pymunk"]["episode_ends"]
        table += (
            f"\npymunk episode ends: {ends['terminated']} terminated, {ends['truncated']} "
            f"truncated (inactivity), {ends['capped']} capped at {opts['max_decisions']} "
            "decisions.\n"
        )
    (out / "table.md").write_text(table)
    rdir.write_json(out / "results.json", summary)
    print(table)
    written = [out / "table.md", out / "results.json"]
    if opts["render"]:
        written += render(program, found.runner, resolved, out, opts, backend)
    for p in written:
        print(f"wrote {p}")
    return 0


def _pymunk_view(program) -> Any:
    """The GridView of a physics env matching the run's grid env (ValueError if none)."""
    from gridworld.physics import policy_eval as pe

    if program.env is None or not hasattr(program.env, "static"):
        raise ValueError("--sim pymunk needs a grid-world run (this backend has no grid env)")
    return pe.make_view(program.env)


def evaluate_pymunk(program, view, runner, opts: dict[str, int], backend, report) -> dict:
    """{field: f64[K, S, E]} of every member's greedy policy in the pymunk environment."""
    import numpy as np

    from gridworld.physics import policy_eval as pe

    rows = []
    for k in range(program.n_settings):
        row = []
        for s in range(program.n_seeds):
            report(f"pymunk: setting {k} seed {program.seeds[s]}, {opts['episodes']} episodes ...")
            policy = backend.greedy_policy(program, program.member(runner, k, s))
            seed = PYMUNK_SALT + opts["seed"] + 1000 * s
            row.append(
                pe.evaluate_policy(view, policy, opts["episodes"], seed, opts["max_decisions"])
            )
        rows.append(row)
    return {f: np.array([[m[f] for m in row] for row in rows]) for f in pe.FIELDS}


def render(program, runner, resolved, out: Path, opts: dict[str, int], backend) -> list[Path]:
    """N trajectory PNGs per member (gridworld.evaluate.record_episode + render_episode)."""
    import jax

    from experiments.run_dir import member_names
    from gridworld import evaluate as gev
    from gridworld import render as grender

    names = member_names(program.n_settings, program.seeds)
    paths = []
    for k, row in enumerate(names):
        for s, name in enumerate(row):
            policy = backend.greedy_policy(program, program.member(runner, k, s))
            for i in range(opts["render"]):
                key = jax.random.fold_in(jax.random.key(EVAL_SALT + opts["seed"]), 1000 * s + i)
                rec = gev.record_episode(
                    program.env, policy, key, program.env_params, opts["render_steps"]
                )
                title = f"{resolved['scenario']} {resolved['algo']} {name}, episode {i}"
                path = out / f"trajectories_{name}_ep{i}.png"
                paths.append(grender.render_episode(program.env, rec, path, title=title))
    return paths


if __name__ == "__main__":
    sys.exit(main())
