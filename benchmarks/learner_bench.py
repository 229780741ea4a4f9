"""Learner throughput: gradient updates/s, batch 32, for every mixer, with and without PER.

``python -m benchmarks.learner_bench`` times one learner step = replay ``sample`` (uniform, or
prioritised with IS weights) + ``learner.update`` + ``set_priorities`` (PER only), one jitted
call with the learner and buffer states donated, ``--scan`` calls per repetition after a
warm-up call (compile time reported apart), median over ``--reps`` repetitions. Two network set-ups:

* ``robot``: 4 lifting robots, one shared ``QMapNet`` type (2 action channels), 24×24×5 local maps,
  a 24×24×5 global state map embedded by the mixer's CNN state encoder (256-d), actions
  2·24·24 = 1152; buffer of 1024 Mac-JERTs.
* ``smac``: 8 agents, ``MLPAgent`` (64 hidden; the learner's update is feed-forward only, so
  the PyMARL GRU over episode sequences is not benchmarked), obs 200, state 190, 14 actions;
  buffer of 4096 transitions.

Writes ``benchmarks/results/learner.json`` (with machine and jax info) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from qrainbow_jax import replay
from qrainbow_jax.config import preset
from qrainbow_jax.learner import HyperParams, build_mixer, init_learner, update
from qrainbow_jax.networks import MLPAgent, QMapNet
from qrainbow_jax.team import TeamNetworks
from qrainbow_jax.types import MacTransition

RESULTS = Path(__file__).parent / "results" / "learner.json"
MIXERS = ("qatten", "qmix", "vdn", "none")
BATCH = 32


def _item(key, n, obs_shape, state_shape, n_actions):
    ks = jax.random.split(key, 6)
    return MacTransition(
        obs=jax.random.uniform(ks[0], (n, *obs_shape)),
        state=jax.random.uniform(ks[1], state_shape),
        act=jax.random.randint(ks[2], (n,), 0, n_actions),
        decide=jnp.ones((n,), bool),
        rc=jax.random.normal(ks[3], ()),
        dur=jnp.int32(3),
        terminal=jnp.bool_(False),
        done_next=jax.random.uniform(ks[4], (n,)) < 0.5,
        avail_next=jnp.ones((n, n_actions), bool),
        next_obs=jax.random.uniform(ks[5], (n, *obs_shape)),
        next_state=jax.random.uniform(ks[1], state_shape),
    )


def setup(task: str, mixer: str, per: bool):
    if task == "robot":
        cfg = preset("qrainbow", mixer__kind=mixer, per=per)
        n, obs_shape, state_shape, n_actions, capacity = 4, (24, 24, 5), (24, 24, 5), 1152, 1024
        team = TeamNetworks((0, 0, 0, 0), (QMapNet(2, dueling=cfg.dueling),))
        mix = build_mixer(cfg, n, "map", cfg.network.state_embed_dim)
    else:
        cfg = preset("qrainbow", task="smac", mixer__kind=mixer, per=per, batch_size=BATCH)
        n, obs_shape, state_shape, n_actions, capacity = 8, (200,), (190,), 14, 4096
        team = MLPAgent(n_actions, hidden_dim=64, dueling=cfg.dueling)
        mix = build_mixer(cfg, n)
    make = replay.make_prioritised_buffer if per else None
    if per:
        buf = make(capacity, BATCH, alpha=cfg.replay.alpha, eps=cfg.replay.eps)
    else:
        buf = replay.make_uniform_buffer(capacity, BATCH)
    keys = jax.random.split(jax.random.key(0), capacity)
    items = jax.jit(jax.vmap(lambda k: _item(k, n, obs_shape, state_shape, n_actions)))(keys)
    state = buf.init(jax.tree.map(lambda x: x[0], items))
    state = jax.jit(buf.add)(state, items)
    example = jax.tree.map(lambda x: x[:BATCH], items)
    ls = init_learner(jax.random.key(1), cfg, team, mix, example)
    return cfg, buf, state, ls


def make_step(buf, hp: HyperParams, beta: float = 0.4):
    """One compiled learner step: sample → update → set_priorities (state donated)."""

    def step(ls, bstate, key):
        k_s, k_u = jax.random.split(key)
        sample = buf.sample(bstate, k_s, beta)
        ls, metrics, td_abs = update(ls, sample.items, sample.weights, k_u, hp)
        bstate = buf.set_priorities(bstate, sample.indices, td_abs)
        return ls, bstate, metrics["loss"]

    return jax.jit(step, donate_argnums=(0, 1))


def measure(task, mixer, per, scan_len, reps):
    cfg, buf, bstate, ls = setup(task, mixer, per)
    hp = HyperParams.from_config(cfg)
    step = make_step(buf, hp)
    t0 = time.perf_counter()
    ls, bstate, loss = step(ls, bstate, jax.random.key(2))
    jax.block_until_ready(loss)
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(reps):
        keys = jax.random.split(jax.random.key(3 + r), scan_len)
        t0 = time.perf_counter()
        for k in keys:
            ls, bstate, loss = step(ls, bstate, k)
        jax.block_until_ready(loss)
        times.append(time.perf_counter() - t0)
    ups = [scan_len / t for t in times]
    return {
        "updates_per_s": statistics.median(ups),
        "updates_per_s_min": min(ups),
        "updates_per_s_max": max(ups),
        "compile_plus_first_s": compile_s,
        "scan_len": scan_len,
        "reps": reps,
        "final_loss_finite": bool(jnp.isfinite(loss)),
    }


def machine_info():
    dev = jax.devices()[0]
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "batch": BATCH,
    }


def table(results) -> str:
    lines = [
        "| task | mixer | PER | updates/s (median) | min–max | compile + first (s) |",
        "|---|---|---|---|---|---|",
    ]
    for task, by_mixer in results.items():
        if task.startswith("_"):
            continue
        for mixer, by_per in by_mixer.items():
            for per, r in by_per.items():
                lines.append(
                    f"| {task} | {mixer} | {per} | {r['updates_per_s']:.1f} | "
                    f"{r['updates_per_s_min']:.1f}–{r['updates_per_s_max']:.1f} | "
                    f"{r['compile_plus_first_s']:.1f} |"
                )
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=["robot", "smac"], choices=["robot", "smac"])
    p.add_argument("--mixers", nargs="+", default=list(MIXERS), choices=list(MIXERS))
    p.add_argument("--per", nargs="+", default=["off", "on"], choices=["off", "on"])
    p.add_argument("--scan", type=int, default=20, help="updates per timed repetition")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    # Tasks not measured now keep their earlier rows (and the machine info they were taken with).
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    old_meta = results.pop("_meta", None)
    if old_meta is not None and set(results) - set(args.tasks):
        results[f"_meta_{'_'.join(sorted(set(results) - set(args.tasks)))}"] = old_meta
    results = {"_meta": machine_info(), **results}
    for task in args.tasks:
        results[task] = {}
        for mixer in args.mixers:
            results[task][mixer] = {}
            for per in args.per:
                r = measure(task, mixer, per == "on", args.scan, args.reps)
                results[task][mixer][per] = r
                print(
                    f"{task:5s} {mixer:6s} PER={per:3s} {r['updates_per_s']:8.1f} upd/s", flush=True
                )
    results["_meta"]["load_average_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(table(results))


if __name__ == "__main__":
    main()
