"""Evaluation of the decentralised policies over whole episodes (paper §IV-B: 20 episodes).

``evaluate_policy(key, agent_params, env, env_params, team_networks, n_episodes, epsilon,
max_steps) -> EvalMetrics`` runs ``n_episodes`` environments side by side from ``env.reset``
until each one's first episode end (``terminated | truncated``), in one ``lax.while_loop``
(cap: ``max_steps`` macro-steps; an episode still running then is flagged ``capped`` and its
numbers are lower bounds). Each agent acts ε-greedily from its own local observation
(ε = 0.01 as the reference evaluates; 0 for noisy nets, whose μ-only forward is used).
Pure and jittable; vmap it over runs.

``summarise(metrics) -> dict`` (host side): mean and population std of every per-episode field.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from qrainbow_jax import acting
from qrainbow_jax.rollout import info_value


@struct.dataclass
class EvalMetrics:
    """Per-episode results, every field [n_episodes] (a leading run axis under vmap).

    ``time_cost`` seconds of simulated time (``info["clock_seconds"]``), ``robot_collisions``,
    ``cubes_delivered``, ``ret`` undiscounted team return, ``decisions`` robot decisions, ``won``
    the task's win flag (0 where the task has none), ``terminated`` (e.g. every cube delivered),
    ``capped`` (still running at ``max_steps``).
    """

    time_cost: jax.Array
    robot_collisions: jax.Array
    cubes_delivered: jax.Array
    ret: jax.Array
    decisions: jax.Array
    won: jax.Array
    terminated: jax.Array
    capped: jax.Array

    def as_dict(self) -> dict[str, jax.Array]:
        """Field dict with ``ret`` named ``return`` (for logs)."""
        d = {name: getattr(self, name) for name in FIELDS}
        d["return"] = d.pop("ret")
        return d


FIELDS = (
    "time_cost",
    "robot_collisions",
    "cubes_delivered",
    "ret",
    "decisions",
    "won",
    "terminated",
    "capped",
)


def _policy_step(env, env_params, team_networks, agent_params, epsilon, key, obs, state, actions):
    """One vmapped macro-step of the evaluation policy over the episodes' environments."""
    k_act, k_step = jax.random.split(key)
    e = obs.decide.shape[0]

    def act(k, o, a):
        return acting.select_actions(
            team_networks, agent_params, o.local, o.action_mask, o.decide, a, epsilon, k
        )

    new_actions = jax.vmap(act)(jax.random.split(k_act, e), obs, actions)
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    out = step(jax.random.split(k_step, e), state, new_actions, env_params)
    return new_actions, out


def evaluate_policy(
    key: jax.Array,
    agent_params: Any,
    env: Any,
    env_params: Any,
    team_networks: Any,
    n_episodes: int,
    epsilon: float | jax.Array,
    max_steps: int,
) -> EvalMetrics:
    """Run ``n_episodes`` episodes to their end (see module docstring)."""
    k_reset, k_loop = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(k_reset, n_episodes), env_params
    )
    zeros = jnp.zeros((n_episodes,), jnp.float32)
    n_agents = obs.decide.shape[1]
    ended = jnp.zeros((n_episodes,), bool)
    res = EvalMetrics(*([zeros] * 6), ended, ended)
    carry = (
        jnp.int32(0),
        k_loop,
        obs,
        state,
        jnp.zeros((n_episodes, n_agents), jnp.int32),
        ended,
        zeros,
        res,
    )

    def cond(c):
        t, _, _, _, _, ended, _, _ = c
        return (t < max_steps) & ~jnp.all(ended)

    def body(c):
        t, key, obs, state, actions, ended, ret, res = c
        key, k = jax.random.split(key)
        actions, out = _policy_step(
            env, env_params, team_networks, agent_params, epsilon, k, obs, state, actions
        )
        obs, state, _, term, trunc, info = out
        live = ~ended  # episodes still in their first run: their counters move, others freeze
        ret = ret + jnp.where(live, info["team_reward"].astype(jnp.float32), 0.0)
        take = lambda old, name: jnp.where(live, info_value(info, name, zeros), old)  # noqa: E731
        res = EvalMetrics(
            time_cost=take(res.time_cost, "clock_seconds"),
            robot_collisions=take(res.robot_collisions, "robot_collisions"),
            cubes_delivered=take(res.cubes_delivered, "cubes_delivered"),
            ret=ret,
            decisions=take(res.decisions, "decisions"),
            won=take(res.won, "won"),
            terminated=jnp.where(live, term, res.terminated),
            capped=res.capped,
        )
        return t + 1, key, obs, state, actions, ended | term | trunc, ret, res

    _, _, _, _, _, ended, _, res = jax.lax.while_loop(cond, body, carry)
    return res.replace(capped=~ended)  # capped: counters of the last step (lower bounds)


def summarise(metrics: EvalMetrics) -> dict[str, dict[str, float]]:
    """{field: {"mean", "std"}} over the last axis (episodes); leading axes are kept as lists."""
    out = {}
    for name in FIELDS:
        v = np.asarray(getattr(metrics, name), np.float64)
        out[name] = {"mean": v.mean(axis=-1).tolist(), "std": v.std(axis=-1).tolist()}
    return out
