"""Factorised-Gaussian noisy linear layer (Fortunato et al. 2018; docs/algorithm.md §8.3).

Public API
----------
``NoisyDense(features, sigma0=0.5, use_bias=True)``
    ``__call__(x: f32[..., p], deterministic: bool = True) -> f32[..., features]``

    y = x (μ_W + σ_W ⊙ ε_W) + (μ_b + σ_b ⊙ ε_b),  ε_W = f(ε_in) f(ε_out)ᵀ,  ε_b = f(ε_out),
    f(x) = sign(x) √|x|,  ε_in ~ N(0, I_p),  ε_out ~ N(0, I_features).

    Initialisation: μ ~ U[−1/√p, 1/√p], σ = σ0/√p (p = fan-in), for kernel and bias alike.
    ``deterministic=True`` uses μ only and needs no rng. ``deterministic=False`` draws ONE noise
    sample per call from the flax rng stream ``'noise'`` (shared by all leading batch entries):
    to give every agent / env its own noise, ``jax.vmap`` the apply over per-agent keys.

Applied on the channel axis of a feature map [..., H, W, p] it is a noisy 1×1 convolution.
"""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

NOISE_RNG = "noise"


def _scaled_noise(key: jax.Array, n: int) -> jax.Array:
    """f(ε) = sign(ε)·sqrt(|ε|) for ε ~ N(0, I_n). Returns f32[n]."""
    eps = jax.random.normal(key, (n,), jnp.float32)
    return jnp.sign(eps) * jnp.sqrt(jnp.abs(eps))


def _uniform_init(bound: float):
    """Initialiser for U[-bound, bound]."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class NoisyDense(nn.Module):
    """Factorised-Gaussian noisy dense layer over the last axis (see module docstring)."""

    features: int
    sigma0: float = 0.5
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        """x: f32[..., p] -> f32[..., features]."""
        p = x.shape[-1]
        bound = 1.0 / math.sqrt(p)
        sigma_init = nn.initializers.constant(self.sigma0 / math.sqrt(p))
        mu_w = self.param("mu_kernel", _uniform_init(bound), (p, self.features))
        sigma_w = self.param("sigma_kernel", sigma_init, (p, self.features))
        if self.use_bias:
            mu_b = self.param("mu_bias", _uniform_init(bound), (self.features,))
            sigma_b = self.param("sigma_bias", sigma_init, (self.features,))
        if deterministic:  # static Python flag: evaluation mode, μ only
            w, b = mu_w, (mu_b if self.use_bias else 0.0)
        else:
            key_in, key_out = jax.random.split(self.make_rng(NOISE_RNG))
            eps_in = _scaled_noise(key_in, p)
            eps_out = _scaled_noise(key_out, self.features)
            w = mu_w + sigma_w * jnp.outer(eps_in, eps_out)
            b = (mu_b + sigma_b * eps_out) if self.use_bias else 0.0
        return x @ w + b
