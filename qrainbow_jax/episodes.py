"""Episode items of the SMAX learner and their ε-greedy collection.

Layout of one ``Episode`` item (T = episode_limit transitions, N agents, A actions)
----------------------------------------------------------------------------------------
obs f32[T+1, N, O], state f32[T+1, S], features f32[T+1, N, U], avail bool[T+1, N, A]
    (index T is the observation after the last possible step), actions i32[T, N],
reward f32[T], terminated bool[T] (post-step TRUE termination of transition t: no bootstrap),
filled bool[T] (transition t is real), reset bool[T+1] (pre-step flag: the RNN hidden state is
zeroed before observation t is consumed), won bool[].

Done alignment (guards JaxMARL issue #119): ``reset`` and ``terminated`` are two flags. The
unroll resets on ``reset[t]``; the target of transition t bootstraps from step t+1 unless
``terminated[t]``. A time-limit end is not terminal (SMAX truncation bootstraps).

``collect(trainer, params, key, epsilon, n_episodes, seed_axis) -> Episode`` plays
``n_episodes`` episodes in parallel from ``reset`` (ε 0: greedy tests);
``example_episode(env)`` is the zero item the buffer is initialised with.
"""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from qrainbow_jax import acting
from qrainbow_jax.unroll import agent_step

if TYPE_CHECKING:
    from qrainbow_jax.sequence import Trainer


@struct.dataclass
class Episode:
    """One padded episode (see the module docstring for shapes)."""

    obs: jax.Array
    state: jax.Array
    features: jax.Array
    avail: jax.Array
    actions: jax.Array
    reward: jax.Array
    terminated: jax.Array
    filled: jax.Array
    reset: jax.Array
    won: jax.Array


def example_episode(env: Any) -> Episode:
    """The all-zero item of ``env`` (shapes of the layout above)."""
    t, n = env.episode_limit, env.n_agents
    f32, b = jnp.float32, jnp.bool_
    return Episode(
        obs=jnp.zeros((t + 1, n, env.obs_dim), f32),
        state=jnp.zeros((t + 1, env.state_dim), f32),
        features=jnp.zeros((t + 1, n, env.unit_dim), f32),
        avail=jnp.zeros((t + 1, n, env.n_actions), b),
        actions=jnp.zeros((t, n), jnp.int32),
        reward=jnp.zeros((t,), f32),
        terminated=jnp.zeros((t,), b),
        filled=jnp.zeros((t,), b),
        reset=jnp.zeros((t + 1,), b),
        won=jnp.zeros((), b),
    )


def _episode_step(trainer: Trainer, params, epsilon, carry, inp):
    """One env step of one episode inside ``lax.scan`` (records the pre-step data)."""
    env_state, ob, hidden, last, done_before = carry
    t, key = inp
    k_act, k_env = jax.random.split(key)
    hidden, q = agent_step(trainer, params["agents"], hidden, ob.obs, last, t == 0)
    n = trainer.env.n_agents
    decide = jnp.ones((n,), jnp.bool_)
    mask = ob.action_mask
    a = acting.select_from_q(q, mask, decide, jnp.zeros((n,), jnp.int32), epsilon, k_act)
    ob2, env_state, _, terminated, truncated, info = trainer.env.step_env(k_env, env_state, a)
    filled = ~done_before
    reward = jnp.where(filled, info["team_reward"], 0.0)
    rec = (ob, a, reward, terminated & filled, filled, t == 0, info["won"] & filled)
    return (env_state, ob2, hidden, a, done_before | terminated | truncated), rec


def _chunk_len(limit: int, chunk: int) -> int:
    """The largest divisor of ``limit`` that is <= ``chunk`` (the collection scan length)."""
    return max(d for d in range(1, min(limit, chunk) + 1) if limit % d == 0)


def _bcast(mask: jax.Array, x: jax.Array) -> jax.Array:
    """``mask`` with trailing singleton axes to broadcast against ``x``."""
    return mask.reshape(*mask.shape, *(1,) * (x.ndim - mask.ndim))


def collect(
    trainer: Trainer,
    params,
    key: jax.Array,
    epsilon,
    n_episodes: int,
    seed_axis: str | None = None,
) -> Episode:
    """``n_episodes`` ε-greedy episodes from ``reset`` in parallel, padded to T = episode_limit.

    Time runs in chunks of ``settings.collect_chunk`` steps (a ``lax.scan`` over the vmapped
    episodes) inside a ``while_loop`` that stops after the chunk in which the last episode
    ended, so padding costs at most one chunk instead of T − length steps. ``seed_axis``
    names the caller's vmap axis over seeds: the stop test then waits for every seed
    (``lax.pmax``), which keeps the loop predicate unbatched (a batched predicate would make
    XLA select every carried record at every chunk). Padded transitions are zeros with
    ``filled`` False; the per-step keys are those of one fixed-length scan, so the real steps
    do not depend on the chunking.
    """
    env = trainer.env
    n, t_max = env.n_agents, env.episode_limit
    length = _chunk_len(t_max, trainer.settings.collect_chunk)
    n_chunks = t_max // length
    keys = jax.random.split(key, n_episodes)
    k_reset, k_steps = jax.vmap(jax.random.split, out_axes=1)(keys)
    ob, env_state = jax.vmap(env.reset)(k_reset)
    step_keys = jax.vmap(lambda k: jax.random.split(k, t_max))(k_steps)  # [E, T]
    step_keys = jnp.swapaxes(step_keys, 0, 1).reshape(n_chunks, length, n_episodes)
    hidden = jnp.zeros((n_episodes, n, trainer.cfg.network.hidden_dim), jnp.float32)
    last = jnp.full((n_episodes, n), -1, jnp.int32)
    carry = (env_state, ob, hidden, last, jnp.zeros((n_episodes,), jnp.bool_))
    one = jax.vmap(partial(_episode_step, trainer, params, epsilon), in_axes=(0, (None, 0)))

    def chunk(c, i):
        return jax.lax.scan(one, c, (i * length + jnp.arange(length), step_keys[i]))

    rec_shape = jax.eval_shape(chunk, carry, 0)[1]
    recs = jax.tree.map(lambda x: jnp.zeros((t_max, *x.shape[1:]), x.dtype), rec_shape)

    def cond(s):
        i, c, _ = s
        running = ~jnp.all(c[4])
        if seed_axis is not None:
            running = jax.lax.pmax(running.astype(jnp.int32), seed_axis) > 0
        return (i < n_chunks) & running

    def body(s):
        i, c, r = s
        c, new = chunk(c, i)
        real = new[4]  # filled f32[L, E]: zero the padding (the same under any seed layout)
        new = jax.tree.map(lambda x: jnp.where(_bcast(real, x), x, jnp.zeros_like(x)), new)
        put = lambda big, x: jax.lax.dynamic_update_slice_in_dim(big, x, i * length, 0)  # noqa: E731
        return i + 1, c, jax.tree.map(put, r, new)

    i_end, (_, last_ob, _, _, _), rec = jax.lax.while_loop(cond, body, (0, carry, recs))
    obs_seq, acts, rew, term, filled, reset, won = jax.tree.map(
        lambda x: jnp.swapaxes(x, 0, 1), rec
    )
    # the observation after step T-1 is real only where the episode ran that far
    ran = (i_end == n_chunks) & filled[:, -1]
    last_ob = jax.tree.map(lambda x: jnp.where(_bcast(ran, x), x, jnp.zeros_like(x)), last_ob)
    cat = lambda seq, end: jnp.concatenate([seq, end[:, None]], axis=1)  # noqa: E731
    return Episode(
        obs=cat(obs_seq.obs, last_ob.obs),
        state=cat(obs_seq.state, last_ob.state),
        features=cat(obs_seq.features, last_ob.features),
        avail=cat(obs_seq.action_mask, last_ob.action_mask),
        actions=acts,
        reward=rew,
        terminated=term,
        filled=filled,
        reset=cat(reset, jnp.zeros((n_episodes,), jnp.bool_)),
        won=jnp.any(won, axis=1),
    )
