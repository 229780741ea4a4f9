"""How long is a macro-action? The evidence behind the robot task's γ.

``python -m scripts.macro_durations [--scenario 4L-SmallEmpty] [--steps 600]`` steps one
environment with the random and the scripted policy and prints two distributions: the joint
transition's duration (primitive steps until some robot's macro-action ends, ``info["duration"]``)
and a robot's own macro-action duration (primitive steps from one of its decisions to its next).
The reference discounts once per robot macro-action by 0.85, so the team learner's per-primitive-
step γ (:func:`qrainbow_jax.config.robot_gamma`) should give ``γ ** macro-action ≈ 0.85``; the last
column prints that value for the default configuration.

A second table measures the held self-terms of the team target: in a record's bootstrap a robot
whose macro-action is still running appears with the same held (observation, macro-action) as in
the record itself, so its Q regresses on γ^dur times its own value. It prints, per target
window, the mean window length in records, the share of windows that reach their cap before every
robot has re-decided, and the self weight E[γ^D · 1(robot still on its first macro-action)]
per robot term: for 1-step records, for fixed n-step windows, and for the ``multistep="macro"``
windows capped at n records (:func:`qrainbow_jax.targets.macro_window`).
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


def held_self_terms(
    dur: np.ndarray, decide: np.ndarray, gamma: float, n: int, until_redecided: bool
) -> tuple[float, float, float]:
    """(mean window length, share capped, self weight) of targets over windows of records.

    dur i32[T], decide bool[T, N] as from :func:`durations` (record t's ``done_next`` is
    ``decide[t + 1]``). A window starts at every record t < T − n and takes n records, or with
    ``until_redecided`` stops after the first record by whose end every robot has re-decided.
    """
    done_next, d = decide[1:], dur[:-1]
    lengths, capped, self_weight = [], [], []
    for t in range(len(d) - n):
        seen = np.zeros(decide.shape[1], bool)
        span, k = 0, 0
        while k < n:
            seen |= done_next[t + k]
            span += int(d[t + k])
            k += 1
            if until_redecided and seen.all():
                break
        lengths.append(k)
        capped.append(not seen.all())
        self_weight.append(float(np.mean(~seen)) * gamma**span)
    return float(np.mean(lengths)), float(np.mean(capped)), float(np.mean(self_weight))


def main(argv: list[str] | None = None) -> None:
    from qrainbow_jax.train import make_train_config

    p = argparse.ArgumentParser(prog="python -m scripts.macro_durations", description=__doc__)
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
    policies = ("random", "scripted")
    rollouts = {n: durations(args.scenario, n, args.steps, args.seed) for n in policies}
    for name, (dur, decide) in rollouts.items():
        macro = robot_macro_durations(dur, decide)
        p10, p90 = np.percentile(macro, [10, 90])
        print(
            f"| {name} | {np.median(dur):g} | {dur.mean():.2f} | {np.median(macro):g} | "
            f"{macro.mean():.2f} | {p10:g} | {p90:g} | {gamma ** macro.mean():.3f} |"
        )
    print(f"\nheld self-terms of the team target (γ = {gamma:g} per primitive step)")
    print("| policy | target | records per window | capped | self weight |")
    print("|---|---|---|---|---|")
    windows = [("1-step", 1, False), ("n-step, n = 3", 3, False)]
    windows += [(f"macro, at most {n}", n, True) for n in (4, 8)]
    for name, (dur, decide) in rollouts.items():
        for label, n, until in windows:
            length, capped, weight = held_self_terms(dur, decide, gamma, n, until)
            print(f"| {name} | {label} | {length:.2f} | {capped:.3f} | {weight:.3f} |")


if __name__ == "__main__":
    main()
