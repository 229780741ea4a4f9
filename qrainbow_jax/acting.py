"""Decentralised acting (docs/algorithm.md §7.5; noisy nets §8.3; test 24 of §10).

Each agent acts from its own local observation only: the global state never enters. Only agents
with ``decide`` draw a new macro-action; the others keep ``current_actions``. Exploration is
ε-greedy over the agent's AVAILABLE actions, or noisy-greedy (ε forced to 0) with an independent
noise draw per agent.

Public API
----------
``select_from_q(q[N, A], action_mask[N, A], decide[N], current_actions[N], epsilon, key) -> i32[N]``
``select_actions(team_networks, agent_params, obs_local[N, ...], action_mask[N, A], decide[N],
                 current_actions[N], epsilon, key, noisy=False) -> i32[N]``
``greedy_actions(team_networks, agent_params, obs_local, action_mask) -> i32[N]`` (evaluation:
    μ only, no exploration)
``linear_epsilon(step, start, end, duration) -> f32[]`` the linear ε schedule.

Vmap over environments in the caller (one key per environment).
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp

from qrainbow_jax.learner import team_forward
from qrainbow_jax.targets import masked_argmax


def linear_epsilon(
    step: jax.Array, start: float, end: float, duration: float | jax.Array
) -> jax.Array:
    """ε goes linearly from ``start`` to ``end`` over ``duration`` steps, then stays there."""
    frac = jnp.clip(jnp.asarray(step, jnp.float32) / jnp.maximum(duration, 1.0), 0.0, 1.0)
    return start + frac * (end - start)


def select_from_q(
    q: jax.Array,
    action_mask: jax.Array,
    decide: jax.Array,
    current_actions: jax.Array,
    epsilon: jax.Array | float,
    key: jax.Array,
) -> jax.Array:
    """ε-greedy over available actions for deciding agents; others keep their action.

    Args:
      q: f32[N, A] (expected values; average quantiles first).
      action_mask: bool[N, A] available actions.
      decide: bool[N] agents that must choose now.
      current_actions: i32[N] running macro-actions.
      epsilon: exploration probability.
      key: PRNG key (split per agent inside).

    Returns:
      i32[N] actions.
    """
    chex.assert_rank([q, action_mask, decide, current_actions], [2, 2, 1, 1])
    n = q.shape[0]
    greedy = masked_argmax(q, action_mask)
    k_coin, k_rand = jax.random.split(key)
    coin = jax.random.uniform(k_coin, (n,)) < epsilon
    logits = jnp.where(action_mask, 0.0, -jnp.inf)
    rand = jax.vmap(jax.random.categorical)(jax.random.split(k_rand, n), logits)
    new = jnp.where(coin, rand.astype(jnp.int32), greedy)
    return jnp.where(decide, new, current_actions.astype(jnp.int32))


def _q_means(q: jax.Array) -> jax.Array:
    return jnp.mean(q, axis=-1) if q.ndim == 3 else q


def agent_q_local(
    team_networks: Any,
    agent_params: Any,
    obs_local: jax.Array,
    noise_key: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array | None]:
    """(q f32[N, A] means, team action mask or None) from local observations only.

    Per-agent noise when ``noise_key`` is given: TeamNetworks splits the key per agent itself;
    a plain flax module is applied once per agent key and agent i's row is kept.
    """
    if noise_key is None or hasattr(team_networks, "agent_types"):
        q, _, mask = team_forward(team_networks, agent_params, obs_local, noise_key)
        return _q_means(q), mask
    n = obs_local.shape[0]

    def row(k, i):
        q, _, _ = team_forward(team_networks, agent_params, obs_local, k)
        return _q_means(q)[i]

    return jax.vmap(row)(jax.random.split(noise_key, n), jnp.arange(n)), None


def _and(mask: jax.Array, team_mask: jax.Array | None) -> jax.Array:
    return mask if team_mask is None else jnp.logical_and(mask, team_mask)


def select_actions(
    team_networks: Any,
    agent_params: Any,
    obs_local: jax.Array,
    action_mask: jax.Array,
    decide: jax.Array,
    current_actions: jax.Array,
    epsilon: jax.Array | float,
    key: jax.Array,
    noisy: bool = False,
) -> jax.Array:
    """Decentralised behaviour policy (see module docstring). ``noisy`` forces ε = 0."""
    k_noise, k_eps = jax.random.split(key)
    q, team_mask = agent_q_local(team_networks, agent_params, obs_local, k_noise if noisy else None)
    eps = 0.0 if noisy else epsilon
    return select_from_q(q, _and(action_mask, team_mask), decide, current_actions, eps, k_eps)


def greedy_actions(
    team_networks: Any, agent_params: Any, obs_local: jax.Array, action_mask: jax.Array
) -> jax.Array:
    """Evaluation policy: deterministic (μ-only) masked argmax of every agent's local Q."""
    q, team_mask = agent_q_local(team_networks, agent_params, obs_local)
    return masked_argmax(q, _and(action_mask, team_mask))
