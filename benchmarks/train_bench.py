"""End-to-end training throughput: robot decisions/s and updates/s for vmapped seeds.

``python -m benchmarks.train_bench`` trains Qrainbow (the ``make train`` configuration of
:func:`bench_config`) on ``4L-SmallEmpty`` with 1, 8 and 64 seeds in one compiled program
each, after a warm-up chunk that passes the learning start, and times whole chunks
(``Trainer.jit_run_chunk``; compile time reported apart). ``--profile`` also times the parts
of an iteration separately for one seed: the vmapped env macro-step alone (random actions),
decentralised action selection alone, and one learner update (sample + decode + update + PER
priorities). Results go to ``benchmarks/results/train.json`` and a table is printed.

``--updates-per-iteration none 2.75`` times each seed count under both update schedules
(``TrainConfig.updates_per_iteration``: one update per ``train_freq`` decisions of each run, or
a fixed count per iteration shared by all runs); the schedules' programs are built in the same
process and their timed chunks alternate, so a slow spell of this shared machine falls on both
alike. Each row also gives the share of CPU time the hypervisor gave elsewhere while its chunks
ran (``/proc/stat`` steal), to tell a disturbed measurement.

Each seed count runs in its own subprocess (peak memory ``ru_maxrss`` is its own, for all its
schedules together). Replay capacity is reduced for many seeds (``--capacity-64``) to fit the
machine's memory.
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
from collections.abc import Sequence
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "train.json"
SCENARIO = "4L-SmallEmpty"


def bench_config(
    capacity: int | None = None, n_envs: int = 8, updates_per_iteration: float | None = None
):
    """The ``make train`` configuration (TrainConfig) with an optional replay capacity and
    update schedule (``TrainConfig.updates_per_iteration``)."""
    from qrainbow_jax.config import preset
    from qrainbow_jax.train import TrainConfig

    overrides = {}
    if capacity is not None:
        overrides["replay__capacity"] = capacity
    return TrainConfig(
        learner=preset("qrainbow", **overrides),
        n_envs=n_envs,
        updates_per_iteration=updates_per_iteration,
    )


def _timed(fn, *args):
    """(output, wall seconds, process CPU seconds)."""
    import jax

    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0, time.process_time() - c0


def _steal_jiffies() -> float | None:
    """CPU time the hypervisor gave to other machines (``/proc/stat`` steal), or None."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return float(fields[8])
    except (OSError, IndexError, ValueError):
        return None


def _build(n_seeds: int, capacity: int | None, chunk: int, upi: float | None):
    """(trainer, env, runner after a compile + warm-up chunk, seconds that took)."""
    import jax

    import gridworld
    from qrainbow_jax import train as T

    env = gridworld.make(SCENARIO)
    cfg = bench_config(capacity, updates_per_iteration=upi)
    cfg = dataclasses.replace(cfg, learning_starts=8 * cfg.n_envs)
    team, mixer = T.build_networks(cfg.learner, env.robot_types, env.n_action_channels)
    tr = T.make_trainer(cfg, env, env.default_params, team, mixer)
    keys, hps = T.make_runs(jax.random.key(int.from_bytes(os.urandom(4), "little")),
                            [tr.default_hparams()], n_seeds)  # fmt: skip
    runner = jax.block_until_ready(tr.jit_init(keys, hps))
    t0 = time.perf_counter()
    runner, _ = jax.block_until_ready(tr.jit_run_chunk(runner, chunk))  # compile + warm-up
    return tr, env, runner, time.perf_counter() - t0


def _measure(
    n_seeds: int,
    capacity: int | None,
    chunk: int,
    reps: int,
    profile: bool,
    schedules: Sequence[float | None] = (None,),
) -> list[dict]:
    """One row per update schedule; their timed chunks alternate (A B A B ...), so that a slow
    spell of the machine falls on every schedule alike."""
    import jax
    import numpy as np

    jax.config.update("jax_enable_compilation_cache", False)
    built = [_build(n_seeds, capacity, chunk, upi) for upi in schedules]
    runners = [b[2] for b in built]
    log = [{"s": [], "cpu": [], "dec": [], "up": [], "trips": [], "steal": []} for _ in schedules]
    for _ in range(reps):
        for i, (tr, _, _, _) in enumerate(built):
            r = runners[i]
            d0, u0 = np.asarray(r.decisions).sum(), np.asarray(r.learner.step).sum()
            st0 = _steal_jiffies()
            (r, metrics), dt, cpu = _timed(tr.jit_run_chunk, r, chunk)
            st1 = _steal_jiffies()
            if np.asarray(tr.done(r)).any():  # a finished run stands still: no longer timed
                raise SystemExit(
                    f"a run reached total_decisions={tr.cfg.total_decisions} during the "
                    "benchmark; use fewer --reps or a smaller --chunk"
                )
            runners[i] = r
            rec = log[i]
            rec["s"].append(dt)
            rec["cpu"].append(cpu)
            rec["dec"].append(np.asarray(r.decisions).sum() - d0)
            rec["up"].append(np.asarray(r.learner.step).sum() - u0)
            rec["trips"].append(np.asarray(metrics.n_updates).max(axis=0).sum())  # [R, T]
            if st0 is not None and st1 is not None:  # jiffies are 1/100 s per core
                rec["steal"].append((st1 - st0) / 100.0 / (dt * (os.cpu_count() or 1)))
    rows = []
    for i, (upi, (tr, env, _, compile_s), rec, r) in enumerate(
        zip(schedules, built, log, runners, strict=True)
    ):
        dt, decs, ups = float(np.sum(rec["s"])), float(np.sum(rec["dec"])), float(np.sum(rec["up"]))
        row = {
            "n_seeds": n_seeds,
            "updates_per_iteration": upi,
            "n_envs": tr.cfg.n_envs,
            "replay_capacity": tr.cfg.learner.replay.capacity,
            "chunk_iterations": chunk,
            "decisions_per_s": decs / dt,
            "updates_per_s": ups / dt,
            "decisions_per_update": decs / max(ups, 1.0),
            "decisions_per_iteration_per_seed": decs / (reps * chunk * n_seeds),
            # update-loop trips (the busiest run's count; every run is computed on each trip)
            # per update a run needed: 1.0 when all runs do the same number per iteration
            "loop_trips_per_update": float(np.sum(rec["trips"])) / max(ups / n_seeds, 1.0),
            "chunk_s": [float(t) for t in rec["s"]],
            "chunk_cpu_s": [float(t) for t in rec["cpu"]],
            "steal_share": float(np.mean(rec["steal"])) if rec["steal"] else None,
            "decisions_per_cpu_s": decs / float(np.sum(rec["cpu"])),
            "updates_per_cpu_s": ups / float(np.sum(rec["cpu"])),
            "compile_plus_first_chunk_s": compile_s,
            # of the whole child process, which holds every schedule's program and state
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
        if profile and i == 0:  # the parts of an iteration: one schedule is enough
            one = jax.tree.map(lambda x: x[0], r)
            row["profile"] = _profile(tr, env, one, chunk)
        rows.append(row)
    return rows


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

    update_only = updates_loop(st, n)
    res = {}
    for name, fn in (("env_step", env_only), ("acting", act_only), ("update", update_only)):
        f = jax.jit(fn)
        jax.block_until_ready(f(runner))
        _, dt, cpu = _timed(f, runner)
        res[f"{name}_ms"] = 1e3 * dt / n
        res[f"{name}_cpu_ms"] = 1e3 * cpu / n
    return res


def updates_loop(st, n: int):
    """``runner -> (learner, loss sums)``: ``n`` updates through the trainer's own update loop
    (``T.run_updates``, one run), which keeps the stored records out of its carry. Only the
    learner and the sums come back, so the call does not copy the replay array either."""
    import jax.numpy as jnp

    from qrainbow_jax import train as T

    def run(r):
        out, sums, _ = T.run_updates(st, r, jnp.int32(n), jnp.float32(0.5), r.key)
        return out.learner, sums

    return run


def _modules(tr, runner):
    return runner.learner.spec.team_networks, runner.learner.spec.mixer


def _schedule(text: str) -> float | None:
    if text.strip().lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give 'none' or a number > 0")
    return value


def _label(upi: float | None) -> str:
    return "per decisions" if upi is None else f"{upi:g} per iteration"


def _percent(share: float | None) -> str:
    return "–" if share is None else f"{100 * share:.0f}%"


def _baseline(rows: list[dict], row: dict) -> dict:
    """The row with the fewest seeds (one, normally) of ``row``'s update schedule."""
    same = [r for r in rows if r.get("updates_per_iteration") == row.get("updates_per_iteration")]
    return min(same, key=lambda r: r["n_seeds"])


def _run_child(args, n_seeds: int) -> list[dict]:
    cap = args.capacity if n_seeds < 32 else args.capacity_64
    cmd = [sys.executable, "-m", "benchmarks.train_bench", "--child", "--seeds", str(n_seeds)]
    cmd += ["--chunk", str(args.chunk), "--reps", str(args.reps), "--updates-per-iteration"]
    cmd += ["none" if u is None else repr(u) for u in args.updates_per_iteration]
    if cap is not None:
        cmd += ["--capacity", str(cap)]
    if args.profile and n_seeds == 1:
        cmd.append("--profile")
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode or not line:
        print(proc.stdout[-2000:], proc.stderr[-4000:], file=sys.stderr)
        raise SystemExit(f"benchmark child for {n_seeds} seeds failed")
    return json.loads(line[0][7:])


def _child(args) -> None:
    rows = _measure(
        args.seeds[0], args.capacity, args.chunk, args.reps, args.profile,
        args.updates_per_iteration,
    )  # fmt: skip
    print("RESULT " + json.dumps(rows))


def table(data: dict) -> str:
    """Markdown table of a ``train.json``: throughput per seed count and the gain of vmapping.

    "vs separate runs" = total decisions/s of the S-seed program / decisions/s of one seed with
    the same update schedule: how many times faster S seeds train together than S one-seed
    runs back to back. "loop trips / update": update-loop trips per update a run needed (the
    busiest run sets the trips and every run is computed on each).
    """
    rows = data["runs"]
    lines = [
        "| update schedule | seeds | envs/seed | replay/seed | decisions/s (all seeds) | per seed "
        "| updates/s (all seeds) | loop trips / update | vs separate runs "
        "| compile + first chunk (s) | peak RSS (MB) | CPU stolen |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        base = _baseline(rows, r)
        gain = r["decisions_per_s"] / (base["decisions_per_s"] / base["n_seeds"])
        trips = r.get("loop_trips_per_update")
        lines.append(
            f"| {_label(r.get('updates_per_iteration'))} | {r['n_seeds']} | {r['n_envs']} "
            f"| {r['replay_capacity']} | {r['decisions_per_s']:.0f} "
            f"| {r['decisions_per_s'] / r['n_seeds']:.1f} | {r['updates_per_s']:.1f} "
            f"| {'–' if trips is None else f'{trips:.2f}'} | ×{gain:.2f} "
            f"| {r['compile_plus_first_chunk_s']:.0f} | {r['peak_rss_mb']:.0f} "
            f"| {_percent(r.get('steal_share'))} |"
        )
    prof = next((r["profile"] for r in rows if "profile" in r), None)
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
    p.add_argument(
        "--updates-per-iteration",
        type=_schedule,
        nargs="+",
        default=[None],
        help="update schedules to time, each for every seed count: 'none' (one update per "
        "train_freq decisions of each run) or a number (TrainConfig.updates_per_iteration)",
    )
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.child:
        _child(args)
        return
    rows = []
    for s in args.seeds:
        for row in _run_child(args, s):
            rows.append(row)
            print(json.dumps(row), flush=True)
    rows.sort(key=lambda r: (r["updates_per_iteration"] is not None, r["n_seeds"]))
    per_seed_ratio = {
        f"{_label(r['updates_per_iteration'])}/{r['n_seeds']}": (
            r["decisions_per_s"] / r["n_seeds"]
        )
        / _baseline(rows, r)["decisions_per_s"]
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
    prof = [r["profile"] for r in rows if "profile" in r]
    if prof:
        print("profile (1 seed, ms per iteration):", json.dumps(prof[0]))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
