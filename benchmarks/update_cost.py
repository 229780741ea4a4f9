"""Milliseconds per learner update of the ``make train`` learner on 4L-SmallEmpty, by batch size.

Run as ``python -m benchmarks.update_cost [--batch 8 16 32] [--forward-conv matmul xla]
[--updates 20] [--reps 3]``. For each batch size and each convolution of the passes without
gradient (``LearnerConfig.forward_conv``; one run, as ``make train``) it fills a replay of
10,000 records with a short training chunk, then times ``--updates`` updates inside one
compiled loop (the trainer's own ``run_updates``: sample, double-Q target, Qatten mix,
PER weights and priorities, Adam) and prints the fastest of ``--reps`` repetitions, with the
floating-point work of one update (XLA's cost analysis of the compiled loop, which counts the
loop body once) and the rate it reaches beside that of a 2048 × 2048 f32 matrix product timed
first in the same process: how far the update is from what the CPU can do. All runs are one
after the other in one process, so their ratios are what to quote on a shared machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

import gridworld
from benchmarks.train_bench import _modules, bench_config, updates_loop
from qrainbow_jax import train as T


def matmul_gflops(n: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of the fastest of ``reps`` jitted f32[n, n] @ f32[n, n] products."""
    a = jax.numpy.ones((n, n), jax.numpy.float32)
    product = jax.jit(lambda x: x @ x)
    jax.block_until_ready(product(a))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(product(a))
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def update_ms(
    batch_size: int, n_updates: int, reps: int, forward_conv: str
) -> tuple[list[float], float]:
    """(ms per update, one value per repetition; FLOP of one update) for batches of
    ``batch_size``."""
    env = gridworld.make("4L-SmallEmpty")
    cfg = bench_config(10_000)
    replay = dataclasses.replace(cfg.learner.replay, batch_size=batch_size)
    learner = dataclasses.replace(cfg.learner, replay=replay, forward_conv=forward_conv)
    cfg = dataclasses.replace(cfg, learning_starts=8 * cfg.n_envs, learner=learner)
    team, mixer = T.build_networks(cfg.learner, env.robot_types, env.n_action_channels)
    tr = T.make_trainer(cfg, env, env.default_params, team, mixer)
    keys, hps = T.make_runs(jax.random.key(1), [tr.default_hparams()], 1)
    runner, _ = tr.jit_run_chunk(tr.jit_init(keys, hps), 20)
    one = jax.block_until_ready(jax.tree.map(lambda x: x[0], runner))
    # the update reads its networks from the runner's learner spec, built by make_trainer
    st = T._Static(cfg, env, *_modules(tr, one), T._make_buffer(cfg))

    run = jax.jit(updates_loop(st, n_updates)).lower(one).compile()
    cost = run.cost_analysis()
    flops = float((cost[0] if isinstance(cost, list) else cost)["flops"])
    jax.block_until_ready(run(one))
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(run(one))
        out.append(1e3 * (time.perf_counter() - t0) / n_updates)
    return out, flops


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, nargs="+", default=[8, 16, 32], help="batch sizes")
    p.add_argument(
        "--forward-conv", nargs="+", default=["matmul", "xla"], choices=["matmul", "xla"]
    )
    p.add_argument("--updates", type=int, default=20, help="updates per timed repetition")
    p.add_argument("--reps", type=int, default=3)
    args = p.parse_args(argv)
    print(f"2048 x 2048 f32 matrix product: {matmul_gflops():.1f} GFLOP/s", flush=True)
    for bs in args.batch:
        for fc in args.forward_conv:
            ms, flops = update_ms(bs, args.updates, args.reps, fc)
            reps = ", ".join(f"{t:.1f}" for t in ms)
            print(
                f"batch {bs}, forward_conv {fc}: {min(ms):.1f} ms per update (repetitions {reps});"
                f" {flops / 1e9:.2f} GFLOP per update, {flops / min(ms) / 1e6:.1f} GFLOP/s",
                flush=True,
            )


if __name__ == "__main__":
    main()
