"""Time one training chunk of Qrainbow on 4L-SmallEmpty (1 seed, 8 envs) and report ms per update.

Run as ``python -m scripts.train_chunk_timing [CAPACITY [LEARNING_STARTS]]`` (default replay
capacity 10,000; learning starts after 64 decisions; a huge LEARNING_STARTS times acting alone).
Compiles and warms up with one 20-iteration chunk past the learning start, then times the next.
"""

import dataclasses
import sys
import time

import jax
import numpy as np

import gridworld
from benchmarks.train_bench import bench_config
from qrainbow_jax import train as T

cap = int(sys.argv[1]) if len(sys.argv) > 1 else 10000
env = gridworld.make("4L-SmallEmpty")
cfg = bench_config(cap)
starts = int(sys.argv[2]) if len(sys.argv) > 2 else 8 * cfg.n_envs
cfg = dataclasses.replace(cfg, learning_starts=starts)
team, mixer = T.build_networks(cfg.learner, env.robot_types, env.n_action_channels)
tr = T.make_trainer(cfg, env, env.default_params, team, mixer)
keys, hps = T.make_runs(jax.random.key(1), [tr.default_hparams()], 1)
runner = jax.block_until_ready(tr.jit_init(keys, hps))
t0 = time.perf_counter()
runner, _ = jax.block_until_ready(tr.jit_run_chunk(runner, 20))
print("compile+first", time.perf_counter() - t0, flush=True)
u0 = int(np.asarray(runner.learner.step).sum())
d0 = int(np.asarray(runner.decisions).sum())
t0 = time.perf_counter()
runner, _ = jax.block_until_ready(tr.jit_run_chunk(runner, 20))
dt = time.perf_counter() - t0
u = int(np.asarray(runner.learner.step).sum()) - u0
d = int(np.asarray(runner.decisions).sum()) - d0
print(
    f"chunk {dt:.2f}s updates {u} decisions {d} ms/update {dt / max(u, 1) * 1000:.0f}", flush=True
)
