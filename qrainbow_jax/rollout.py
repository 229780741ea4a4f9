"""One vmapped macro-step of acting in ``n_envs`` environments and its Mac-JERT records.

Environment contract (docs/architecture.md §1; the grid world and the SMAX adapter both meet it):
``env.reset(key, params) -> (obs, state)``; ``env.step(key, state, actions, params) -> (obs,
state, reward f32[N], terminated bool[], truncated bool[], info)`` with auto-reset; ``obs`` has
``local [N, ...]``, ``state [...]``, ``action_mask bool[N, A]``, ``decide bool[N]``;
``info`` has ``team_reward``, ``team_reward_discounted``, ``duration`` and
``final_observation`` (the pre-reset observation). Optional ``info`` counters read for episode
statistics: ``clock_seconds``, ``cubes_delivered``, ``robot_collisions``, ``won`` (0 if absent).

Public API (E = n_envs, N agents)
---------------------------------
``Storage(dtype, scale)``: how observation maps are kept in replay (``encode``/``decode``).
    ``uint8``: round(x · scale) clipped to [0, 255] (default scale 128: the grid world's
    channels are k/8 codes, {0, 0.5, 1} robot values, 0.25·metres distances and [0, 1]
    intention ramps, all in [0, 1.99], the discrete ones exact); ``bfloat16``; ``float32``.
``HeldObs``: per-agent macro-observation at its last decision point, f32[E, N, ...].
``make_records(...) -> MacTransition [E]`` from one step's inputs and outputs.
``EpisodeStats`` (flax.struct): per-env episode results of one iteration, every field [E].
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from qrainbow_jax.types import MacTransition

STORAGE_DTYPES = ("uint8", "bfloat16", "float32")


@dataclasses.dataclass(frozen=True)
class Storage:
    """Observation-map storage format in replay (see module docstring)."""

    dtype: str = "uint8"
    scale: float = 128.0

    def __post_init__(self) -> None:
        if self.dtype not in STORAGE_DTYPES:
            raise ValueError(f"storage dtype {self.dtype!r} is not one of {list(STORAGE_DTYPES)}")
        if not self.scale > 0:
            raise ValueError(f"storage scale {self.scale!r} must be > 0")

    def encode(self, x: jax.Array) -> jax.Array:
        """f32 map -> stored dtype."""
        if self.dtype == "uint8":
            return jnp.clip(jnp.round(x * self.scale), 0, 255).astype(jnp.uint8)
        return x.astype(jnp.bfloat16 if self.dtype == "bfloat16" else jnp.float32)

    def decode(self, x: jax.Array) -> jax.Array:
        """stored dtype -> f32 map."""
        if self.dtype == "uint8":
            return x.astype(jnp.float32) * jnp.float32(1.0 / self.scale)
        return x.astype(jnp.float32)


def encode_record(rec: MacTransition, storage: Storage) -> MacTransition:
    """Quantise the four map fields of a record (any leading axes)."""
    return rec.replace(
        obs=storage.encode(rec.obs),
        next_obs=storage.encode(rec.next_obs),
        state=storage.encode(rec.state),
        next_state=storage.encode(rec.next_state),
    )


def decode_record(rec: MacTransition, storage: Storage) -> MacTransition:
    """Back to float32 maps for the learner."""
    return rec.replace(
        obs=storage.decode(rec.obs),
        next_obs=storage.decode(rec.next_obs),
        state=storage.decode(rec.state),
        next_state=storage.decode(rec.next_state),
    )


def update_held(held: jax.Array, local: jax.Array, decide: jax.Array) -> jax.Array:
    """Replace the held macro-observation of the agents that decide now.

    held, local: f32[..., N, *obs]; decide: bool[..., N].
    """
    d = decide.reshape(decide.shape + (1,) * (local.ndim - decide.ndim))
    return jnp.where(d, local, held)


def make_records(
    held: jax.Array,
    obs: Any,
    actions: jax.Array,
    reward: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    info: dict[str, jax.Array],
    *,
    discount_mode: str,
    bootstrap_on_truncation: bool,
    agent_rewards: bool,
    busy_obs: str = "held",
) -> MacTransition:
    """Mac-JERTs of one vmapped macro-step (every field has a leading E axis).

    Args:
      held: f32[E, N, ...] held observations at t_j (already updated with ``obs.decide``).
      obs: observation at t_j (``state`` [E, ...], ``decide`` [E, N]).
      actions: i32[E, N] the macro-actions run during the transition.
      reward, terminated, truncated, info: ``env.step`` outputs (vmapped).
      discount_mode: "duration" (rc = team_reward_discounted) or "per_decision" (team_reward).
      bootstrap_on_truncation: if False every episode end is terminal.
      agent_rewards: also fill ``rc_agents`` with the per-agent rewards (IQL, own rewards).
      busy_obs: "held" (``obs`` = held, ``act`` as run, ``next_obs`` held for undone agents)
        or "current" (``obs`` = ``obs.local`` at t_j and ``next_obs`` = the local maps at
        t_{j+1} for every agent; busy agents' ``act`` and every ``next_act`` are the env's
        ``kept_action``, the running macro-action in that moment's frame).

    Returns:
      MacTransition [E]: ``done_next`` = next decide (all True at an episode end, from the
      pre-reset ``final_observation``).
    """
    fin = info["final_observation"]
    done_next = fin.decide
    rc = info["team_reward_discounted"] if discount_mode == "duration" else info["team_reward"]
    terminal = terminated | (truncated & (not bootstrap_on_truncation))
    if busy_obs == "current":
        obs_now = obs.local.astype(jnp.float32)
        act = jnp.where(obs.decide, actions, obs.kept_action)
        next_obs, next_act = fin.local.astype(jnp.float32), fin.kept_action.astype(jnp.int32)
    else:
        obs_now, act = held, actions
        next_obs, next_act = update_held(held, fin.local, done_next), None
    return MacTransition(
        obs=obs_now,
        state=obs.state,
        act=act.astype(jnp.int32),
        decide=obs.decide,
        rc=rc.astype(jnp.float32),
        dur=info["duration"].astype(jnp.int32),
        terminal=terminal,
        done_next=done_next,
        avail_next=fin.action_mask,
        next_obs=next_obs,
        next_state=fin.state,
        next_act=next_act,
        rc_agents=reward.astype(jnp.float32) if agent_rewards else None,
    )


@struct.dataclass
class EpisodeStats:
    """Episodes that ended in one iteration, per environment (every field [E]).

    Read only where ``done``; ``time_cost`` is ``info["clock_seconds"]`` (the paper's time cost),
    ``ret`` the undiscounted team return, ``won`` the task's win flag (0 if it has none).
    """

    done: jax.Array  # bool[E]
    time_cost: jax.Array  # f32[E]
    cubes: jax.Array  # f32[E]
    collisions: jax.Array  # f32[E]
    ret: jax.Array  # f32[E]
    decisions: jax.Array  # f32[E] robot decisions of the episode
    won: jax.Array  # f32[E]


def info_value(info: dict[str, jax.Array], name: str, like: jax.Array) -> jax.Array:
    """``info[name]`` as f32 of ``like``'s shape, zeros when the environment has no such key."""
    if name not in info:
        return jnp.zeros(like.shape, jnp.float32)
    return info[name].astype(jnp.float32)


def episode_stats(
    done: jax.Array, ep_return: jax.Array, info: dict[str, jax.Array]
) -> EpisodeStats:
    """Episode statistics from the step that ended it (counters still belong to it)."""
    return EpisodeStats(
        done=done,
        time_cost=info_value(info, "clock_seconds", done),
        cubes=info_value(info, "cubes_delivered", done),
        collisions=info_value(info, "robot_collisions", done),
        ret=ep_return,
        decisions=info_value(info, "decisions", done),
        won=info_value(info, "won", done),
    )
