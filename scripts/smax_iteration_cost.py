"""Seconds per SMAX training iteration: one compiled scan of ``sequence.train_iteration``.

    python -m scripts.smax_iteration_cost --seeds 5 --map 3m --budget 6000 --batch 128

Builds the learner of ``experiments.train --scenario smax:MAP --algo ALGO --steps BUDGET``
(the budget sets the ε schedule: it anneals over min(100k, BUDGET / 2) env steps, and the
replay size), vmaps ``--seeds`` seeds with a named axis, and times the third call of a
compiled 10-iteration scan (the first compiles, the second warms up; learning starts once a
batch fits). A short budget makes the untrained team greedy early, which is when episodes run
to the limit and the unroll is longest. Prints seconds per iteration and env steps per seed.
"""

from __future__ import annotations

import argparse
import time


def main(argv=None) -> float:
    p = argparse.ArgumentParser(prog="python -m scripts.smax_iteration_cost")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--map", default="3m")
    p.add_argument("--algo", default="qrainbow")
    p.add_argument("--budget", type=int, default=200_000, help="--steps of the run it builds")
    p.add_argument("--batch", type=int, default=128, help="episodes per update")
    p.add_argument("--row-buckets", type=int, default=None, help="train.row_buckets")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from experiments import smax_backend as sb
    from experiments.train import load_backend
    from qrainbow_jax import sequence
    from qrainbow_jax.config import with_values
    from qrainbow_jax.learner import HyperParams

    load_backend(f"smax:{args.map}")  # and the persistent compilation cache
    learner = with_values(sb.base_learner(args.algo), {"replay.batch_size": args.batch})
    fields = {"total_decisions": args.budget}
    if args.row_buckets is not None:
        fields["row_buckets"] = args.row_buckets
    train = sb.make_train(learner, fields)
    env, _ = sb.make_env(f"smax:{args.map}", {})
    seq = sequence.build_trainer(learner, env, train.loop_settings(env.episode_limit))
    hp = HyperParams.from_config(learner)
    hp = jax.tree.map(lambda x: jnp.broadcast_to(x, (args.seeds,)), hp)
    keys = jax.random.split(jax.random.key(0), args.seeds)
    runner = jax.jit(jax.vmap(lambda k: sequence.init_runner(seq, k)))(keys)

    def chunk(r, h):
        def body(c, _):
            c, m = sequence.train_iteration(seq, c, h, "seed", jnp.bool_(True))
            return c, m["learned"]

        return jax.lax.scan(body, r, None, length=10)

    fn = jax.jit(jax.vmap(chunk, axis_name="seed"))
    for _ in range(2):
        runner, _ = fn(runner, hp)
    jax.block_until_ready(runner)
    t0 = time.perf_counter()
    runner, learned = fn(runner, hp)
    jax.block_until_ready(runner)
    per_iteration = (time.perf_counter() - t0) / 10
    print(
        f"{args.map} {args.algo}, {args.seeds} seed(s), batch {args.batch}, budget {args.budget}: "
        f"{per_iteration:.3f} s per iteration (iterations 21-30, {float(learned.sum()):.0f} "
        f"updates), {float(runner.env_steps.mean()):.0f} env steps per seed after 30"
    )
    return per_iteration


if __name__ == "__main__":
    main()
