"""Q-value heads: plain or dueling (eq. 6), expected-value or quantile ("qr"), plain or noisy.

Public API
----------
``depth_to_space(a: f32[..., s, s, b·b·C·K], block, channels, k) -> f32[..., C·S·S, K]``
``dueling_combine(v: f32[..., K], a: f32[..., A, K]) -> f32[..., A, K]``
    Q = V + A − mean_a A (eq. 6), the mean over ALL of the agent's actions, per quantile index k.
``HeadDense(features, noisy=False, sigma0=0.5)``
    ``__call__(x: f32[..., p], deterministic=True) -> f32[..., features]``: nn.Dense or NoisyDense.
``VectorQHead(n_actions, dueling=True, noisy=False, sigma0=0.5, n_quantiles=None)``
    ``__call__(h: f32[..., F], deterministic=True) -> q``, q f32[..., A] (n_quantiles None) or
    f32[..., A, K]. V = Dense(h) and A = Dense(h) (linear layers, docs/algorithm.md §2.3).
``MapQHead(n_action_channels, dueling=True, noisy=False, sigma0=0.5, n_quantiles=None, block=1)``
    ``__call__(pix: f32[..., s, s, Cf], pooled: f32[..., F], deterministic=True, fine=None) -> q``,
    S = block·s; q f32[..., C·S·S] or f32[..., C·S·S, K], row-major: a = c·S·S + i·S + j.
    A = (noisy) 1×1 conv on ``pix`` with block²·C·K outputs, rearranged depth-to-space (pixel
    shuffle: output pixel (i, j) reads sub-position (i mod block, j mod block) of coarse cell
    (i // block, j // block)); V = MLP F → F → K on ``pooled`` (docs/algorithm.md §2.3: V from
    pooled trunk features, the per-pixel map as A). ``fine`` (f32[..., C·S·S, K], optional) is a
    full-resolution term added to A before the dueling combination (``QMapNet.pixel_hidden``).

Both heads ``sow`` V (f32[..., K]) and A (f32[..., A, K]) into the 'intermediates' collection as
'V' and 'A' when dueling is on (K = 1 when n_quantiles is None), for tests/diagnostics.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp

from qrainbow_jax.noisy import NoisyDense


def dueling_combine(v: jax.Array, a: jax.Array) -> jax.Array:
    """Eq. 6 per quantile index. v: f32[..., K], a: f32[..., A, K] -> f32[..., A, K]."""
    return v[..., None, :] + a - jnp.mean(a, axis=-2, keepdims=True)


def depth_to_space(a: jax.Array, block: int, channels: int, k: int) -> jax.Array:
    """Pixel shuffle + flatten: f32[..., s1, s2, block·block·channels·k] -> f32[..., A, k].

    The last axis is read as (u, v, c, k); output action a = c·S1·S2 + i·S2 + j with
    S = block·s, i = block·I + u, j = block·J + v for coarse cell (I, J).
    """
    lead, s1, s2 = a.shape[:-3], a.shape[-3], a.shape[-2]
    a = a.reshape(-1, s1, s2, block, block, channels, k)
    a = a.transpose(0, 5, 1, 3, 2, 4, 6)  # [B, c, I, u, J, v, k] = [B, c, i, j, k]
    return a.reshape(*lead, channels * s1 * block * s2 * block, k)


class HeadDense(nn.Module):
    """Dense layer over the last axis, noisy (factorised Gaussian) when ``noisy``."""

    features: int
    noisy: bool = False
    sigma0: float = 0.5

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        """x: f32[..., p] -> f32[..., features]."""
        if self.noisy:
            return NoisyDense(self.features, sigma0=self.sigma0)(x, deterministic)
        return nn.Dense(self.features)(x)


def _n_k(n_quantiles: int | None) -> int:
    """Number of values per action: K quantiles, or 1 for expected values."""
    return 1 if n_quantiles is None else int(n_quantiles)


def _finish(module: nn.Module, v: jax.Array | None, a: jax.Array, nq: int | None) -> jax.Array:
    """Combine (dueling if v is given) and drop the K axis for expected values."""
    if v is not None:
        module.sow("intermediates", "V", v)
        module.sow("intermediates", "A", a)
        q = dueling_combine(v, a)
    else:
        q = a
    return q[..., 0] if nq is None else q


class VectorQHead(nn.Module):
    """Linear V and A heads on a feature vector (see module docstring)."""

    n_actions: int
    dueling: bool = True
    noisy: bool = False
    sigma0: float = 0.5
    n_quantiles: int | None = None

    @nn.compact
    def __call__(self, h: jax.Array, deterministic: bool = True) -> jax.Array:
        """h: f32[..., F] -> q f32[..., A] or f32[..., A, K]."""
        k = _n_k(self.n_quantiles)
        dense = lambda n, name: HeadDense(n, self.noisy, self.sigma0, name=name)  # noqa: E731
        a = dense(self.n_actions * k, "advantage")(h, deterministic)
        a = a.reshape(*h.shape[:-1], self.n_actions, k)
        v = dense(k, "value")(h, deterministic) if self.dueling else None
        return _finish(self, v, a, self.n_quantiles)


class MapQHead(nn.Module):
    """Per-pixel A map (1×1 conv) and pooled-feature V (see module docstring)."""

    n_action_channels: int = 1
    dueling: bool = True
    noisy: bool = False
    sigma0: float = 0.5
    n_quantiles: int | None = None
    block: int = 1

    @nn.compact
    def __call__(
        self,
        pix: jax.Array,
        pooled: jax.Array,
        deterministic: bool = True,
        fine: jax.Array | None = None,
    ) -> jax.Array:
        """pix: f32[..., s, s, Cf], pooled: f32[..., F] -> q f32[..., C·S·S(, K)], S = block·s.

        ``fine`` (optional, f32[..., C·S·S, K]) is added to A before the dueling combination.
        """
        k, c, bl = _n_k(self.n_quantiles), self.n_action_channels, self.block
        a = HeadDense(bl * bl * c * k, self.noisy, self.sigma0, name="advantage")
        a = depth_to_space(a(pix, deterministic), bl, c, k)
        if fine is not None:
            a = a + fine
        v = None
        if self.dueling:
            hid = HeadDense(pooled.shape[-1], self.noisy, self.sigma0, name="value_hidden")
            v = nn.relu(hid(pooled, deterministic))
            v = HeadDense(k, self.noisy, self.sigma0, name="value")(v, deterministic)
        return _finish(self, v, a, self.n_quantiles)
