"""Recurrent (or feed-forward) agent Q-values over episodes, for acting and for the loss.

``agent_step(trainer, agent_params, hidden, obs, last_action, reset)``: one decision step of
every agent (the collector's). ``unroll_q(trainer, agent_params, batch)``: Q over whole
episodes (or packed rows of them), time-major, the same function as stepping ``GRUAgent``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp

from qrainbow_jax.gru import gru_recurrence
from qrainbow_jax.heads import VectorQHead
from qrainbow_jax.networks import agent_inputs

if TYPE_CHECKING:
    from qrainbow_jax.sequence import Trainer


def _inputs(trainer: Trainer, obs: jax.Array, last_action: jax.Array) -> jax.Array:
    """obs f32[..., N, O], last_action i32[..., N] (−1 = none) -> f32[..., N, I]."""
    env, net = trainer.env, trainer.cfg.network
    n = env.n_agents
    ids = jnp.broadcast_to(jnp.arange(n), obs.shape[:-1])
    x = agent_inputs(obs, ids, n) if net.obs_agent_id else obs
    if net.obs_last_action:
        x = jnp.concatenate([x, jax.nn.one_hot(last_action, env.n_actions, dtype=x.dtype)], -1)
    return x


def agent_step(trainer: Trainer, agent_params, hidden, obs, last_action, reset):
    """One decision step. hidden f32[..., N, H], reset bool[...] -> (hidden', q f32[..., N, A])."""
    x = _inputs(trainer, obs, last_action)
    if not trainer.recurrent:
        q, _ = trainer.agent.apply(agent_params, x)
        return hidden, q
    r = jnp.broadcast_to(reset[..., None], x.shape[:-1])
    hidden, (q, _) = trainer.agent.apply(agent_params, hidden, x, r)
    return hidden, q


def unroll_q(trainer: Trainer, agent_params, batch: Any) -> jax.Array:
    """Q over whole episodes, time-major. batch [B, ...] -> q f32[T+1, B, N, A].

    The GRU starts from zeros and resets on ``batch.reset[:, t]`` before consuming obs t.
    Only the recurrence runs inside ``lax.scan`` (``gru_recurrence``); the input layer, the
    GRU's input-side gates and the head act on all T+1 steps at once as 2-D matmuls over
    rows (see ``_rows``). The input layer runs on the batch-major observations with fc1's
    kernel split by input part (``_fc1``), so neither the wide observations are transposed
    nor the agent-id / last-action one-hots concatenated to them: the same function as
    stepping ``GRUAgent`` (tested) at a fraction of the cost on XLA:CPU.
    """
    acts = batch.actions  # [B, T, N]
    last = jnp.concatenate([jnp.full_like(acts[:, :1], -1), acts], axis=1)  # [B, T+1, N]
    if not trainer.recurrent:
        x = _inputs(trainer, batch.obs, last)  # [B, T+1, N, I]
        return jnp.swapaxes(_rows(lambda r: trainer.agent.apply(agent_params, r)[0], x), 0, 1)
    p = agent_params["params"]
    g = p["gru"]
    e = jnp.swapaxes(_fc1(trainer, p["fc1"], batch.obs, last), 0, 1)  # [T+1, B, N, H]
    lead = e.shape[:-1]
    w_i = jnp.concatenate([g[k]["kernel"] for k in ("ir", "iz", "in")], axis=-1)
    b_i = jnp.concatenate([g[k]["bias"] for k in ("ir", "iz", "in")], axis=-1)
    xi = (e.reshape(-1, e.shape[-1]) @ w_i).reshape(lead[0], -1, w_i.shape[-1])  # bias: in-loop
    w_h = jnp.concatenate([g[k]["kernel"] for k in ("hr", "hz", "hn")], axis=-1)
    resets = jnp.repeat(jnp.swapaxes(batch.reset, 0, 1), lead[2], axis=1)  # [T+1, B·N]
    hs = gru_recurrence(w_h, b_i, g["hn"]["bias"], xi, resets)  # [T+1, B·N, H], rows (b, n)
    agent = trainer.agent
    head = VectorQHead(agent.n_actions, agent.dueling, agent.noisy, agent.sigma0, agent.n_quantiles)
    q = head.apply({"params": p["head"]}, hs.reshape(-1, hs.shape[-1]))
    return q.reshape(*lead, *q.shape[1:])


def _fc1(trainer: Trainer, p, obs: jax.Array, last: jax.Array) -> jax.Array:
    """ReLU(fc1([obs, one_hot(id), one_hot(last)])) without building the concatenation.

    obs f32[..., N, O], last i32[..., N] -> f32[..., N, H]. The kernel's rows split by input
    part: obs rows as one 2-D matmul, the id rows added per agent (one_hot(i) · W = W[i]) and
    the last-action rows as a one-hot matmul (all zeros for "none"): the same value as
    ``agent_inputs`` then Dense, up to float rounding.
    """
    env, net = trainer.env, trainer.cfg.network
    n, o = env.n_agents, env.obs_dim
    k = p["kernel"]
    y = _rows(lambda r: r @ k[:o], obs)
    if net.obs_agent_id:
        y = y + k[o : o + n]
    if net.obs_last_action:
        w_a = k[o + n * net.obs_agent_id :]
        y = y + _rows(lambda r: r @ w_a, jax.nn.one_hot(last, env.n_actions, dtype=obs.dtype))
    return jax.nn.relu(y + p["bias"])


def _rows(f, x: jax.Array) -> jax.Array:
    """``f`` on x f32[..., I] flattened to 2-D rows, reshaped back: f32[..., *out].

    XLA:CPU computes a Dense kernel's gradient over a 4-D input (a dot contracting three axes)
    about 6x slower than over the same rows as one 2-D matrix (measured: 79 vs 13 ms for
    fc1 on a 3s5z batch).
    """
    y = f(x.reshape(-1, x.shape[-1]))
    return y.reshape(*x.shape[:-1], *y.shape[1:])
