"""SMAC-style benchmark on JaxMARL SMAX: win-rate curves and a Table II (issue 6).

    python -m experiments.smac_curves [--quick] [--maps ...] [--algos ...] [--seeds 5]
        [--steps N] [--eval-every K] [--eval-episodes M] [--out DIR] [--resume]

Trains every algorithm on every map with ``--seeds`` seeds vmapped in one program, tests the
greedy policies on ``--eval-episodes`` episodes about every ``--eval-every`` env steps, and
writes ``OUT/smax_winrates.json`` (per map/algo/seed: the curve and the final test win rate,
plus the budget and the run time), ``OUT/smax_winrates.png`` (Fig. 2-like: mean and 95 %
bootstrap band, one panel per map) and ``OUT/smax_winrates.md`` (Table II-like: final win
rate mean ± 95 % bootstrap CI beside the paper's numbers).

2s_vs_1sc has a building (spine crawler), which SMAX lacks. Its stand-in is ``3m``: SMAC's
other "easy" map that every algorithm solves (the paper's 100/100/100 row), the smallest
SMAX map (3 marines vs 3 marines) and one without unit-type heterogeneity, as 2s_vs_1sc.

Checkpoints: after every test point the vmapped runner state of the current (map, algo) is
pickled to ``OUT/checkpoints/MAP__ALGO.pkl`` and finished runs are merged into the JSON, so
``--resume`` continues a killed or extended protocol (a larger ``--steps`` extends finished
runs from their last checkpoint). By default the replay buffers are left out (a few MB
instead of 0.5-1.4 GB per run; PyMARL does not save replay either): a resumed run refills its
buffer from empty, so it is not bit-identical to an uninterrupted one. ``--ckpt-replay`` saves
the buffers too.
Profiles: ``--quick`` (tests), the default CPU profile (``--steps 50000``) and the full
protocol (``--steps 2000000 --eval-every 10000 --eval-episodes 32 --batch 128``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import platform
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from experiments import stats

BOOTSTRAP_RESAMPLES = 2000  # per interval of the results tables

ALGOS = ("qrainbow", "qatten", "qmix", "vdn")
EXIT_NONFINITE = 3  # a loss went NaN or inf (the grid-world trainer's status too)
SEED_AXIS = "seed"  # the vmap axis over seeds (sequence.train_until: seed_axis)
MAPS = ("3s5z", "3s_vs_5z", "5m_vs_6m", "3m")
PAPER_MAP = {"3m": "2s_vs_1sc", "3s5z": "3s5z", "3s_vs_5z": "3s_vs_5z", "5m_vs_6m": "5m_vs_6m"}
# Qrainbow paper, Table II (SMAC test win rates, %)
PAPER = {
    "qrainbow": {"2s_vs_1sc": 100, "3s5z": 93, "3s_vs_5z": 93, "5m_vs_6m": 80},
    "qatten": {"2s_vs_1sc": 100, "3s5z": 88, "3s_vs_5z": 89, "5m_vs_6m": 61},
    "qmix": {"2s_vs_1sc": 100, "3s5z": 91, "3s_vs_5z": 64, "5m_vs_6m": 30},
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.smac_curves", description=__doc__)
    p.add_argument("--quick", action="store_true", help="tiny test profile (one map, 2 seeds)")
    p.add_argument("--maps", nargs="+", default=None, help=f"default {list(MAPS)}")
    p.add_argument("--algos", nargs="+", default=None, help=f"default {list(ALGOS)}")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, default=50_000, help="env steps per run (per seed)")
    p.add_argument(
        "--stop-at",
        type=int,
        default=None,
        help="stop training at this many env steps; the schedules (ε, β, buffer) still follow"
        " --steps, so a run stopped early resumes with the same compiled program",
    )
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--eval-episodes", type=int, default=32)
    p.add_argument("--envs", type=int, default=8, help="episodes collected per update")
    p.add_argument("--batch", type=int, default=32, help="episodes per update (PyMARL2: 128)")
    p.add_argument("--buffer", type=int, default=5000, help="replay capacity in episodes")
    p.add_argument("--eps-anneal", type=int, default=None, help="default min(100k, steps/2)")
    p.add_argument("--target-episodes", type=int, default=200, help="hard target period")
    p.add_argument(
        "--time-buckets",
        type=int,
        default=4,
        help="unroll lengths the learner picks from (T/k .. T; 1 = always the full T)",
    )
    p.add_argument("--agent", choices=("gru", "mlp"), default="gru")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a learner override for every algorithm (lr=5e-4, gamma=0.99, per=off); repeatable",
    )
    p.add_argument("--seed", type=int, default=0, help="base seed (seed k uses base + k)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--resume", action="store_true")
    p.add_argument(
        "--ckpt-replay",
        action="store_true",
        help="also pickle the replay buffers (exact resumption; 0.5-1.4 GB per run on the"
        " large maps). Default: params, optimiser, target, keys and counters only (a few MB);"
        " a resumed run refills its buffer from empty",
    )
    p.add_argument("--label", default=None, help="budget label stored with the results")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="only redraw the figure and table from OUT/smax_winrates.json",
    )
    args = p.parse_args(argv)
    problem = _problem(args)  # the values as given, before --quick replaces some of them
    if problem is not None:
        p.error(problem)  # exit status 2, before anything is written
    if args.quick:
        args.maps = args.maps or ["3m"]
        args.algos = args.algos or ["qrainbow"]
        args.seeds = min(args.seeds, 2)
        args.steps, args.eval_every, args.eval_episodes = 200, 100, 4
        args.envs, args.batch, args.buffer = 2, 2, 16
        args.time_buckets = 1  # one unroll length: compiles fastest (buckets: test_smax)
        args.label = args.label or "quick (test profile)"
    args.maps = args.maps or list(MAPS)
    args.algos = args.algos or list(ALGOS)
    args.stop_at = min(args.stop_at or args.steps, args.steps)
    return args


_AT_LEAST_ONE = (
    "seeds",
    "steps",
    "eval_every",
    "eval_episodes",
    "envs",
    "batch",
    "buffer",
    "target_episodes",
    "time_buckets",
)


def _problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the options (None: nothing). ``--stop-at`` and ``--eps-anneal`` may
    be left out (no early stop; the default schedule) but not set below 1."""
    from qrainbow_jax.smax import MAPS as SMAX_MAPS

    for m in args.maps or ():
        if m not in SMAX_MAPS:
            return f"--maps: {m!r} is not a SMAX map; allowed: {list(SMAX_MAPS)}"
    for a in args.algos or ():
        if a not in ALGOS:
            return f"--algos: {a!r} is not one of {list(ALGOS)}"
    for f in _AT_LEAST_ONE + ("stop_at", "eps_anneal"):
        value = getattr(args, f)
        if value is not None and value < 1:
            return f"--{f.replace('_', '-')}={value}: must be an integer >= 1"
    return _override_problem(args.set, args.algos or ALGOS)


def _override_problem(items: list[str], algos) -> str | None:
    """What is wrong with the ``--set`` items for any of ``algos`` (None: nothing)."""
    from qrainbow_jax.config import preset, with_overrides

    for a in algos:
        try:
            with_overrides(preset(a, task="smac"), *items)
        except (ValueError, TypeError) as e:
            return f"--set {' '.join(items)!r} for {a}: {e}"
    return None


def setup_jax() -> None:
    """Enable jax's persistent compilation cache in ``.cache/jax`` unless one is set already."""
    import jax

    if jax.config.jax_compilation_cache_dir:  # already set (e.g. by tests/conftest.py)
        return
    root = Path(__file__).resolve().parents[1]
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(root / ".cache" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def build(args: argparse.Namespace, map_name: str, algo: str):
    """(trainer, hyper-params) for one (map, algo) under ``args``."""
    from qrainbow_jax import sequence
    from qrainbow_jax.config import preset, with_overrides
    from qrainbow_jax.smax import make_env

    env = make_env(map_name)
    cfg = preset(
        algo,
        task="smac",
        network__agent=args.agent,
        replay__batch_size=args.batch,
        target_period=args.target_episodes,
    )
    cfg = with_overrides(cfg, *args.set)
    # no more slots than episodes of >= 20 steps fit in the budget (FIFO beyond that)
    capacity = max(args.batch, args.envs, min(args.buffer, args.steps // 20 + args.envs))
    anneal = args.eps_anneal or max(1, min(100_000, args.steps // 2))
    updates = max(1, args.steps // (args.envs * env.episode_limit // 2))
    settings = sequence.LoopSettings(
        n_envs=args.envs,
        capacity=capacity,
        epsilon_anneal_steps=anneal,
        total_updates=updates,
        time_buckets=getattr(args, "time_buckets", 4),
    )
    return sequence.build_trainer(cfg, env, settings)


def _ckpt_path(args, map_name: str, algo: str) -> Path:
    return args.out / "checkpoints" / f"{map_name}__{algo}.pkl"


_CKPT_MAGIC = b"qrainbow-smax-ckpt-1\n"


def _save(path: Path, payload: dict) -> None:
    """Write ``payload`` atomically as magic line + SHA-256 of the pickle + the pickle."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = pickle.dumps(payload)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        f.write(_CKPT_MAGIC + hashlib.sha256(data).digest() + data)
    os.replace(tmp, path)


def _load(path: Path) -> dict:
    """The payload :func:`_save` wrote; SystemExit naming the file if it is damaged (its
    checksum does not match) or not one of these checkpoints, before anything is unpickled."""
    raw = path.read_bytes()
    n = len(_CKPT_MAGIC)
    head, digest, data = raw[:n], raw[n : n + 32], raw[n + 32 :]
    if head != _CKPT_MAGIC:
        raise SystemExit(f"{path}: not a smac_curves checkpoint; delete it to start the run over")
    if hashlib.sha256(data).digest() != digest:
        raise SystemExit(
            f"{path}: damaged checkpoint (checksum mismatch); delete it to start the run over"
        )
    return pickle.loads(data)


def run_one(args: argparse.Namespace, map_name: str, algo: str) -> dict:
    """Train and test one (map, algo) over vmapped seeds; returns its JSON record."""
    import jax

    from qrainbow_jax import sequence
    from qrainbow_jax.learner import HyperParams

    trainer = build(args, map_name, algo)
    hp = HyperParams.from_config(trainer.cfg)  # an argument: lr=... reuses the compiled program
    step = jax.jit(
        jax.vmap(
            lambda runner, target, hp: sequence.train_and_evaluate(
                trainer, runner, target, args.eval_episodes, hp, seed_axis=SEED_AXIS
            ),
            in_axes=(0, None, None),
            axis_name=SEED_AXIS,
        ),
        donate_argnums=0,
    )
    path = _ckpt_path(args, map_name, algo)
    ck = None
    if args.resume and path.exists():
        ck = _load(path)
    if ck is not None and ck["seeds"] == args.seeds:
        keys = jax.random.split(jax.random.key(args.seed), args.seeds)
        fresh = jax.vmap(partial(sequence.init_runner, trainer))(keys)
        has_replay = ck.get("replay", True)
        runner = _unpack(_template(trainer, args, has_replay), ck["runner"])
        if not has_replay:  # replay contents were not saved: refill from empty
            runner = runner.replace(buffer=fresh.buffer)
        del fresh
        points, wall, compile_s = ck["points"], ck["train_wall_s"], ck["compile_s"]
        print(f"[{map_name}/{algo}] resumed at {points[-1]['env_steps']}", flush=True)
    else:
        keys = jax.random.split(jax.random.key(args.seed), args.seeds)
        runner = jax.vmap(partial(sequence.init_runner, trainer))(keys)
        points, wall, compile_s = [], 0.0, None
    if compile_s is None:
        t0 = time.perf_counter()
        step_c = step.lower(runner, np.int32(0), hp).compile()
        compile_s = time.perf_counter() - t0
    else:
        step_c = step
    done = int(np.min(np.asarray(runner.env_steps)))
    while done < args.stop_at:
        target = min(args.stop_at, (done // args.eval_every + 1) * args.eval_every)
        t0 = time.perf_counter()
        runner, m = step_c(runner, np.int32(target), hp)
        m = jax.device_get(m)
        wall += time.perf_counter() - t0
        steps = np.asarray(runner.env_steps)
        done = int(steps.min())
        _stop_if_diverged(m, map_name, algo, args, done, path)
        points.append(_point(steps, m))
        print(
            f"[{map_name}/{algo}] steps {done} test win {np.mean(m['test_win_rate']):.2f} "
            f"loss {np.nanmean(m['loss']):.3f} ({wall:.0f}s)",
            flush=True,
        )
        saved = runner if args.ckpt_replay else runner.replace(buffer=None)
        payload = dict(runner=_pack(saved), points=points, train_wall_s=wall)
        _save(path, dict(payload, compile_s=compile_s, seeds=args.seeds, replay=args.ckpt_replay))
    return _record(args, points, wall, compile_s, runner)


def _stop_if_diverged(m: dict, map_name: str, algo: str, args, done: int, path: Path) -> None:
    """Exit with status 3, before saving anything of this stretch, when any seed's loss was
    NaN or inf; the checkpoint on disk (if any) is the last good one."""
    bad = np.flatnonzero(np.asarray(m["nonfinite_updates"]) > 0)
    if bad.size == 0:
        return
    seeds = [args.seed + int(k) for k in bad]
    good = path if path.exists() else "none (no checkpoint was saved yet)"
    print(
        f"error: [{map_name}/{algo}] non-finite loss (NaN or inf) for seed(s) {seeds} in the "
        f"stretch ending at {done} env steps; the run is stopped and this stretch was not "
        f"saved; last good checkpoint: {good}",
        file=sys.stderr,
        flush=True,
    )
    raise SystemExit(EXIT_NONFINITE)


def _is_key(x) -> bool:
    import jax

    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _pack(runner) -> list[np.ndarray]:
    """Host copies of every leaf (typed PRNG keys as their key data)."""
    import jax

    leaves = jax.tree.leaves(runner)
    return [np.asarray(jax.random.key_data(x) if _is_key(x) else x) for x in leaves]


def _unpack(template, leaves: list[np.ndarray]):
    import jax

    t_leaves, treedef = jax.tree.flatten(template)
    out = [
        jax.random.wrap_key_data(v) if _is_key(t) else jax.numpy.asarray(v, t.dtype)
        for t, v in zip(t_leaves, leaves, strict=True)
    ]
    return jax.tree.unflatten(treedef, out)


def _template(trainer, args, with_replay: bool = True):
    import jax

    from qrainbow_jax import sequence

    keys = jax.random.split(jax.random.key(0), args.seeds)
    shapes = jax.eval_shape(jax.vmap(partial(sequence.init_runner, trainer)), keys)
    return shapes if with_replay else shapes.replace(buffer=None)


def _point(steps: np.ndarray, m: dict) -> dict:
    return {
        "env_steps": int(steps.min()),
        "env_steps_per_seed": steps.tolist(),
        "test_win_rate": np.asarray(m["test_win_rate"]).tolist(),
        "test_return": np.asarray(m["test_return"]).tolist(),
        "loss": np.asarray(m["loss"]).tolist(),
        "updates": np.asarray(m["updates"]).tolist(),
        "epsilon": np.asarray(m["epsilon"]).tolist(),
    }


def _record(args, points: list[dict], wall: float, compile_s: float, runner) -> dict:
    steps = np.asarray(runner.env_steps)
    seeds = []
    for k in range(args.seeds):
        seeds.append(
            {
                "seed": args.seed + k,
                "curve": {
                    "env_steps": [p["env_steps_per_seed"][k] for p in points],
                    "test_win_rate": [p["test_win_rate"][k] for p in points],
                    "test_return": [p["test_return"][k] for p in points],
                },
                "final_test_win_rate": points[-1]["test_win_rate"][k],
            }
        )
    return {
        "seeds": seeds,
        "train_wall_s": wall,
        "compile_s": compile_s,
        "env_steps_per_s_per_seed": float(steps.mean() / max(wall, 1e-9)),
        "env_steps_per_s_total": float(steps.sum() / max(wall, 1e-9)),
    }


# --------------------------------------------------------------------------------------------
# outputs


def _table(results: dict, key: str, scale: float, fmt: str, with_paper: bool) -> list[str]:
    """Markdown rows of ``key`` (a per-seed final value) as mean [95 % CI] per map/algo."""
    rng = np.random.default_rng(0)
    runs = results["runs"]
    maps = [m for m in MAPS if m in runs] + [m for m in runs if m not in MAPS]
    algos = [a for a in ALGOS if any(a in runs[m] for m in maps)]
    head = "| algorithm | " + " | ".join(f"{m} ({PAPER_MAP.get(m, m)})" for m in maps) + " |"
    lines = [head, "|" + "---|" * (len(maps) + 1)]
    for a in algos:
        cells = []
        for m in maps:
            if a not in runs[m]:
                cells.append("–")
                continue
            x = scale * np.array([_final(s, key) for s in runs[m][a]["seeds"]])
            lo, hi = stats.bootstrap_ci(x, rng, BOOTSTRAP_RESAMPLES)
            paper = PAPER.get(a, {}).get(PAPER_MAP.get(m, m)) if with_paper else None
            ref = f" (paper {paper})" if paper is not None else ""
            at = runs[m][a].get("stopped_at", runs[m][a].get("steps", 0))
            cells.append(f"{x.mean():{fmt}} [{lo:{fmt}}, {hi:{fmt}}] @{at / 1000:g}k{ref}")
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    return lines


def _final(seed_rec: dict, key: str) -> float:
    return seed_rec["final_test_win_rate"] if key == "win" else seed_rec["curve"][key][-1]


def write_table(results: dict, path: Path) -> str:
    lines = _table(results, "win", 100.0, ".0f", True)
    ret = _table(results, "test_return", 1.0, ".2f", False)
    b = results["budget"]
    text = (
        f"Final greedy test win rate (%), mean [95 % bootstrap CI] over {b['seeds']} seeds, "
        "after the env steps per seed given by @ in each cell; schedules (ε, β, buffer) planned "
        f"for {b['steps']} steps ({b['label']}); paper = Qrainbow Table II on SMAC "
        "(column header: SMAX map (SMAC map)).\n\n" + "\n".join(lines) + "\n\n"
        "Final greedy test return (SMAX team reward: enemy health removed + 1 for a win, at "
        "most 2), mean [95 % CI]:\n\n" + "\n".join(ret) + "\n"
    )
    path.write_text(text)
    return text


def write_figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    runs = results["runs"]
    maps = [m for m in MAPS if m in runs] + [m for m in runs if m not in MAPS]
    fig, axes = plt.subplots(1, len(maps), figsize=(4 * len(maps), 3.2), squeeze=False)
    for ax, m in zip(axes[0], maps, strict=True):
        for a, rec in runs[m].items():
            steps = np.array(
                [
                    np.mean(x)
                    for x in zip(*[s["curve"]["env_steps"] for s in rec["seeds"]], strict=True)
                ]
            )
            wins = 100 * np.array([s["curve"]["test_win_rate"] for s in rec["seeds"]])
            lo, hi = stats.bootstrap_ci(wins, rng, BOOTSTRAP_RESAMPLES)
            ax.plot(steps, wins.mean(0), label=a)
            ax.fill_between(steps, lo, hi, alpha=0.2)
        ax.set_title(f"{m} (for {PAPER_MAP.get(m, m)})")
        ax.set_xlabel("env steps")
        ax.set_ylim(-2, 102)
    axes[0][0].set_ylabel("test win rate (%)")
    axes[0][-1].legend(fontsize=8)
    fig.suptitle(f"SMAX, {results['budget']['label']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _merge(jpath: Path, results: dict, m, a, rec) -> dict:
    """Re-read the JSON under a file lock, add one run record, write it back atomically.

    Several invocations (e.g. one per map, run side by side) can share one ``--out``.
    """
    import fcntl

    with open(jpath.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        runs = json.loads(jpath.read_text())["runs"] if jpath.exists() else {}
        for mm, per in results["runs"].items():
            for aa, r in per.items():
                runs.setdefault(mm, {}).setdefault(aa, r)
        if rec is not None:
            runs.setdefault(m, {})[a] = rec
        results = dict(results, runs=runs)
        tmp = jpath.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(results, indent=1))
        os.replace(tmp, jpath)
    return results


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    setup_jax()
    args.out.mkdir(parents=True, exist_ok=True)
    jpath = args.out / "smax_winrates.json"
    if args.report_only:
        results = json.loads(jpath.read_text())
        write_table(results, args.out / "smax_winrates.md")
        write_figure(results, args.out / "smax_winrates.png")
        return results
    results = {"runs": {}}
    if args.resume and jpath.exists():
        results = json.loads(jpath.read_text())
    label = args.label or f"CPU budget {args.steps} env steps"
    results["budget"] = {
        "label": label,
        "steps": args.steps,
        "stop_at": args.stop_at,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "seeds": args.seeds,
        "envs": args.envs,
        "batch": args.batch,
        "buffer": args.buffer,
        "target_episodes": args.target_episodes,
        "eps_anneal": args.eps_anneal or max(1, min(100_000, args.steps // 2)),
        "agent": args.agent,
        "time_buckets": args.time_buckets,
        "set": args.set,
    }
    results["command"] = "python -m experiments.smac_curves " + " ".join(argv or sys.argv[1:])
    results["machine"] = f"{platform.machine()} {os.cpu_count()} CPUs, {platform.python_version()}"
    results["stand_in"] = {"2s_vs_1sc": "3m"}
    t_all = time.perf_counter()
    for m in args.maps:
        for a in args.algos:
            prev = results["runs"].get(m, {}).get(a)
            if args.resume and prev and prev.get("stopped_at", 0) >= args.stop_at:
                continue
            rec = run_one(args, m, a)
            rec["steps"] = args.steps
            rec["stopped_at"] = args.stop_at
            rec["command"] = results["command"]
            results = _merge(jpath, results, m, a, rec)
    results["last_invocation_wall_s"] = time.perf_counter() - t_all
    results = _merge(jpath, results, None, None, None)
    write_table(results, args.out / "smax_winrates.md")
    write_figure(results, args.out / "smax_winrates.png")
    return results


if __name__ == "__main__":
    main()
