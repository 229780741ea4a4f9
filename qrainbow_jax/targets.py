"""Bootstrap actions, discounts and returns for Mac-JERT targets (docs/algorithm.md §4.1, §5, §7.3).

Pure per-example functions on plain arrays (rlax style): each asserts its ranks at entry and the
caller vmaps over the batch. Nothing here knows about networks or mixers.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

NEG_INF = -1e10  # value given to unavailable actions before every argmax (docs/algorithm.md §4.1)


def masked_argmax(q: jax.Array, avail: jax.Array) -> jax.Array:
    """Per-agent argmax over available actions. q f32[..., N, A], avail bool[..., N, A] ->
    i32[..., N] (any leading axes: time, batch).

    An agent with no available action falls back to the plain argmax (never happens in a valid
    record; keeps the result in range).
    """
    chex.assert_equal_shape([q, avail])
    any_avail = jnp.any(avail, axis=-1, keepdims=True)
    use = jnp.logical_or(avail, jnp.logical_not(any_avail))
    return jnp.argmax(jnp.where(use, q, NEG_INF), axis=-1).astype(jnp.int32)


def bootstrap_actions(
    q_next_online: jax.Array,
    q_next_target: jax.Array,
    avail_next: jax.Array,
    done_next: jax.Array,
    act: jax.Array,
    double_q: bool,
) -> jax.Array:
    """Joint action m'* at t_{j+1} for the target (docs/algorithm.md §7.3).

    Agents with ``done_next`` re-plan: masked argmax of the online Q (``double_q``) or of the
    target Q. Undone agents keep executing ``act`` — no availability mask is applied to them.

    Args:
      q_next_online: f32[N, A] online Q_i(τ_{j+1}, ·) (expected values).
      q_next_target: f32[N, A] target Q_i(τ_{j+1}, ·; θ⁻).
      avail_next: bool[N, A] availability at t_{j+1}.
      done_next: bool[N] agent's macro-action ended at t_{j+1}.
      act: i32[N] macro-action executed during transition j.
      double_q: static switch.

    Returns:
      i32[N] the bootstrap joint action.
    """
    chex.assert_rank([q_next_online, q_next_target, avail_next, done_next, act], [2, 2, 2, 1, 1])
    selector = q_next_online if double_q else q_next_target
    free = masked_argmax(selector, avail_next)
    return jnp.where(done_next, free, act.astype(jnp.int32))


def no_bootstrap(
    terminated: jax.Array, truncated: jax.Array, bootstrap_on_truncation: bool
) -> jax.Array:
    """The record's ``terminal`` flag: termination always; a time-limit end iff not bootstrapping.

    Every episode end is a joint boundary (``done_next`` all True); only this flag decides
    whether the target bootstraps from the stored final state (docs/algorithm.md §4.4).
    """
    truncated_stop = jnp.logical_and(truncated, not bootstrap_on_truncation)
    return jnp.logical_or(terminated, truncated_stop)


def transition_discount(gamma: jax.Array | float, dur: jax.Array, discount_mode: str) -> jax.Array:
    """γ^dur ("duration", paper eq. 3 with t_c) or γ ("per_decision"). dur: i32[] -> f32[]."""
    chex.assert_rank(dur, 0)
    gamma = jnp.asarray(gamma, jnp.float32)
    if discount_mode == "duration":
        return gamma ** dur.astype(jnp.float32)
    if discount_mode == "per_decision":
        return gamma
    raise ValueError(f"discount_mode={discount_mode!r} is not one of ['duration', 'per_decision']")


def macro_reward(rewards: jax.Array, gamma: jax.Array | float, discount_mode: str) -> jax.Array:
    """r^c = Σ_k γ^k r_k over the primitive rewards of one transition (plain sum per_decision).

    Reference helper for wrappers and tests. rewards: f32[dur] -> f32[].
    """
    chex.assert_rank(rewards, 1)
    if discount_mode == "per_decision":
        return jnp.sum(rewards)
    k = jnp.arange(rewards.shape[0], dtype=jnp.float32)
    return jnp.sum(jnp.asarray(gamma, jnp.float32) ** k * rewards)


def one_step_return(
    rc: jax.Array,
    dur: jax.Array,
    terminal: jax.Array,
    gamma: jax.Array | float,
    discount_mode: str,
) -> tuple[jax.Array, jax.Array]:
    """(G, bootstrap factor) for a 1-step Mac-JERT target: y = G + factor · Q⁻_tot(next).

    factor = (1 − terminal) · γ^dur (or γ in per_decision mode).
    """
    chex.assert_rank([rc, dur, terminal], 0)
    disc = transition_discount(gamma, dur, discount_mode)
    return rc.astype(jnp.float32), disc * (1.0 - terminal.astype(jnp.float32))


def nstep_return(
    rc: jax.Array,
    dur: jax.Array,
    terminal: jax.Array,
    valid: jax.Array,
    gamma: jax.Array | float,
    discount_mode: str,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """n-step return over n consecutive joint macro-transitions (docs/algorithm.md §5.1).

    G = Σ_{k<n'} Γ_k rc_k with Γ_0 = 1, Γ_{k+1} = Γ_k · γ^{dur_k}; n' = min(n, records up to and
    including the first terminal, leading valid records). ``valid[k]`` must be 0 for padding and
    for records past an episode end (another episode). Record 0 must be valid.

    Args:
      rc, dur, terminal, valid: [n] per-record fields of the window, in time order.
      gamma: discount per primitive step (duration mode) or per decision.
      discount_mode: "duration" | "per_decision".

    Returns:
      (G f32[], bootstrap factor f32[] = Γ_{n'} · (1 − terminal_{n'−1}), last index i32[] = n'−1:
      the record whose next_* fields and done_next/act/avail_next give the bootstrap).
    """
    chex.assert_rank([rc, dur, terminal, valid], 1)
    chex.assert_equal_shape([rc, dur, terminal, valid])
    n = rc.shape[0]
    term = terminal.astype(jnp.bool_)
    ok = valid.astype(jnp.bool_)
    # record k is used iff every earlier record is valid and non-terminal, and k itself is valid
    before_ok = jnp.concatenate([jnp.ones((1,), jnp.bool_), (ok & ~term)[:-1]])
    used = jnp.cumprod(before_ok.astype(jnp.int32)).astype(jnp.bool_) & ok
    disc = jax.vmap(lambda d: transition_discount(gamma, d, discount_mode))(dur)
    disc = jnp.where(used, disc, 1.0)
    gammas = jnp.concatenate([jnp.ones((1,), jnp.float32), jnp.cumprod(disc)[:-1]])
    g = jnp.sum(jnp.where(used, gammas * rc.astype(jnp.float32), 0.0))
    n_used = jnp.maximum(jnp.sum(used.astype(jnp.int32)), 1)
    last = n_used - 1
    total_disc = jnp.prod(disc)
    factor = total_disc * (1.0 - term[last].astype(jnp.float32))
    del n
    return g, factor, last.astype(jnp.int32)


def macro_window(done_next: jax.Array, valid: jax.Array) -> jax.Array:
    """The records of a window that a ``multistep="macro"`` target uses.

    The window starts at record 0 and ends with the first record by whose end every agent has
    finished the macro-action it was running (``done_next`` seen at least once per agent), so
    that no agent's bootstrap term is the held (observation, macro-action) it was trained on
    in record 0. Later records are dropped; a window that never closes keeps all its records.

    Args:
      done_next: bool[n, N] per record and agent, in time order.
      valid: [n] the window's validity (0 for padding or another episode's records).

    Returns:
      ``valid`` (same dtype) with the records after the closing one set to 0.
    """
    chex.assert_rank([done_next, valid], [2, 1])
    finished = jnp.cumsum(done_next.astype(jnp.int32), axis=0) > 0  # [n, N]
    closed = jnp.all(finished, axis=1)  # window closed by the end of record k
    closed_before = jnp.concatenate([jnp.zeros((1,), jnp.bool_), closed[:-1]])
    return jnp.where(closed_before, jnp.zeros_like(valid), valid)


def lambda_returns(
    reward: jax.Array,
    terminal: jax.Array,
    valid: jax.Array,
    q_next: jax.Array,
    gamma: jax.Array | float,
    lam: jax.Array | float,
) -> jax.Array:
    """TD(λ) targets of one episode, by a reverse scan over its transitions.

    G_t = r_t + γ (1 − terminal_t) [(1 − λ) Q⁻_{t+1} + λ G_{t+1}], where G_{t+1} is replaced by
    Q⁻_{t+1} when transition t+1 is not ``valid`` (the episode ended at t, or t is the last
    row): a truncated episode bootstraps from its last observation. λ = 0 gives the one-step
    target r_t + γ (1 − terminal_t) Q⁻_{t+1}; λ = 1 the discounted return to the end,
    bootstrapped once there (PyMARL2's ``build_td_lambda_targets``).

    Args:
      reward, terminal, valid: [T] per transition (``valid`` 0 for padding and after a terminal).
      q_next: f32[T], Q⁻_tot of the observation after transition t (from the target network).

    Returns:
      f32[T] targets; rows where ``valid`` is 0 hold values that the loss must mask.
    """
    chex.assert_rank([reward, terminal, valid, q_next], 1)
    chex.assert_equal_shape([reward, terminal, valid, q_next])
    gamma = jnp.asarray(gamma, jnp.float32)
    lam = jnp.asarray(lam, jnp.float32)
    next_valid = jnp.concatenate([valid[1:].astype(jnp.bool_), jnp.zeros((1,), jnp.bool_)])
    cont = gamma * (1.0 - terminal.astype(jnp.float32))

    def back(g_next, row):
        r, c, q, nv = row
        g_after = jnp.where(nv, g_next, q)
        g = r + c * ((1.0 - lam) * q + lam * g_after)
        return g, g

    rows = (reward.astype(jnp.float32), cont, q_next.astype(jnp.float32), next_valid)
    _, g = jax.lax.scan(back, jnp.float32(0.0), rows, reverse=True)
    return g
