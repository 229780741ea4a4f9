"""Training throughput of the SMAX episode loop (issue 6): env steps/s per seed and in total.

    python -m benchmarks.smax_bench [--maps 3s5z 5m_vs_6m] [--algos ...] [--seeds 1 2 5]
        [--steps 3000] [--breakdown] [--out benchmarks/results/smax_bench.json]

For each (map, algo, number of vmapped seeds) the compiled ``sequence.train_until`` program
(collect 8 episodes → add → one update of a 128-episode batch, GRU hidden 64: the SMAC
preset's, which replays 16 transitions per env step as JaxMARL's QMIX does) is compiled
(timed apart), warmed up past learning start, then timed over ``--steps`` further env steps
per seed. Only real (filled) env steps are counted (collection stops stepping after the
10-step chunk in which the last episode ended). Seeds are vmapped with a named axis
(``seed_axis``), so the loop predicates stay unbatched. ``--breakdown`` also times the parts
alone for one seed: one ``collect`` of 8 episodes (random policy), one ``learn_step`` jitted
on its own and the same ``learn_step`` inside a compiled ``fori_loop`` (the in-loop check).

Reference (measured on the same kind of machine, unloaded): JaxMARL's QMIX on SMAX
3s5z, GRU hidden 64, 780 env steps/s with one seed, 306 per seed with two vmapped seeds.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from functools import partial
from pathlib import Path

import numpy as np

JAXMARL_QMIX_3S5Z = {"1": 780.0, "2": 306.0}
# transitions replayed per env step: JaxMARL's QMIX takes 8 epochs of 32-rollout minibatches
# over every 16 envs x 128 steps it collects (16 per env step); this loop replays a batch of
# B episodes per n_envs episodes collected (B / n_envs, taking the sampled episodes as long
# as the collected ones: 16 at the SMAC preset's 128 / 8)
JAXMARL_QMIX_REPLAY_RATIO = 16.0


def _args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.smax_bench", description=__doc__)
    p.add_argument("--maps", nargs="+", default=["3s5z", "5m_vs_6m"])
    p.add_argument("--algos", nargs="+", default=["qrainbow", "qatten", "qmix", "vdn"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    p.add_argument("--steps", type=int, default=3000, help="timed env steps per seed")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--batch", type=int, default=128, help="episodes per update (the preset's)")
    p.add_argument("--row-buckets", type=int, default=4, help="as train.row_buckets")
    p.add_argument("--breakdown", action="store_true")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/smax_bench.json"))
    return p.parse_args(argv)


def _trainer(args, map_name: str, algo: str):
    """The episode loop of ``experiments.train --scenario smax:MAP`` with this bench's sizes."""
    from experiments import smax_backend as sb
    from qrainbow_jax.config import with_values

    learner = with_values(sb.base_learner(algo), {"replay.batch_size": args.batch})
    fields = {"total_decisions": 10 * args.steps, "n_envs": args.envs}
    train = sb.make_train(learner, {**fields, "row_buckets": args.row_buckets})
    env, _ = sb.make_env(f"smax:{map_name}", {})
    return sb.build_trainer(env, None, learner, train).seq


def bench_loop(args, trainer, n_seeds: int) -> dict:
    """Compile time and steady-state env steps/s of ``train_until`` with ``n_seeds`` seeds."""
    import jax

    from qrainbow_jax import sequence

    keys = jax.random.split(jax.random.key(0), n_seeds)
    runner = jax.vmap(partial(sequence.init_runner, trainer))(keys)
    run = partial(sequence.train_until, trainer, seed_axis="seed")
    fn = jax.jit(jax.vmap(run, in_axes=(0, None), axis_name="seed"))
    t0 = time.perf_counter()
    fn = fn.lower(runner, np.int32(0)).compile()
    compile_s = time.perf_counter() - t0
    warm = args.batch * 100  # past learning start (buffer holds a batch)
    runner, _ = fn(runner, np.int32(warm))
    jax.block_until_ready(runner)
    start = np.asarray(runner.env_steps).copy()
    u0 = np.asarray(runner.updates).copy()
    t0 = time.perf_counter()
    runner, _ = fn(runner, np.int32(int(start.max()) + args.steps))
    jax.block_until_ready(runner)
    wall = time.perf_counter() - t0
    added = np.asarray(runner.env_steps) - start
    return {
        "seeds": n_seeds,
        "compile_s": compile_s,
        "wall_s": wall,
        "env_steps_per_s_per_seed": float(added.mean() / wall),
        "env_steps_per_s_total": float(added.sum() / wall),
        "updates_per_s_per_seed": float(np.mean(np.asarray(runner.updates) - u0) / wall),
    }


def bench_breakdown(args, trainer) -> dict:
    """Seconds per call of one ``collect`` (n_envs episodes) and one ``learn_step`` (1 seed)."""
    import jax

    from qrainbow_jax import episodes, sequence
    from qrainbow_jax.learner import HyperParams

    runner = sequence.init_runner(trainer, jax.random.key(1))
    col = jax.jit(lambda p, k: episodes.collect(trainer, p, k, 1.0, args.envs))
    eps = col(runner.params, jax.random.key(2))
    buf = runner.buffer
    for _ in range(-(-args.batch // args.envs)):
        buf = trainer.buffer.add(buf, eps)
    runner = runner.replace(buffer=buf)
    hp = HyperParams.from_config(trainer.cfg)
    learn = jax.jit(lambda r, k: sequence.learn_step(trainer, r, k, hp)[0])
    jax.block_until_ready(learn(runner, jax.random.key(3)))
    k_loop = 5

    def in_loop(r, key):
        def body(i, c):
            p, o, b, _ = sequence.learn_step(trainer, c, jax.random.fold_in(key, i), hp)
            return c.replace(params=p, opt_state=o, buffer=b)

        return jax.lax.fori_loop(0, k_loop, body, r).params

    loop = jax.jit(in_loop)
    jax.block_until_ready(loop(runner, jax.random.key(4)))
    out = {"filled_steps_per_collect": float(np.sum(np.asarray(eps.filled)))}
    for name, f, a in (("collect_s", col, runner.params), ("learn_step_s", learn, runner)):
        t0 = time.perf_counter()
        for i in range(5):
            jax.block_until_ready(f(a, jax.random.key(10 + i)))
        out[name] = (time.perf_counter() - t0) / 5
    t0 = time.perf_counter()
    jax.block_until_ready(loop(runner, jax.random.key(5)))
    out["learn_step_in_loop_s"] = (time.perf_counter() - t0) / k_loop
    return out


def main(argv=None) -> dict:
    args = _args(argv)
    from experiments.train import load_backend

    load_backend("smax:3m")  # and jax's persistent compilation cache
    settings = {
        "envs": args.envs,
        "batch": args.batch,
        "timed_steps": args.steps,
        "row_buckets": args.row_buckets,
    }
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    if results.get("settings") != settings:  # figures of other settings are not kept beside
        results = {"runs": {}}
    results.update(
        reference={
            "jaxmarl_qmix_3s5z_hidden64_per_seed": JAXMARL_QMIX_3S5Z,
            "jaxmarl_qmix_replay_ratio": JAXMARL_QMIX_REPLAY_RATIO,
        },
        settings=settings,
        replay_ratio=args.batch / args.envs,
        machine=f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start",
    )
    for m in args.maps:
        for a in args.algos:
            trainer = _trainer(args, m, a)
            rec = results["runs"].setdefault(m, {}).setdefault(a, {})
            for n in args.seeds:
                rec[str(n)] = bench_loop(args, trainer, n)
                print(m, a, n, rec[str(n)], flush=True)
                args.out.write_text(json.dumps(results, indent=1))
            if args.breakdown:
                rec["breakdown"] = bench_breakdown(args, trainer)
                print(m, a, rec["breakdown"], flush=True)
                args.out.write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
