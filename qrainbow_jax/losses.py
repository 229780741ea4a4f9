"""Per-example TD losses (docs/algorithm.md §4.3, §8.2 "qr"): squared error, Huber, quantile Huber.

rlax style: each function takes one example, asserts ranks at entry, and the caller vmaps over
the batch and applies importance weights and padding masks (:func:`weighted_mean`).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def huber(x: jax.Array, delta: float = 1.0) -> jax.Array:
    """0.5 x² for |x| ≤ δ, else δ(|x| − δ/2) (torch smooth-L1 for δ = 1). Elementwise."""
    a = jnp.abs(x)
    return jnp.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def td_loss(delta: jax.Array, kind: str, huber_delta: float = 1.0) -> jax.Array:
    """Scalar loss of one scalar TD error: ``"mse"`` δ² (eq. 1) or ``"huber"``."""
    chex.assert_rank(delta, 0)
    if kind == "mse":
        return delta * delta
    if kind == "huber":
        return huber(delta, huber_delta)
    raise ValueError(f"loss={kind!r} is not one of ['mse', 'huber']")


def quantile_fractions(n: int) -> jax.Array:
    """Midpoint fractions τ̂_k = (2k − 1) / (2N), k = 1..N."""
    return (2.0 * jnp.arange(n, dtype=jnp.float32) + 1.0) / (2.0 * n)


def quantile_huber_loss(pred: jax.Array, target: jax.Array, kappa: float = 1.0) -> jax.Array:
    """QR-DQN quantile Huber loss of one example, mean over the N×N pairs (docs/algorithm.md §8.2).

    ρ_κ(u) = |τ̂_i − 1{u < 0}| · H_κ(u) / κ with u_ij = target_j − pred_i and H_κ the Huber
    function; returns mean_{i,j} ρ_κ(u_ij). pred: f32[N] quantiles at τ̂, target: f32[N'] samples.
    The target is treated as given: the caller wraps it in ``stop_gradient``.
    """
    chex.assert_rank([pred, target], 1)
    taus = quantile_fractions(pred.shape[0])
    u = target[None, :] - pred[:, None]  # [N, N']
    weight = jnp.abs(taus[:, None] - (u < 0).astype(jnp.float32))
    return jnp.mean(weight * huber(u, kappa) / kappa)


def weighted_mean(per_item: jax.Array, weights: jax.Array, mask: jax.Array) -> jax.Array:
    """Σ_b w_b m_b l_b / max(Σ_b m_b, 1): eq. 1 as a mean over the real (unpadded) items."""
    chex.assert_rank([per_item, weights, mask], 1)
    chex.assert_equal_shape([per_item, weights, mask])
    m = mask.astype(jnp.float32)
    return jnp.sum(weights * m * per_item) / jnp.maximum(jnp.sum(m), 1.0)


def priorities(td_abs: jax.Array, mask: jax.Array, eps: float) -> jax.Array:
    """Raw PER priorities |δ| + ε_p per joint item (padding gets ε_p only). f32[B] -> f32[B]."""
    chex.assert_rank([td_abs, mask], 1)
    return jnp.where(mask.astype(jnp.bool_), td_abs, 0.0) + eps
