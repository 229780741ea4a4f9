"""Why QMapNet uses ``MatmulConv``: XLA:CPU's convolution gradient inside compiled loops.

Run as ``python -m scripts.conv_in_loop``: times ``jax.grad`` of a Q-map loss (one Q value
per map, as a TD loss picks) for 128 maps (32 samples × 4 robots, 24 × 24 × 5) through the
QMapNet layer stack built from ``nn.Conv`` and from ``MatmulConv``, each jitted alone and inside
a ``lax.fori_loop`` (where the trainer runs its updates). Prints ms per gradient, then ms per
forward pass inside a ``lax.scan`` (the target and next-state passes of an update take no
gradient) for one seed and for a ``vmap`` over ``--seeds`` seeds' parameters (default 8):
``nn.Conv`` (a grouped convolution under that vmap), ``MatmulConv`` and ``MatmulConv(impl="xla")``
(``lax.conv``, one convolution per seed under the vmap).
"""

from __future__ import annotations

import functools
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


def _time_forward(conv: type, n_seeds: int) -> float:
    """ms per forward of 128 maps per seed, ``n_seeds`` parameter sets vmapped (0: no vmap)."""
    net = _Stack(conv)
    x = jax.random.normal(jax.random.key(0), (max(n_seeds, 1), 128, 24, 24, 5))
    keys = jax.random.split(jax.random.key(1), max(n_seeds, 1))
    params = jax.vmap(lambda k: net.init(k, x[0]))(keys)
    apply = jax.vmap(net.apply) if n_seeds else lambda p, o: net.apply(p, o)
    if not n_seeds:
        params, x = jax.tree.map(lambda a: a[0], params), x[0]

    @jax.jit
    def scanned(p, obs):
        def body(acc, i):
            return acc + apply(p, obs + i).sum(), None

        return jax.lax.scan(body, 0.0, jnp.arange(N_ITER, dtype=jnp.float32))[0]

    jax.block_until_ready(scanned(params, x))
    start = time.perf_counter()
    jax.block_until_ready(scanned(params, x))
    return (time.perf_counter() - start) / N_ITER


def main(argv: list[str] | None = None) -> None:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=8, help="vmapped parameter sets for the forward")
    n_seeds = p.parse_args(argv).seeds
    for conv in (nn.Conv, MatmulConv):
        alone, in_loop = _time(conv)
        print(
            f"{conv.__name__:>10} grad, 128 maps: alone {alone * 1e3:6.1f} ms, "
            f"in fori_loop {in_loop * 1e3:6.1f} ms"
        )
    kernelwise = functools.partial(MatmulConv, impl="xla")
    names = {nn.Conv: "Conv", MatmulConv: "MatmulConv", kernelwise: "impl=xla"}
    for conv in (nn.Conv, MatmulConv, kernelwise):
        one, many = _time_forward(conv, 0), _time_forward(conv, n_seeds)
        print(
            f"{names[conv]:>10} forward in scan, 128 maps: one seed {one * 1e3:6.1f} ms, "
            f"{n_seeds} vmapped seeds {many * 1e3:6.1f} ms ({many / n_seeds * 1e3:.1f} per seed)"
        )


if __name__ == "__main__":
    main()
