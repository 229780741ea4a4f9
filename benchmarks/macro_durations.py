"""How long is a joint macro-transition? The evidence behind the robot task's γ.

``python -m benchmarks.macro_durations [--scenario 4L-SmallEmpty] [--steps 600]`` steps one
environment with the random and the scripted policy and prints the distribution of the joint
transition's duration (primitive steps until some robot's macro-action ends, ``info["duration"]``)
and the robot decisions per transition. algo-spec §8 asks for ``γ_prim`` such that
``γ_prim ** median(duration) ≈ 0.85`` (the reference's per-decision discount for 4-robot teams).
"""

from __future__ import annotations

import argparse

import jax
import numpy as np


def durations(scenario: str, policy_name: str, steps: int, seed: int) -> tuple[np.ndarray, ...]:
    """(durations i32[steps], decisions i32[steps]) of one policy's rollout (auto-reset)."""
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
            return (obs2, state2, key), (info["duration"], obs.decide.sum())

        return jax.lax.scan(body, (obs, state, key), None, length=steps)[1]

    dur, dec = run(jax.random.key(seed))
    return np.asarray(dur), np.asarray(dec)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.macro_durations", description=__doc__)
    p.add_argument("--scenario", default="4L-SmallEmpty")
    p.add_argument("--steps", type=int, default=600, help="joint transitions per policy")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print(f"{args.scenario}: joint macro-transition duration (primitive steps), {args.steps} steps")
    print("| policy | median | mean | p10 | p90 | decisions per transition |")
    print("|---|---|---|---|---|---|")
    for name in ("random", "scripted"):
        dur, dec = durations(args.scenario, name, args.steps, args.seed)
        p10, p90 = np.percentile(dur, [10, 90])
        print(
            f"| {name} | {np.median(dur):g} | {dur.mean():.2f} | {p10:g} | {p90:g} | "
            f"{dec.mean():.2f} |"
        )


if __name__ == "__main__":
    main()
