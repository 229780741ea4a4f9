"""Is the Q-map network's gradient slower inside a compiled loop than on its own (XLA:CPU)?

Run as ``python -m benchmarks.conv_in_loop``: times ``jax.grad`` of a QMapNet loss for a batch of
128 maps (32 samples × 4 robots, 24 × 24 × 5) jitted alone and inside a ``lax.fori_loop``.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from qrainbow_jax.networks import QMapNet

N_ITER = 5


def main() -> None:
    net = QMapNet(n_action_channels=2)
    x = jnp.ones((128, 24, 24, 5))
    params = net.init(jax.random.key(0), x)

    def loss(p, obs):
        q, _ = net.apply(p, obs)
        return (q**2).mean()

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
            return acc + jax.tree.leaves(g)[0].sum()

        return jax.lax.fori_loop(0, N_ITER, body, 0.0)

    jax.block_until_ready(looped(params, x))
    start = time.perf_counter()
    jax.block_until_ready(looped(params, x))
    in_loop = (time.perf_counter() - start) / N_ITER
    print(f"QMapNet grad, batch 128: alone {alone * 1e3:.1f} ms, in loop {in_loop * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
