"""How long is a macro-action? The evidence behind the robot task's γ.

``python -m benchmarks.macro_durations [--scenario 4L-SmallEmpty] [--steps 600]`` steps one
environment with the random and the scripted policy and prints two distributions: the joint
transition's duration (primitive steps until some robot's macro-action ends, ``info["duration"]``)
and a robot's own macro-action duration (primitive steps from one of its decisions to its next).
The reference discounts once per robot macro-action by 0.85, so the team learner's per-primitive-
step γ (:func:`qrainbow_jax.train.robot_gamma`) should give ``γ ** macro-action ≈ 0.85``; the last
column prints that value for the default configuration.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np


def durations(scenario: str, policy_name: str, steps: int, seed: int) -> tuple[np.ndarray, ...]:
    """(durations i32[steps], decide bool[steps, N]) of one policy's rollout (auto-reset).

    ``decide[t, i]``: robot i chose a new macro-action at joint step t (before the step).
    """
    import gridworld
    from gridworld import policies

    env = gridworld.make(scenario)
    params = env.default_params
    policy = policies.BY_NAME[policy_name]

    @jax.jit
    def run(key):
        k_reset, key = jax.random.split(key)
        obs, state = env.reset(k_reset, params)

        def body(carry, _):
            obs, state, key = carry
            key, k_act, k_step = jax.random.split(key, 3)
            actions = policy(k_act, obs, state, env)
            obs2, state2, _, _, _, info = env.step(k_step, state, actions, params)
            return (obs2, state2, key), (info["duration"], obs.decide)

        return jax.lax.scan(body, (obs, state, key), None, length=steps)[1]

    dur, decide = run(jax.random.key(seed))
    return np.asarray(dur), np.asarray(decide)


def robot_macro_durations(dur: np.ndarray, decide: np.ndarray) -> np.ndarray:
    """Primitive steps between each robot's consecutive decisions, pooled over robots.

    dur i32[T], decide bool[T, N] as from :func:`durations`; an episode end also ends the
    macro-action running into it (every robot decides after a reset).
    """
    start = np.concatenate([[0], np.cumsum(dur)[:-1]])  # primitive time at each joint step
    return np.concatenate([np.diff(start[decide[:, i]]) for i in range(decide.shape[1])])


def main(argv: list[str] | None = None) -> None:
    from qrainbow_jax.train import make_train_config

    p = argparse.ArgumentParser(prog="python -m benchmarks.macro_durations", description=__doc__)
    p.add_argument("--scenario", default="4L-SmallEmpty")
    p.add_argument("--steps", type=int, default=600, help="joint transitions per policy")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    gamma = make_train_config().learner.gamma
    print(f"{args.scenario}: durations in primitive steps, {args.steps} joint transitions each")
    print(
        "| policy | joint: median | joint: mean | robot macro-action: median | mean | p10 | p90 "
        f"| γ ** mean at γ = {gamma:g} |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in ("random", "scripted"):
        dur, decide = durations(args.scenario, name, args.steps, args.seed)
        macro = robot_macro_durations(dur, decide)
        p10, p90 = np.percentile(macro, [10, 90])
        print(
            f"| {name} | {np.median(dur):g} | {dur.mean():.2f} | {np.median(macro):g} | "
            f"{macro.mean():.2f} | {p10:g} | {p90:g} | {gamma ** macro.mean():.3f} |"
        )


if __name__ == "__main__":
    main()
