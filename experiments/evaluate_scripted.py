"""Evaluate the scripted heuristic and the random policy on a scenario; draw the pictures.

``python -m experiments.evaluate_scripted --scenario 4L-SmallEmpty --episodes 20`` evaluates
both policies over 20 episodes each under ``jit(vmap)``, prints the markdown table (mean ± std of
time cost, robot collisions, cubes delivered, decisions), and writes to ``--out``:

* ``observation.png``: every channel of robot 0's observation at reset beside the global map,
* ``trajectories_<policy>.png``: one episode's robot trajectories, robot collisions as red
  crosses (the paper's Fig. 5),
* ``results.json`` and ``table.md``.

This is what ``make train`` runs until the trainer exists.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

POLICIES = ("scripted", "random")


def _positive_int(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name} must be a positive integer, got {text!r}"
            ) from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {text!r}")
        return value

    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.evaluate_scripted",
        description="Evaluate the scripted heuristic and the random policy on a grid-world "
        "scenario (mean ± std over episodes) and write observation/trajectory PNGs.",
    )
    parser.add_argument("--scenario", default="4L-SmallEmpty", help="one of the 16 paper scenarios")
    parser.add_argument(
        "--episodes", type=_positive_int("--episodes"), default=20, help="episodes per policy"
    )
    parser.add_argument(
        "--policy",
        default=None,
        help=f"evaluate only this policy ({' | '.join(POLICIES)}); default: both",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default runs/evaluate/<scenario>)"
    )
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the evaluation")
    parser.add_argument(
        "--cells-per-metre",
        type=_positive_int("--cells-per-metre"),
        default=None,
        help="grid resolution (default: the env's default)",
    )
    parser.add_argument(
        "--trajectory-steps",
        type=_positive_int("--trajectory-steps"),
        default=2000,
        help="env steps recorded for the trajectory picture",
    )
    parser.add_argument("--no-render", action="store_true", help="skip the PNGs")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.policy is not None and args.policy not in POLICIES:
        parser.error(f"unknown --policy {args.policy!r}; allowed: {', '.join(POLICIES)}")

    import jax

    import gridworld
    from gridworld import evaluate, policies

    kwargs = {} if args.cells_per_metre is None else {"cells_per_metre": args.cells_per_metre}
    try:
        env = gridworld.make(args.scenario, **kwargs)
    except ValueError as err:
        parser.error(str(err))
    params = env.default_params
    out = args.out or Path("runs") / "evaluate" / args.scenario
    out.mkdir(parents=True, exist_ok=True)

    chosen = POLICIES if args.policy is None else (args.policy,)
    fns = policies.BY_NAME
    key = jax.random.key(args.seed)
    results = []
    for k, name in enumerate(chosen):
        print(f"[evaluate] {args.scenario}: {name}, {args.episodes} episodes ...", file=sys.stderr)
        res = evaluate.evaluate(
            env,
            fns[name],
            jax.random.fold_in(key, k),
            args.episodes,
            params,
            scenario=args.scenario,
            policy_name=name,
        )
        results.append(res)
    table = evaluate.markdown_table(results)
    print(table)
    (out / "table.md").write_text(table + "\n")
    (out / "results.json").write_text(json.dumps([r.summary() for r in results], indent=2) + "\n")

    if not args.no_render:
        from gridworld import render

        obs, _ = jax.jit(env.reset)(jax.random.fold_in(key, 100), params)
        written = [
            render.render_observation(
                obs, out / "observation.png", 0, tuple(getattr(env, "robot_types", ()))
            )
        ]
        for k, name in enumerate(chosen):
            rec = evaluate.record_episode(
                env, fns[name], jax.random.fold_in(key, 200 + k), params, args.trajectory_steps
            )
            written.append(
                render.render_episode(
                    env, rec, out / f"trajectories_{name}.png", title=f"{args.scenario}, {name}"
                )
            )
        for path in written:
            print(f"wrote {path}")
    print(f"wrote {out / 'table.md'} and {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
