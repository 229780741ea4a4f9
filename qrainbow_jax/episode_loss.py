"""The sequence loss on sampled episodes: masks, TD errors, episode priorities, the loss.

Loss (docs/algorithm.md §6), with mask_t = filled_t · Π_{t'<t} (1 − terminated_t'):
    δ_{b,t} = Q_tot(τ_t, a_t, s_t) − [r_t + γ (1 − term_t) Q⁻_tot(τ_{t+1}, a*_{t+1}, s_{t+1})]
    or, with ``multistep="td_lambda"``, Q_tot − G^λ_t (``targets.lambda_returns``: the
    λ-return over the episode, Q⁻_tot as above at every step)
    L = Σ_b w_b Σ_t mask δ² / Σ mask + attend_reg_coef · Σ mask·reg / Σ mask
    p_b = Σ_t mask |δ| / sqrt(Σ_t mask)    (PyMARL2 nq_learner; the buffer adds ε_p)
a* is the online masked argmax (double Q) or the target one.

Rows are padded episodes, or packed rows of several (:mod:`qrainbow_jax.packing`): the mask
product restarts at every ``reset`` and ``slot_episode`` maps slots to sampled episodes.
"""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp

from qrainbow_jax import losses, targets
from qrainbow_jax.learner import HyperParams
from qrainbow_jax.unroll import unroll_q

if TYPE_CHECKING:
    from qrainbow_jax.sequence import Trainer


def episode_masks(
    filled: jax.Array, terminated: jax.Array, reset: jax.Array | None = None
) -> jax.Array:
    """mask_t = filled_t · Π_{t'<t}(1 − terminated_t'). bool[..., T] x2 -> f32[..., T].

    With ``reset`` (bool[..., T], transition t starts an episode) the product runs over the
    transitions since the last reset only, as in a row of packed episodes.
    """
    term = terminated.astype(jnp.float32)
    before = jnp.cumsum(term, axis=-1) - term  # terminations before t
    if reset is not None:
        before = before - jax.lax.cummax(jnp.where(reset, before, 0.0), axis=before.ndim - 1)
    return filled.astype(jnp.float32) * (before == 0)


def _mix(trainer: Trainer, mixer_params, qs, state, feats):
    """qs f32[T, B, N], state f32[T, B, S], feats f32[T, B, N, U] -> (q_tot, reg) f32[T, B]."""
    t, b = qs.shape[:2]
    flat = lambda x: x.reshape(t * b, *x.shape[2:])  # noqa: E731
    q_tot, aux = trainer.mixer.apply(mixer_params, flat(qs), flat(state), flat(feats))
    return q_tot.reshape(t, b), aux["attend_reg"].reshape(t, b)


def _take(q: jax.Array, a: jax.Array) -> jax.Array:
    return jnp.take_along_axis(q, a[..., None], axis=-1)[..., 0]


def sequence_td(trainer: Trainer, params, target_params, batch: Any, gamma):
    """TD errors of every transition. batch [B, ...] -> (δ f32[B, T], mask f32[B, T], reg)."""
    cfg = trainer.cfg
    q = unroll_q(trainer, params["agents"], batch)  # [T+1, B, N, A]
    q_tgt = jax.lax.stop_gradient(unroll_q(trainer, target_params["agents"], batch))
    sw = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    acts, avail = sw(batch.actions), sw(batch.avail)
    state, feats = sw(batch.state), sw(batch.features)
    chosen = _take(q[:-1], jnp.maximum(acts, 0))  # [T, B, N] (−1: an empty packed slot)
    selector = jax.lax.stop_gradient(q[1:]) if cfg.double_q else q_tgt[1:]
    a_next = targets.masked_argmax(selector, avail[1:])
    q_tot, reg = _mix(trainer, params["mixer"], chosen, state[:-1], feats[:-1])
    q_next, _ = _mix(
        trainer, target_params["mixer"], _take(q_tgt[1:], a_next), state[1:], feats[1:]
    )
    mask = episode_masks(batch.filled, batch.terminated, batch.reset[:, :-1])
    if cfg.multistep == "td_lambda":
        returns = partial(targets.lambda_returns, gamma=gamma, lam=cfg.td_lambda)
        y = sw(jax.vmap(returns)(batch.reward, batch.terminated, mask, sw(q_next)))
    else:
        term = sw(batch.terminated).astype(jnp.float32)
        y = sw(batch.reward) + gamma * (1.0 - term) * q_next
    delta = q_tot - jax.lax.stop_gradient(y)
    delta = jnp.where(mask > 0, sw(delta), 0.0)  # padding never carries values (no NaN leaks)
    return delta, mask, jnp.where(mask > 0, sw(reg), 0.0)


def episode_priorities(
    delta: jax.Array, mask: jax.Array, slot_episode: jax.Array | None = None, n: int = 0
) -> jax.Array:
    """Raw PER priority per episode: Σ_t mask|δ| / sqrt(Σ_t mask). f32[R, T] x2 -> f32[n].

    Without ``slot_episode`` row b is episode b (n = R); with it (i32[R, T], −1 for none) the
    sums run over the slots of each of the ``n`` sampled episodes (a packed batch).
    """
    if slot_episode is None:
        num, n_steps = jnp.sum(mask * jnp.abs(delta), axis=-1), jnp.sum(mask, axis=-1)
    else:
        ids = slot_episode.reshape(-1)
        num = jax.ops.segment_sum((mask * jnp.abs(delta)).reshape(-1), ids, num_segments=n)
        n_steps = jax.ops.segment_sum(mask.reshape(-1), ids, num_segments=n)
    return num / jnp.sqrt(jnp.maximum(n_steps, 1.0))


def sequence_loss(
    params,
    target_params,
    batch: Any,
    weights,
    hp: HyperParams,
    trainer,
    slot_episode: jax.Array | None = None,
):
    """Weighted masked sequence loss (module docstring). weights f32[B] -> (loss, aux).

    ``batch`` is B padded episodes, or packed rows with ``slot_episode`` (i32[R, T]: the
    sampled episode of each transition slot, −1 for none; :func:`qrainbow_jax.packing.pack`).
    """
    cfg = trainer.cfg
    delta, mask, reg = sequence_td(trainer, params, target_params, batch, hp.gamma)
    per = jax.vmap(lambda d: losses.td_loss(d, cfg.loss, cfg.huber_delta))(delta.reshape(-1))
    per = per.reshape(delta.shape)
    if slot_episode is None:
        slot_w = jnp.broadcast_to(weights[:, None], mask.shape)
    else:
        slot_w = jnp.where(slot_episode >= 0, weights[jnp.maximum(slot_episode, 0)], 0.0)
    denom = jnp.maximum(jnp.sum(mask), 1.0)
    td = jnp.sum(slot_w * mask * per) / denom
    reg_term = hp.attend_reg_coef * jnp.sum(mask * reg) / denom
    priorities = episode_priorities(delta, mask, slot_episode, weights.shape[0])
    aux = {
        "td_loss": td,
        "attend_reg": reg_term,
        "priorities": jax.lax.stop_gradient(priorities),
        "td_abs_mean": jnp.sum(mask * jnp.abs(delta)) / denom,
    }
    return td + reg_term, aux
