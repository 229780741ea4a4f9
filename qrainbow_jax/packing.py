"""Sampled episodes packed head to tail into rows, so the recurrent loss unrolls fewer rows.

A sampled batch holds B episodes padded to T transitions, and the recurrent loss unrolls every
row to T. On SMAX most episodes are far shorter than the limit (3m: about 16 of 100 steps), so
most of that work is padding. Packing lays whole episodes one after another in rows of the same
shape (T+1 observation slots, T transition slots):

* episode i of length l_i takes l_i + 1 slots from ``start_i`` in row ``row_i``: its
  observations 0..l_i (the last one is what the target of its last transition reads) and its
  transitions 0..l_i-1;
* the transition slot under an episode's last observation is empty (``filled`` False,
  action −1), so it separates the episode from the next one: the GRU resets at the next
  episode's first slot (its ``reset`` flag), the next episode's last action reads −1 (none),
  and TD(λ)'s reverse recursion bootstraps at the episode's end as it does at the end of a row;
* slots no episode uses are empty too (``reset`` True, ``filled`` False).

``plan(lengths, slots)`` places the episodes by first-fit decreasing (sorted by length, each
into the first row with room); the rows used are always a prefix, at most B.
``pack(batch, mask, placement, rows)`` gathers the first ``rows`` rows; ``slot_episode``
says which sampled episode each transition slot belongs to (−1: none), for the per-episode
importance weights and priorities. Every transition keeps its inputs, its target and its
mask, so the loss, its gradient and the priorities equal the padded batch's up to float
rounding (tested).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Placement:
    """Where each sampled episode goes (i32): lengths [B], slot maps [B·(T+1)], rows_used []."""

    lengths: jax.Array
    src_episode: jax.Array  # per packed slot (row-major): source episode, −1 for none
    src_step: jax.Array  # per packed slot: source observation index
    rows_used: jax.Array


def plan(lengths: jax.Array, slots: int) -> Placement:
    """First-fit decreasing placement of episodes of ``lengths`` (i32[B], each < slots).

    Row width is ``slots`` (= T+1); episode i needs ``lengths[i] + 1`` slots.
    """
    lengths = lengths.astype(jnp.int32)
    b = lengths.shape[0]
    need = lengths + 1
    order = jnp.argsort(-need, stable=True)

    def place(used, i):
        row = jnp.argmax(used + need[i] <= slots)  # an empty row always fits
        start = used[row]
        return used.at[row].add(need[i]), (row, start)

    used, (rows, starts) = jax.lax.scan(place, jnp.zeros((b,), jnp.int32), order)
    row_of = jnp.zeros((b,), jnp.int32).at[order].set(rows)
    start_of = jnp.zeros((b,), jnp.int32).at[order].set(starts)
    t = jnp.arange(slots, dtype=jnp.int32)[None, :]
    inside = t <= lengths[:, None]  # [B, slots]
    flat = jnp.where(inside, row_of[:, None] * slots + start_of[:, None] + t, b * slots)
    ids = jnp.broadcast_to(jnp.arange(b, dtype=jnp.int32)[:, None], flat.shape)
    src_episode = jnp.full((b * slots,), -1, jnp.int32).at[flat].set(ids, mode="drop")
    src_step = (
        jnp.zeros((b * slots,), jnp.int32)
        .at[flat]
        .set(jnp.broadcast_to(t, flat.shape), mode="drop")
    )
    return Placement(lengths, src_episode, src_step, jnp.sum(used > 0).astype(jnp.int32))


def pack(batch: Any, mask: jax.Array, placement: Placement, rows: int) -> tuple[Any, jax.Array]:
    """The first ``rows`` packed rows of ``batch`` (an ``Episode`` [B, ...]).

    ``mask`` f32[B, T] is the padded batch's loss mask; the packed ``filled`` is it (> 0), so
    a packed row needs no other notion of where an episode ended. -> (Episode [rows, ...],
    slot_episode i32[rows, T]).
    """
    slots = batch.reset.shape[1]
    t_max = slots - 1
    ep = placement.src_episode[: rows * slots].reshape(rows, slots)
    obs_t = placement.src_step[: rows * slots].reshape(rows, slots)
    empty = ep < 0
    e = jnp.maximum(ep, 0)
    obs_like = lambda x: x[e, obs_t]  # noqa: E731
    # transition slot j holds transition obs_t of episode ep when that is not its last slot
    step_e, step_t = e[:, :t_max], jnp.minimum(obs_t[:, :t_max], t_max - 1)
    real = ~empty[:, :t_max] & (obs_t[:, :t_max] < placement.lengths[e[:, :t_max]])
    step_like = lambda x: x[step_e, step_t]  # noqa: E731
    packed = batch.replace(
        obs=obs_like(batch.obs),
        state=obs_like(batch.state),
        features=obs_like(batch.features),
        avail=obs_like(batch.avail),
        reset=empty | obs_like(batch.reset),
        actions=jnp.where(real[..., None], step_like(batch.actions), -1),
        reward=jnp.where(real, step_like(batch.reward), 0.0),
        terminated=real & step_like(batch.terminated),
        filled=real & (step_like(mask) > 0),
        won=jnp.zeros((rows,), jnp.bool_),
    )
    return packed, jnp.where(real, step_e, -1)
