"""Grid-world throughput: robot decisions/s and primitive steps/s under ``jit(vmap)``.

``python -m benchmarks.env_bench`` measures, for each scenario and number of parallel
environments, a compiled ``lax.scan`` of ``env.step`` calls with the random policy (uniform over
each robot's legal actions, sampled inside the compiled loop, as the reference's random-policy
figures). Each configuration runs in its own subprocess so that its peak resident memory
(``ru_maxrss``) is its own. Timings are taken after compilation (compile time reported apart),
with the persistent compilation cache off, over several repetitions; the median is reported with
the min–max range. Results go to ``benchmarks/results/env.json``:
``{"<scenario>": {"<n_envs>": {"decisions_per_s", "primitive_steps_per_s", "sim_steps_per_s",
"compile_s", "peak_rss_mb", ...}}, "_meta": {machine, jax, ...}}``.

"Decisions" are robot decisions (a robot receiving a new macro-action: ``obs.decide`` summed
over the steps), the reference's unit (one robot per ``env.step`` there). "Primitive steps" are
grid-world steps (``info["duration"]``, summed over environments); "sim steps" the same in the
reference's 1/240 s steps (``info["sim_steps"]``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

DEFAULT_SCENARIOS = ("4L-SmallEmpty", "4L-LargeDoors")
DEFAULT_N_ENVS = (1, 64, 512)
RESULTS = Path(__file__).parent / "results" / "env.json"
# Reference (pybullet, one process, measured on this kind of 2-core machine).
REFERENCE_DECISIONS_PER_S = {"4L-SmallEmpty": (9.0, 9.7), "4L-LargeDoors": (7.0, 7.0)}
REFERENCE_SIM_STEPS_PER_S = {"4L-SmallEmpty": (270.0, 290.0), "4L-LargeDoors": (300.0, 300.0)}


def _measure(
    scenario: str, n_envs: int, scan_len: int, reps: int, min_rep_s: float
) -> dict[str, float]:
    """Run in the child: compile, warm up, then time ``reps`` repetitions."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_compilation_cache", False)
    import gridworld
    from gridworld.policies import random_policy

    env = gridworld.make(scenario)
    params = env.default_params

    def rollout(key, obs, state):
        def one(carry, _):
            key, obs, state = carry
            key, k_pol, k_step = jax.random.split(key, 3)
            actions = random_policy(k_pol, obs, state, env)
            obs2, state2, _, term, trunc, info = env.step(k_step, state, actions, params)
            stats = (
                obs.decide.sum(dtype=jnp.int32),
                jnp.asarray(info["duration"], jnp.int32),
                jnp.asarray(info["sim_steps"], jnp.float32),
                (term | trunc).astype(jnp.int32),
            )
            return (key, obs2, state2), stats

        (key, obs, state), (dec, dur, sim, ends) = jax.lax.scan(
            one, (key, obs, state), None, length=scan_len
        )
        return key, obs, state, dec.sum(), dur.sum(), sim.sum(), ends.sum()

    batched = jax.jit(jax.vmap(rollout))
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    keys = jax.random.split(jax.random.key(int.from_bytes(os.urandom(4), "little")), 2 * n_envs)
    obs, state = jax.block_until_ready(reset(keys[:n_envs], params))
    loop_keys = keys[n_envs:]

    t0 = time.perf_counter()
    compiled = batched.lower(loop_keys, obs, state).compile()
    compile_s = time.perf_counter() - t0

    carry = jax.block_until_ready(compiled(loop_keys, obs, state))  # warm-up run
    rates_dec, rates_prim, rates_sim, wall_total, episodes = [], [], [], 0.0, 0
    for _ in range(reps):
        n_dec = n_prim = 0
        n_sim = 0.0
        start = time.perf_counter()
        while True:
            out = jax.block_until_ready(compiled(*carry[:3]))
            carry = out
            n_dec += int(out[3].sum())
            n_prim += int(out[4].sum())
            n_sim += float(out[5].sum())
            episodes += int(out[6].sum())
            elapsed = time.perf_counter() - start
            if elapsed >= min_rep_s:
                break
        wall_total += elapsed
        rates_dec.append(n_dec / elapsed)
        rates_prim.append(n_prim / elapsed)
        rates_sim.append(n_sim / elapsed)
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "decisions_per_s": statistics.median(rates_dec),
        "decisions_per_s_range": [min(rates_dec), max(rates_dec)],
        "primitive_steps_per_s": statistics.median(rates_prim),
        "primitive_steps_per_s_range": [min(rates_prim), max(rates_prim)],
        "sim_steps_per_s": statistics.median(rates_sim),
        "sim_steps_per_decision": statistics.median(rates_sim)
        / max(statistics.median(rates_dec), 1e-9),
        "compile_s": compile_s,
        "peak_rss_mb": peak_kb / 1024.0,
        "scan_len": scan_len,
        "reps": reps,
        "measured_s": wall_total,
        "episodes_ended": episodes,
    }


def _child(args: argparse.Namespace) -> None:
    result = _measure(args.scenario[0], args.n_envs[0], args.scan_len, args.reps, args.min_rep_s)
    print("RESULT " + json.dumps(result), flush=True)


def _run_config(scenario: str, n_envs: int, args: argparse.Namespace) -> dict[str, float]:
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.env_bench",
        "--child",
        "--scenario",
        scenario,
        "--n-envs",
        str(n_envs),
        "--scan-len",
        str(args.scan_len),
        "--reps",
        str(args.reps),
        "--min-rep-s",
        str(args.min_rep_s),
    ]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, cwd=Path(__file__).parents[1], check=False
    )
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(
        f"benchmark child {scenario} n_envs={n_envs} failed (rc {proc.returncode}):\n"
        f"{proc.stderr[-3000:]}"
    )


def _meta() -> dict[str, object]:
    import jax

    try:
        cpu = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        cpu = platform.processor()
    return {
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": platform.machine(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "note": "shared, noisy machine; medians of several repetitions after compilation; "
        "random policy sampled inside the compiled loop; persistent compile cache off",
    }


def markdown(results: dict[str, dict[str, dict[str, float]]]) -> str:
    """The README table: one row per (scenario, n_envs), beside the reference's figures."""
    lines = [
        "| scenario | parallel envs | robot decisions/s | × reference | primitive steps/s "
        "| sim steps/s (1/240 s) | compile (s) | peak RSS (MB) | reference decisions/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for scenario, per_n in results.items():
        if scenario.startswith("_"):
            continue
        lo, hi = REFERENCE_DECISIONS_PER_S.get(scenario, (float("nan"), float("nan")))
        ref = f"{lo:g}–{hi:g}" if lo != hi else f"{lo:g}"
        for n, r in per_n.items():
            ratio = r["decisions_per_s"] / ((lo + hi) / 2)
            d_lo, d_hi = r["decisions_per_s_range"]
            lines.append(
                f"| {scenario} | {n} | {r['decisions_per_s']:,.0f} ({d_lo:,.0f}–{d_hi:,.0f}) "
                f"| {ratio:,.0f}× | {r['primitive_steps_per_s']:,.0f} "
                f"| {r['sim_steps_per_s']:,.0f} | {r['compile_s']:.1f} "
                f"| {r['peak_rss_mb']:,.0f} | {ref} (pybullet, 1 process) |"
            )
    return "\n".join(lines)


def _positive(kind: type, name: str):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name} must be a {kind.__name__}, got {text!r}"
            ) from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text!r}")
        return value

    return parse


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.env_bench",
        description="Grid-world robot decisions/s and primitive steps/s for 1, 64 and 512 "
        "parallel environments (after compilation); writes benchmarks/results/env.json.",
    )
    parser.add_argument("--scenario", nargs="+", default=list(DEFAULT_SCENARIOS))
    parser.add_argument(
        "--n-envs", nargs="+", type=_positive(int, "--n-envs"), default=list(DEFAULT_N_ENVS)
    )
    parser.add_argument(
        "--scan-len", type=_positive(int, "--scan-len"), default=64, help="env steps per call"
    )
    parser.add_argument("--reps", type=_positive(int, "--reps"), default=3)
    parser.add_argument(
        "--min-rep-s",
        type=_positive(float, "--min-rep-s"),
        default=2.0,
        help="each repetition calls the compiled loop until this many seconds have passed",
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON output path")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    import gridworld

    allowed = tuple(getattr(gridworld, "SCENARIOS", ()))
    for name in args.scenario:
        if allowed and name not in allowed:
            parser.error(f"unknown scenario {name!r}; allowed: {', '.join(allowed)}")
    if args.child:
        _child(args)
        return 0

    results: dict[str, dict[str, dict[str, float]]] = {}
    for scenario in args.scenario:
        results[scenario] = {}
        for n in args.n_envs:
            print(f"[env_bench] {scenario} n_envs={n} ...", file=sys.stderr, flush=True)
            results[scenario][str(n)] = _run_config(scenario, n, args)
            # Written after every configuration, so an interrupted run keeps what it measured.
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps({**results, "_meta": _meta()}, indent=2) + "\n")
    print(markdown(results))
    print(f"\nwritten to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
