"""End-to-end training throughput: robot decisions/s and updates/s for vmapped seeds.

``python -m benchmarks.train_bench`` trains Qrainbow (the ``make train`` configuration of
:func:`bench_config`) on ``4L-SmallEmpty`` with 1, 8 and 64 seeds in one compiled program
each, after a warm-up chunk that passes the learning start, and times whole chunks
(``Trainer.jit_run_chunk``; compile time reported apart). ``--profile`` also times the parts
of an iteration separately for one seed: the vmapped env macro-step alone (random actions),
decentralised action selection alone, and one learner update (sample + decode + update + PER
priorities). Results go to ``benchmarks/results/train.json`` and a table is printed.

Each seed count runs in its own subprocess (peak memory ``ru_maxrss`` is its own). Replay
capacity is reduced for many seeds (``--capacity-64``) to fit the machine's memory.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "train.json"
SCENARIO = "4L-SmallEmpty"


def bench_config(capacity: int | None = None, n_envs: int = 8):
    """The ``make train`` configuration (TrainConfig) with an optional replay capacity."""
    from qrainbow_jax.config import preset
    from qrainbow_jax.train import TrainConfig, default_learner_overrides

    overrides = default_learner_overrides()
    if capacity is not None:
        overrides["replay__capacity"] = capacity
    return TrainConfig(learner=preset("qrainbow", **overrides), n_envs=n_envs)


def _timed(fn, *args):
    """(output, wall seconds, process CPU seconds)."""
    import jax

    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0, time.process_time() - c0


def _measure(n_seeds: int, capacity: int | None, chunk: int, reps: int, profile: bool) -> dict:
    import jax
    import numpy as np

    jax.config.update("jax_enable_compilation_cache", False)
    import gridworld
    from qrainbow_jax import train as T

    env = gridworld.make(SCENARIO)
    cfg = bench_config(capacity)
    cfg = dataclasses.replace(cfg, learning_starts=8 * cfg.n_envs)
    team, mixer = T.build_networks(cfg.learner, env.robot_types, env.n_action_channels)
    tr = T.make_trainer(cfg, env, env.default_params, team, mixer, n_runs=n_seeds)
    keys, hps = T.make_runs(jax.random.key(int.from_bytes(os.urandom(4), "little")),
                            [tr.default_hparams()], n_seeds)  # fmt: skip
    runner = jax.block_until_ready(tr.jit_init(keys, hps))
    t0 = time.perf_counter()
    runner, _ = jax.block_until_ready(tr.jit_run_chunk(runner, chunk))  # compile + warm-up
    compile_s = time.perf_counter() - t0
    times, cpus, decs, ups = [], [], [], []
    for _ in range(reps):
        d0, u0 = np.asarray(runner.decisions).sum(), np.asarray(runner.learner.step).sum()
        (runner, _), dt, cpu = _timed(tr.jit_run_chunk, runner, chunk)
        times.append(dt)
        cpus.append(cpu)
        decs.append(np.asarray(runner.decisions).sum() - d0)
        ups.append(np.asarray(runner.learner.step).sum() - u0)
    dt = float(np.sum(times))
    out = {
        "n_seeds": n_seeds,
        "n_envs": cfg.n_envs,
        "replay_capacity": cfg.learner.replay.capacity,
        "chunk_iterations": chunk,
        "decisions_per_s": float(np.sum(decs)) / dt,
        "updates_per_s": float(np.sum(ups)) / dt,
        "decisions_per_update": float(np.sum(decs)) / max(float(np.sum(ups)), 1.0),
        "chunk_s": [float(t) for t in times],
        "chunk_cpu_s": [float(t) for t in cpus],
        "decisions_per_cpu_s": float(np.sum(decs)) / float(np.sum(cpus)),
        "updates_per_cpu_s": float(np.sum(ups)) / float(np.sum(cpus)),
        "compile_plus_first_chunk_s": compile_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if profile:
        one = jax.tree.map(lambda x: x[0], runner)
        out["profile"] = _profile(tr, env, one, chunk)
    return out


def _profile(tr, env, runner, n: int) -> dict:
    """Seconds per iteration of each part of an iteration, one seed (see module docstring)."""
    import jax
    import jax.numpy as jnp

    from qrainbow_jax import train as T

    st = T._Static(tr.cfg, env, *_modules(tr, runner), T._make_buffer(tr.cfg))
    params = env.default_params

    def env_only(r):
        def body(carry, k):
            obs, es = carry
            logits = jnp.where(obs.action_mask, 0.0, -jnp.inf)
            a = jax.random.categorical(k, logits).astype(jnp.int32)
            out = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k, tr.cfg.n_envs), es, a, params
            )
            return (out[0], out[1]), out[4]

        return jax.lax.scan(body, (r.obs, r.env_state), jax.random.split(r.key, n))

    def act_only(r):
        def body(carry, k):
            a = T.select(st, r, jnp.float32(0.1), k)
            return carry, a

        return jax.lax.scan(body, 0, jax.random.split(r.key, n))

    update_only = updates_scan(st, n)
    res = {}
    for name, fn in (("env_step", env_only), ("acting", act_only), ("update", update_only)):
        f = jax.jit(fn)
        jax.block_until_ready(f(runner))
        _, dt, cpu = _timed(f, runner)
        res[f"{name}_ms"] = 1e3 * dt / n
        res[f"{name}_cpu_ms"] = 1e3 * cpu / n
    return res


def updates_scan(st, n: int):
    """``runner -> ((learner, buffer), losses)``: ``n`` trainer updates in one scan (one run)."""
    import jax

    from qrainbow_jax import train as T

    def run(r):
        def body(carry, k):
            learner, buf = carry
            learner, buf, m = T._update_once(st, r.hparams, 0.5, k, learner, buf)
            return (learner, buf), m["loss"]

        return jax.lax.scan(body, (r.learner, r.buffer), jax.random.split(r.key, n))

    return run


def _modules(tr, runner):
    return runner.learner.spec.team_networks, runner.learner.spec.mixer


def _child(args) -> None:
    out = _measure(args.seeds[0], args.capacity, args.chunk, args.reps, args.profile)
    print("RESULT " + json.dumps(out))


def table(data: dict) -> str:
    """Markdown table of a ``train.json``: throughput per seed count and the gain of vmapping.

    "vs separate runs" = total decisions/s of the S-seed program / decisions/s of one seed:
    how many times faster S seeds train together than S one-seed runs back to back.
    """
    rows = data["runs"]
    base = rows[0]
    lines = [
        "| seeds | envs/seed | replay/seed | decisions/s (all seeds) | per seed | updates/s "
        "(all seeds) | vs separate runs | compile + first chunk (s) | peak RSS (MB) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        gain = r["decisions_per_s"] / (base["decisions_per_s"] / base["n_seeds"])
        lines.append(
            f"| {r['n_seeds']} | {r['n_envs']} | {r['replay_capacity']} "
            f"| {r['decisions_per_s']:.0f} | {r['decisions_per_s'] / r['n_seeds']:.1f} "
            f"| {r['updates_per_s']:.1f} | ×{gain:.1f} | {r['compile_plus_first_chunk_s']:.0f} "
            f"| {r['peak_rss_mb']:.0f} |"
        )
    prof = base.get("profile")
    if prof:
        lines += [
            "",
            f"1 seed, parts timed alone: env macro-step (8 envs) {prof['env_step_ms']:.1f} ms, "
            f"acting {prof['acting_ms']:.1f} ms, one learner update {prof['update_ms']:.1f} ms.",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.train_bench", description=__doc__)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 8, 64])
    p.add_argument("--capacity", type=int, default=None, help="replay capacity per seed")
    p.add_argument("--capacity-64", type=int, default=1000, help="capacity when seeds >= 32")
    p.add_argument("--chunk", type=int, default=100, help="iterations per timed chunk")
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--profile", action="store_true", help="time env step/acting/update (1 seed)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.child:
        _child(args)
        return
    rows = []
    for s in args.seeds:
        cap = args.capacity if s < 32 else args.capacity_64
        cmd = [sys.executable, "-m", "benchmarks.train_bench", "--child", "--seeds", str(s)]
        cmd += ["--chunk", str(args.chunk), "--reps", str(args.reps)]
        if cap is not None:
            cmd += ["--capacity", str(cap)]
        if args.profile and s == 1:
            cmd.append("--profile")
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
        if proc.returncode or not line:
            print(proc.stdout[-2000:], proc.stderr[-4000:], file=sys.stderr)
            raise SystemExit(f"benchmark child for {s} seeds failed")
        rows.append(json.loads(line[0][7:]))
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]
    per_seed_ratio = {
        str(r["n_seeds"]): (r["decisions_per_s"] / r["n_seeds"]) / base["decisions_per_s"]
        for r in rows
    }
    import jax

    result = {
        "scenario": SCENARIO,
        "runs": rows,
        "per_seed_throughput_vs_one_seed": per_seed_ratio,
        "_meta": {
            "machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
            "jax": jax.__version__,
            "backend": jax.default_backend(),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(table(result))
    if "profile" in base:
        print("profile (1 seed, ms per iteration):", json.dumps(base["profile"]))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
