"""Evaluate a policy over whole episodes under ``jit(vmap)`` and summarise the paper's metrics.

A *policy* is a pure function ``policy(key, obs, state, env) -> actions`` (i32[N]); see
:mod:`gridworld.policies`. One episode runs from ``env.reset`` until the first step whose
``terminated | truncated`` is set (the env auto-resets after it, so the counters are read from
that step's ``info``, which still belongs to the finished episode).

Metrics per episode (the paper's Table III/IV and docs/simulation.md §9):

* ``time_cost``: simulated seconds until the episode ended (reference sim steps / 240),
* ``robot_collisions``: the reference's team count (sum of per-macro-action robot-hit flags),
* ``obstacle_collisions``, ``cubes_delivered``, ``decisions`` (robot decisions),
* ``primitive_steps`` (grid-world clock), ``terminated`` (every cube delivered/rescued),
  ``truncated`` (inactivity cutoff) and ``capped`` (the safety cap on macro-steps was hit; such
  an episode did not end and its numbers are a lower bound),
* ``ret``: the undiscounted team return (``"return"`` in summaries, logs and tables).

These are the trainer's names (:class:`qrainbow_jax.evaluation.EvalMetrics`), so a baseline
policy's row and a trained team's row are read the same way.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Policy = Callable[[jax.Array, Any, Any, Any], jax.Array]

# Cumulative per-episode counters read from ``info`` at the step that ends the episode.
COUNTER_KEYS = (
    "clock_seconds",
    "clock_primitive_steps",
    "robot_collisions",
    "obstacle_collisions",
    "cubes_delivered",
    "decisions",
)
# Safety cap on macro-steps per episode: the inactivity cutoff (100·N decisions without a
# delivery) ends every episode long before this in practice (at most (n_cubes+1)·100·N decisions).
DEFAULT_MAX_MACRO_STEPS = 20_000


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Per-episode metrics of one (scenario, policy) evaluation; every array is [E]."""

    scenario: str
    policy: str
    n_cubes: int
    time_cost: np.ndarray
    robot_collisions: np.ndarray
    obstacle_collisions: np.ndarray
    cubes_delivered: np.ndarray
    decisions: np.ndarray
    primitive_steps: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    capped: np.ndarray
    wall_s: float = float("nan")
    ret: np.ndarray | None = None  # undiscounted sum of info["team_reward"]

    @property
    def n_episodes(self) -> int:
        return int(self.time_cost.shape[0])

    def mean_std(self, metric: str) -> tuple[float, float]:
        """(mean, population std) of a per-episode metric over the episodes."""
        values = np.asarray(getattr(self, metric), dtype=np.float64)
        return float(values.mean()), float(values.std())

    def summary(self) -> dict[str, Any]:
        """JSON-friendly means, stds and counts."""
        out: dict[str, Any] = {
            "scenario": self.scenario,
            "policy": self.policy,
            "episodes": self.n_episodes,
            "n_cubes": self.n_cubes,
            "all_delivered": int(self.terminated.sum()),
            "inactivity_end": int(self.truncated.sum()),
            "capped": int(self.capped.sum()),
            "wall_s": self.wall_s,
        }
        for name in (
            "time_cost",
            "robot_collisions",
            "obstacle_collisions",
            "cubes_delivered",
            "decisions",
        ) + (("ret",) if self.ret is not None else ()):
            mean, std = self.mean_std(name)
            out["return" if name == "ret" else name] = {"mean": mean, "std": std}
        return out


def _fmt(result: EvalResult, metric: str, digits: int) -> str:
    if getattr(result, metric) is None:
        return "n/a"
    mean, std = result.mean_std(metric)
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown_table(results: Sequence[EvalResult]) -> str:
    """One row per evaluation: mean ± std over its episodes, plus how the episodes ended."""
    header = (
        "| scenario | policy | episodes | time cost (s) | robot collisions | cubes delivered "
        "| return | decisions | all delivered | inactivity end |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for r in results:
        capped = f" ({int(r.capped.sum())} capped)" if r.capped.any() else ""
        rows.append(
            f"| {r.scenario} | {r.policy} | {r.n_episodes} | {_fmt(r, 'time_cost', 1)} "
            f"| {_fmt(r, 'robot_collisions', 1)} | {_fmt(r, 'cubes_delivered', 1)} / {r.n_cubes} "
            f"| {_fmt(r, 'ret', 1)} "
            f"| {_fmt(r, 'decisions', 0)} | {int(r.terminated.sum())}/{r.n_episodes} "
            f"| {int(r.truncated.sum())}/{r.n_episodes}{capped} |"
        )
    return header + "\n".join(rows)


def run_episode(
    key: jax.Array, params: Any, *, env: Any, policy: Policy, max_macro_steps: int
) -> dict[str, jax.Array]:
    """Run one episode to its end (pure; vmap over ``key``).

    Args:
      key: PRNG key for the reset, the policy and the env's randomness.
      params: the env's ``EnvParams``.
      env, policy: static (closed over by the caller's ``jit``).
      max_macro_steps: static safety cap on ``env.step`` calls.

    Returns:
      dict of scalars: the ``COUNTER_KEYS`` of the final step, ``team_return`` (f32, the
      undiscounted sum of ``info["team_reward"]``), ``terminated``, ``truncated``, ``capped``
      (bool) and ``macro_steps`` (i32).
    """
    k_reset, k_loop = jax.random.split(key)
    obs, state = env.reset(k_reset, params)
    counters = {
        "clock_seconds": jnp.float32(0.0),
        "clock_primitive_steps": jnp.int32(0),
        "robot_collisions": jnp.int32(0),
        "obstacle_collisions": jnp.int32(0),
        "cubes_delivered": jnp.int32(0),
        "decisions": jnp.int32(0),
    }
    counters["team_return"] = jnp.float32(0.0)
    carry = (k_loop, obs, state, jnp.bool_(False), jnp.bool_(False), jnp.int32(0), counters)

    def cond(c):
        _, _, _, term, trunc, t, _ = c
        return ~(term | trunc) & (t < max_macro_steps)

    def body(c):
        key, obs, state, _, _, t, old = c
        key, k_pol, k_step = jax.random.split(key, 3)
        actions = policy(k_pol, obs, state, env)
        obs, state, _, term, trunc, info = env.step(k_step, state, actions, params)
        new = {k: jnp.asarray(info[k]).astype(counters[k].dtype) for k in COUNTER_KEYS}
        new["team_return"] = old["team_return"] + jnp.asarray(info["team_reward"], jnp.float32)
        return (key, obs, state, jnp.asarray(term), jnp.asarray(trunc), t + 1, new)

    _, _, _, term, trunc, t, final = jax.lax.while_loop(cond, body, carry)
    return {
        **final,
        "terminated": term,
        "truncated": trunc,
        "capped": ~(term | trunc),
        "macro_steps": t,
    }


def make_evaluator(
    env: Any, policy: Policy, max_macro_steps: int = DEFAULT_MAX_MACRO_STEPS
) -> Callable[[jax.Array, Any], dict[str, jax.Array]]:
    """``jit(vmap(run_episode))``: keys [E] (+ params) -> dict of [E] arrays."""

    def one(key, params):
        return run_episode(key, params, env=env, policy=policy, max_macro_steps=max_macro_steps)

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def n_cubes_of(env: Any, params: Any) -> int:
    """Number of cubes of the scenario (from the env, else from a reset state)."""
    for attr in ("n_cubes", "num_cubes"):
        if isinstance(getattr(env, attr, None), int):
            return int(getattr(env, attr))
    _, state = jax.eval_shape(env.reset, jax.random.key(0), params)
    for attr in ("cube_cells", "cube_pos", "cube_rc", "cubes"):
        leaf = getattr(state, attr, None)
        if leaf is not None:
            return int(leaf.shape[0])
    raise AttributeError("cannot tell the number of cubes of this env")


def evaluate(
    env: Any,
    policy: Policy,
    key: jax.Array,
    n_episodes: int = 20,
    params: Any = None,
    *,
    scenario: str = "",
    policy_name: str = "",
    max_macro_steps: int = DEFAULT_MAX_MACRO_STEPS,
) -> EvalResult:
    """Evaluate ``policy`` on ``n_episodes`` independent episodes (one ``jit(vmap)`` call).

    Args:
      env: a grid-world environment (``gridworld.make(...)``).
      policy: ``policy(key, obs, state, env) -> i32[N]``.
      key: PRNG key; episode e uses ``split(key, n_episodes)[e]``.
      n_episodes: E.
      params: ``EnvParams`` (default: ``env.default_params``).
    """
    import time

    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    params = env.default_params if params is None else params
    run = make_evaluator(env, policy, max_macro_steps)
    keys = jax.random.split(key, n_episodes)
    start = time.perf_counter()
    out = jax.block_until_ready(run(keys, params))
    wall = time.perf_counter() - start
    out = jax.tree.map(np.asarray, out)
    return EvalResult(
        scenario=scenario or getattr(env, "name", ""),
        policy=policy_name or getattr(policy, "__name__", "policy"),
        n_cubes=n_cubes_of(env, params),
        time_cost=out["clock_seconds"].astype(np.float64),
        robot_collisions=out["robot_collisions"],
        obstacle_collisions=out["obstacle_collisions"],
        cubes_delivered=out["cubes_delivered"],
        decisions=out["decisions"],
        primitive_steps=out["clock_primitive_steps"],
        terminated=out["terminated"],
        truncated=out["truncated"],
        capped=out["capped"],
        wall_s=wall,
        ret=out["team_return"].astype(np.float64),
    )


def record_episode(
    env: Any, policy: Policy, key: jax.Array, params: Any = None, n_macro_steps: int = 1000
) -> dict[str, Any]:
    """Roll one episode for ``n_macro_steps`` env steps and keep every step (for pictures).

    Returns numpy arrays with a leading time axis T = n_macro_steps + 1 (entry 0 is the reset):
    ``state`` (the State pytree after each step, stacked), ``decide`` bool[T, N] (robots that
    must decide after that step), ``info`` (the per-step counters, entry 0 zeros), ``alive``
    bool[T] (the step belongs to the first episode; its ``info`` counts) and ``state_valid``
    bool[T] (``alive`` and not the step that ended the episode, whose ``state`` is already the
    auto-reset one).
    """
    params = env.default_params if params is None else params

    @jax.jit
    def run(key):
        k_reset, k_loop = jax.random.split(key)
        obs, state = env.reset(k_reset, params)

        def step(carry, _):
            key, obs, state, ended = carry
            key, k_pol, k_step = jax.random.split(key, 3)
            actions = policy(k_pol, obs, state, env)
            obs2, state2, _, term, trunc, info = env.step(k_step, state, actions, params)
            counters = {k: jnp.asarray(info[k]) for k in COUNTER_KEYS}
            ends = jnp.asarray(term | trunc)
            rec = (state2, obs2.decide, counters, ~ended, ~ended & ~ends)
            return (key, obs2, state2, ended | ends), rec

        _, (states, decide, counters, alive, valid) = jax.lax.scan(
            step, (k_loop, obs, state, jnp.bool_(False)), None, length=n_macro_steps
        )
        return state, obs.decide, states, decide, counters, alive, valid

    state0, decide0, states, decide, counters, alive, valid = jax.tree.map(np.asarray, run(key))
    states = jax.tree.map(lambda a, b: np.concatenate([a[None], b]), state0, states)
    return {
        "state": states,
        "decide": np.concatenate([decide0[None], decide]),
        "info": {k: np.concatenate([np.zeros_like(v[:1]), v]) for k, v in counters.items()},
        "alive": np.concatenate([[True], alive]),
        "state_valid": np.concatenate([[True], valid]),
    }


def format_mean_std(values: np.ndarray, digits: int = 1) -> str:
    """'mean ± std' of a 1-D array (nan-safe for empty input)."""
    if values.size == 0:
        return "n/a"
    mean, std = float(np.mean(values)), float(np.std(values))
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"
