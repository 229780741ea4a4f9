"""Why QMapNet uses ``MatmulConv``: XLA:CPU's convolution gradient inside compiled loops.

Run as ``python -m benchmarks.conv_in_loop``: times ``jax.grad`` of a Q-map loss (one Q value
per map, as a TD loss picks) for 128 maps (32 samples × 4 robots, 24 × 24 × 5) through the
QMapNet layer stack built from ``nn.Conv`` and from ``MatmulConv``, each jitted alone and inside
a ``lax.fori_loop`` (where the trainer runs its updates). Prints ms per gradient.
"""

from __future__ import annotations

import time

import flax.linen as nn
import jax
import jax.numpy as jnp

from qrainbow_jax.networks import MatmulConv

N_ITER = 5


class _Stack(nn.Module):
    """QMapNet's convolutions (patch 4×4/4, two 3×3) with a pluggable conv class."""

    conv: type

    @nn.compact
    def __call__(self, x):
        x = nn.relu(self.conv(32, (4, 4), strides=4, padding="VALID")(x))
        x = nn.relu(self.conv(32, (3, 3))(x))
        x = nn.relu(self.conv(32, (3, 3))(x))
        return nn.Dense(32)(x)


def _time(conv: type) -> tuple[float, float]:
    net = _Stack(conv)
    x = jax.random.normal(jax.random.key(0), (128, 24, 24, 5))
    params = net.init(jax.random.key(1), x)
    pick = jax.random.randint(jax.random.key(2), (128,), 0, 6 * 6 * 32)

    def loss(p, obs):
        q = net.apply(p, obs).reshape(128, -1)
        return jnp.take_along_axis(q, pick[:, None], axis=1).sum()

    grad = jax.jit(jax.grad(loss))
    jax.block_until_ready(grad(params, x))
    start = time.perf_counter()
    for _ in range(N_ITER):
        jax.block_until_ready(grad(params, x))
    alone = (time.perf_counter() - start) / N_ITER

    @jax.jit
    def looped(p, obs):
        def body(i, acc):
            g = jax.grad(loss)(p, obs + i)
            return acc + sum(leaf.sum() for leaf in jax.tree.leaves(g))

        return jax.lax.fori_loop(0, N_ITER, body, 0.0)

    jax.block_until_ready(looped(params, x))
    start = time.perf_counter()
    jax.block_until_ready(looped(params, x))
    return alone, (time.perf_counter() - start) / N_ITER


def main() -> None:
    for conv in (nn.Conv, MatmulConv):
        alone, in_loop = _time(conv)
        print(
            f"{conv.__name__:>10} grad, 128 maps: alone {alone * 1e3:6.1f} ms, "
            f"in fori_loop {in_loop * 1e3:6.1f} ms"
        )


if __name__ == "__main__":
    main()
