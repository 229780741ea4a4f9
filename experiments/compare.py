"""Compare algorithms on one scenario at one budget, seeds vmapped, with CIs.

    python -m experiments.compare --scenario 4L-SmallEmpty --algos qrainbow,iql_sim --seeds 5 \\
        --steps 160000
    python -m experiments.compare --scenario smax:3m --algos qrainbow,qatten,qmix --seeds 5 \\
        --steps 200000 --out benchmarks/results/smax_3m

The scenario is any that ``python -m experiments.train`` accepts; what the tables and curves
hold is the task's :class:`experiments.tasks.TaskReport` (grid world: cubes, time cost,
collisions and return, training-episode curves, random and scripted baselines, Tables III/IV;
SMAX: test win rate and return, test win-rate curves from periodic greedy evaluations,
Table II). Each algorithm's seeds train in one program (``python -m experiments.train``) in
``RUNS/<algo>/``; a run directory that is already there is resumed from its
last checkpoint, or read if it has finished, so an interrupted comparison continues where it
stopped. After every algorithm the results are (re)written to ``OUT.{json,md,png}``. An
algorithm already in ``OUT.json`` but not in ``--algos`` is kept when its scenario, budget,
evaluation episodes and resolved configuration are those the present code would run, so a
comparison can be built one algorithm per session (``--algos qrainbow`` today, ``--algos
iql_sim`` tomorrow, same ``--out``); a stale one is dropped with a message. The files:

- JSON ``{"scenario", "task", "decisions", "episodes", "algos": {ALGO: {"seeds", METRIC: [...],
  "summary", "config", "curves"}}, "baselines", "paper"}``: per seed
  the mean over the final evaluation's greedy episodes; ``summary[metric]`` the mean over seeds
  with a 95% percentile-bootstrap interval over seeds; ``curves`` the per-seed training curves on
  the plot's decision grid (``{"decisions": [G], METRIC: [S][G]}``, null outside a seed's range);
- Markdown: the table, beside the baselines and the paper's figures;
- PNG: the task's curves against decisions (env steps on SMAX), mean over seeds and a 95%
  bootstrap band per algorithm.

Exit codes: 0 done, 2 bad options (nothing written), else the training run's code.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from experiments import run_dir as rdir
from experiments import settings as st
from experiments import stats, tasks
from experiments.tasks import TaskReport
from qrainbow_jax.config import upgrade_stored

EXIT_BAD_OPTIONS = 2
BOOTSTRAP_RESAMPLES = 10_000
# the run-directory config sections a result records, and compares before keeping a stored one
CONFIG_KEYS = ("learner", "train", "env", "set")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.compare",
        description="Train each algorithm's seeds in one program on one scenario and compare "
        "their final greedy evaluations (mean and 95%% bootstrap CI over seeds), beside the "
        "baselines and the paper's tables. Resumable.",
    )
    p.add_argument(
        "--scenario",
        default="4L-SmallEmpty",
        help="a grid-world scenario or smax:<map> (default: %(default)s)",
    )
    p.add_argument(
        "--algos", default="qrainbow,iql_sim", help="comma-separated presets (default: %(default)s)"
    )
    add_budget_options(p, steps=160_000)
    p.add_argument(
        "--eval-every",
        type=int,
        default=None,
        help="evaluate every N chunks during training (default: 0, the final evaluation only, "
        "on the grid world, whose curves are the training episodes'; 2 on SMAX, whose curves "
        "are the test win rates)",
    )
    add_set_option(p)
    p.add_argument(
        "--runs",
        type=Path,
        default=None,
        help="directory of the run directories (default: runs/compare_<scenario>_<steps>)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("benchmarks/results/reference_budget"),
        help="results prefix: OUT.json, OUT.md, OUT.png (default: %(default)s)",
    )
    return p


def add_set_option(p: argparse.ArgumentParser) -> None:
    """``--set [ALGO:]KEY=VALUE`` (repeatable): training overrides, for one algorithm or all."""
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="[ALGO:]KEY=VALUE",
        help="a training override for every algorithm, or for ALGO only; repeatable",
    )


def add_budget_options(p: argparse.ArgumentParser, steps: int) -> None:
    """``--seeds``, ``--seed``, ``--steps``, ``--eval-episodes``, ``--chunk``: every run's budget
    (the options this command shares with ``experiments.ablate``)."""
    p.add_argument("--seeds", type=int, default=5, help="seeds per run (default: 5)")
    p.add_argument("--seed", type=int, default=0, help="first seed value (default: 0)")
    p.add_argument(
        "--steps",
        type=int,
        default=steps,
        help="robot decisions (SMAX: env steps) per seed (default: %(default)s)",
    )
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=None,
        help="greedy episodes per evaluation and seed (default: 20; 32 on SMAX)",
    )
    p.add_argument(
        "--chunk", type=int, default=None, help="iterations per compiled chunk (train's default)"
    )


class CompareError(ValueError):
    """A bad option; the message names the value and the allowed ones."""


def check_budget(args: argparse.Namespace, flag: str, scenario: str, min_seeds: int) -> None:
    """CompareError unless ``scenario`` trains and the budget options are in range; fills in
    the task's default ``--eval-episodes``."""
    try:
        tasks.check_scenario(scenario)
    except ValueError as e:
        raise CompareError(f"{flag}: {e}") from None
    if args.eval_episodes is None:
        args.eval_episodes = tasks.report_for(scenario).eval_episodes
    problem = st.below_minimum(
        (
            ("--seeds", args.seeds, min_seeds),
            ("--seed", args.seed, 0),
            ("--steps", args.steps, 1),
            ("--eval-episodes", args.eval_episodes, 1),
            ("--chunk", args.chunk if args.chunk is not None else 1, 1),
        )
    )
    if problem:
        raise CompareError(problem)


def _parse_algos(text: str, scenario: str) -> list[str]:
    from experiments import train

    allowed = tuple(train.load_backend(scenario).ALGOS)
    algos = [a.strip() for a in text.split(",") if a.strip()]
    bad = [a for a in algos if a not in allowed]
    if not algos or bad:
        raise CompareError(
            f"--algos {text!r}: unknown {bad or 'empty list'}; presets on {scenario}: {allowed}"
        )
    if len(set(algos)) != len(algos):
        raise CompareError(f"--algos {text!r} names an algorithm twice")
    return algos


def _parse_sets(items: Sequence[str], algos: Sequence[str]) -> dict[str, list[str]]:
    """``{algo: [KEY=VALUE, ...]}`` from ``[ALGO:]KEY=VALUE`` items."""
    out: dict[str, list[str]] = {a: [] for a in algos}
    for item in items:
        head, sep, rest = item.partition(":")
        if sep and "=" not in head:
            if head not in out:
                raise CompareError(f"--set {item!r}: {head!r} is not one of --algos {list(algos)}")
            out[head].append(rest)
        else:
            for a in algos:
                out[a].append(item)
    return out


def train_argv(args: argparse.Namespace, algo: str, sets: Sequence[str], root: Path) -> list[str]:
    """The ``experiments.train`` command line of one algorithm's run directory."""
    task = tasks.report_for(args.scenario)
    baseline_episodes = args.eval_episodes if task.baselines else 0
    argv = [
        "--scenario", args.scenario, "--algo", algo, "--seeds", str(args.seeds),
        "--seed", str(args.seed), "--steps", str(args.steps),
        "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
        "--baseline-episodes", str(baseline_episodes), "--out", str(root),
    ]  # fmt: skip
    if args.chunk is not None:
        argv += ["--chunk", str(args.chunk)]
    for s in sets:
        argv += ["--set", s]
    return argv


def check_same_run(root: Path, args: argparse.Namespace, algo: str) -> None:
    """Refuse to resume a run directory made for another comparison."""
    stored = rdir.RunDir(root).read_config()
    want = {
        "scenario": args.scenario,
        "algo": algo,
        "seeds": args.seeds,
        "seed": args.seed,
        "steps": args.steps,
        "eval_episodes": args.eval_episodes,
        "eval_every": args.eval_every,
    }
    diff = {k: (stored.get(k), v) for k, v in want.items() if stored.get(k) != v}
    if diff:
        text = ", ".join(f"{k}: stored {a!r}, asked {b!r}" for k, (a, b) in diff.items())
        raise CompareError(f"{root} holds another run ({text}); choose another --runs")


def run_algo(
    args: argparse.Namespace, algo: str, sets: Sequence[str], root: Path, label: str = ""
) -> int:
    """Train (or resume) one run directory of ``algo`` with ``sets``; 0 once it has finished.
    ``label`` names it in the messages (default: the algorithm)."""
    from experiments import train

    label = label or algo
    status = rdir.RunDir(root).status
    if status.is_file() and json.loads(status.read_text()).get("state") == "finished":
        print(f"{label}: {root} has finished; reading it", file=sys.stderr)
        return 0
    if (root / "config.json").is_file():
        print(f"{label}: resuming {root}", file=sys.stderr)
        return train.main(["--resume", str(root)])
    print(f"{label}: training in {root}", file=sys.stderr)
    return train.main(train_argv(args, algo, sets, root))


def run_all(
    args: argparse.Namespace,
    runs: Sequence[tuple[str, str, Sequence[str], Path]],
    write: Callable[[argparse.Namespace, dict[str, Path]], Any],
) -> int:
    """Each (label, algo, sets, root) of ``runs`` in turn, then ``write(args, finished)``
    after every one, so the results grow as runs finish; the first failing run's exit code."""
    done: dict[str, Path] = {}
    for label, algo, sets, root in runs:
        code = run_algo(args, algo, sets, root, label)
        if code != 0:
            print(f"error: {label} stopped with exit code {code}; rerun to resume", file=sys.stderr)
            return code
        done[label] = root
        write(args, done)
        print(f"{label}: results in {args.out}.{{json,md,png}}", file=sys.stderr)
    print(args.out.with_suffix(".md").read_text())
    return 0


# --------------------------------------------------------------------------------------------
# statistics


def bootstrap_ci(values: Sequence[float], seed: int = 0) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the mean of ``values`` (resampled with replacement)."""
    lo, hi = stats.bootstrap_ci(values, np.random.default_rng(seed), BOOTSTRAP_RESAMPLES)
    return float(lo), float(hi)


def summarise(values: Sequence[float]) -> dict[str, Any]:
    lo, hi = bootstrap_ci(values)
    return {"mean": float(np.mean(values)), "ci95": [lo, hi]}


def curve_grid(steps: int) -> np.ndarray:
    """The decision counts at which the learning curves are sampled and plotted."""
    return np.linspace(0, steps, 81)


def algo_result(root: Path, grid: np.ndarray, task: TaskReport) -> dict[str, Any]:
    """Per-seed final evaluation, its summary and the learning curves of a finished run."""
    rd = rdir.RunDir(root)
    final = json.loads(rd.final_json.read_text())
    members = sorted(final["members"], key=lambda r: r["seed"])
    out: dict[str, Any] = {"seeds": [r["seed"] for r in members]}
    for name, key in task.metrics.items():
        out[name] = [r[f"{key}_mean"] for r in members]
    out["decisions"] = final.get("decisions", [[]])[0]
    out["summary"] = {name: summarise(out[name]) for name in task.metrics}
    cfg = rd.read_config()
    out["config"] = {k: cfg[k] for k in CONFIG_KEYS}
    curves = learning_curves(root, grid, task)
    out["curves"] = {"decisions": grid.tolist()}
    for m, c in curves.items():
        out["curves"][m] = [[None if np.isnan(v) else float(v) for v in row] for row in c]
    return out


def stored_curves(record: dict[str, Any], task: TaskReport) -> dict[str, np.ndarray] | None:
    """``{curve: f32[S, G]}`` from a JSON record's ``curves`` (None when it has none)."""
    if "curves" not in record:
        return None
    return {
        m: np.asarray([[np.nan if v is None else v for v in row] for row in record["curves"][m]])
        for m in task.curves
    }


def baselines_of(root: Path, task: TaskReport) -> dict[str, Any]:
    final = json.loads(rdir.RunDir(root).final_json.read_text())
    return {
        name: {
            m: {"mean": row[f"{k}_mean"], "std": row[f"{k}_std"]} for m, k in task.metrics.items()
        }
        for name, row in final.get("baselines", {}).items()
    }


def _curve_rows(root: Path, log: str, seed: int, name: str, key: str) -> list[dict[str, Any]]:
    """One seed's rows with a value of ``key``: chunk rows (``log="train"``) or its periodic
    evaluations (``"eval"``, setting 0)."""
    from experiments import logging_utils as lu

    rd = rdir.RunDir(root)
    if log == "train":
        rows = lu.read_jsonl(rd.member_log(name))
    else:
        rows = [r for r in lu.read_jsonl(rd.eval_log) if r.get("seed") == seed and not r["final"]]
        rows = [r for r in rows if r.get("k", 0) == 0]
    return [r for r in rows if r.get(key) is not None]


def learning_curves(
    root: Path, grid: np.ndarray, task: TaskReport, smooth: int = 5
) -> dict[str, np.ndarray]:
    """``{curve: f32[S, G]}`` on ``grid`` (NaN outside a seed's range), per ``task.curves``.

    Training-episode curves (rows without an ended episode skipped) are smoothed by a running
    mean over ``smooth`` rows; evaluation curves are taken as they are (each point is already
    a mean over the greedy episodes). Both are interpolated at the grid's decision counts.
    """
    cfg = rdir.RunDir(root).read_config()
    seeds = cfg["seed_values"]
    names = rdir.member_names(1, seeds)[0]
    out = {m: np.full((len(names), grid.size), np.nan) for m in task.curves}
    for m, (log, key, _) in task.curves.items():
        for s, name in enumerate(names):
            rows = _curve_rows(root, log, seeds[s], name, key)
            if not rows:
                continue
            k = min(smooth, len(rows)) if log == "train" else 1
            x = np.asarray([r["decisions"] for r in rows], np.float64)[k - 1 :]
            y = np.convolve([r[key] for r in rows], np.ones(k) / k, mode="valid")
            inside = (grid >= x[0]) & (grid <= x[-1])
            out[m][s, inside] = np.interp(grid[inside], x, y)
    return out


def curve_band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, lo, hi) over seeds at each grid point, ignoring seeds without a value there."""
    mean, lo, hi = (np.full(curves.shape[1], np.nan) for _ in range(3))
    for g in range(curves.shape[1]):
        col = curves[:, g][np.isfinite(curves[:, g])]
        if col.size:
            mean[g] = col.mean()
            lo[g], hi[g] = bootstrap_ci(col)
    return mean, lo, hi


# --------------------------------------------------------------------------------------------
# writing


def markdown(result: dict[str, Any]) -> str:
    task = tasks.report_for(result["scenario"])
    names = list(task.metrics)
    unit = "env steps" if task is tasks.SMAX else "robot decisions"
    head = "| policy | seeds | " + " | ".join(task.labels[m] for m in names) + " |"
    lines = [
        f"### {result['scenario']}, {result['decisions']} {unit} per seed",
        "",
        f"Final greedy evaluation, {result['episodes']} episodes per seed: mean over seeds "
        "[95% bootstrap CI over seeds]; per seed in the JSON."
        + (" Baselines: mean ± std over episodes." if result["baselines"] else ""),
        "",
        head,
        "|---|---|" + "---|" * len(names),
    ]
    digits = 2 if task is tasks.SMAX else 1
    for algo, r in result["algos"].items():
        cells = []
        for m in names:
            s = r["summary"][m]
            lo, hi = s["ci95"]
            cells.append(f"{s['mean']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]")
        sets = r.get("config", {}).get("set", {})
        label = algo + (f" ({', '.join(f'{k}={v}' for k, v in sets.items())})" if sets else "")
        lines.append(f"| {label} | {len(r['seeds'])} | " + " | ".join(cells) + " |")
    for name, b in result["baselines"].items():
        cells = [f"{b[m]['mean']:.1f} ± {b[m]['std']:.1f}" for m in names]
        lines.append(f"| {name} | – | " + " | ".join(cells) + " |")
    for label, cells in tasks.paper_rows(task, result["paper"]):
        lines.append(f"| {label} | – | " + " | ".join(cells.get(m, "–") for m in names) + " |")
    return "\n".join(lines) + "\n"


def plot(
    result: dict[str, Any], curves: dict[str, dict[str, np.ndarray] | None], grid, path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    task = tasks.report_for(result["scenario"])
    n = len(task.curves)
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 3.6))
    for ax, (m, (_, _, label)) in zip(np.atleast_1d(axes), task.curves.items(), strict=True):
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        for algo, c in curves.items():
            if c is None:  # a result kept from before curves were recorded
                continue
            mean, lo, hi = curve_band(c[m])
            n_seeds = len(result["algos"][algo]["seeds"])
            (line,) = ax.plot(grid, mean, label=f"{algo} ({n_seeds} seeds)")
            ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.2)
        ax.set_xlabel(task.x_label)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend()
    missing = [a for a, c in curves.items() if c is None]
    note = f" (no stored curves: {', '.join(missing)})" if missing else ""
    fig.suptitle(f"{result['scenario']}: mean over seeds, 95% bootstrap band{note}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def expected_config(args: argparse.Namespace, algo: str, sets: Sequence[str]) -> dict[str, Any]:
    """The ``CONFIG_KEYS`` sections a new run of ``algo`` with ``sets`` would record today."""
    from experiments import train

    ns = train.build_parser().parse_args(train_argv(args, algo, sets, Path("unused")))
    cli = {name: getattr(ns, name) for name in st.OPTIONS}
    cli["set"] = st.parse_assignments(ns.set, "--set")
    cli["sweep"] = {}
    resolved = st.resolve(cli, None, train.load_backend(ns.scenario))
    return json.loads(json.dumps({k: resolved[k] for k in CONFIG_KEYS}, default=rdir.json_default))


def config_differences(stored: Any, want: Any, prefix: str = "") -> tuple[list[str], list[str]]:
    """(dotted keys whose values differ, dotted keys ``want`` has and ``stored`` lacks)."""
    if not (isinstance(stored, dict) and isinstance(want, dict)):
        return ([prefix.rstrip(".")] if stored != want else []), []
    changed, added = [], []
    for key in sorted(set(stored) | set(want)):
        name = f"{prefix}{key}"
        if key not in want:
            changed.append(name)
        elif key not in stored:
            added.append(name)
        else:
            c, a = config_differences(stored[key], want[key], f"{name}.")
            changed += c
            added += a
    return changed, added


def record_differences(
    args: argparse.Namespace, algo: str, record: dict[str, Any]
) -> tuple[list[str], list[str], list[str]]:
    """(fields that differ from what the present code runs, fields added since, fields read as
    today's) of a stored algorithm's configuration (see :func:`kept_results`)."""
    stored = dict(record.get("config", {}))
    sets = [f"{k}={v}" for k, v in stored.get("set", {}).items()]
    want = expected_config(args, algo, sets)
    # removed fields (never read) and renamed aliases: what ran is the same
    upgraded: list[str] = []
    if isinstance(stored.get("learner"), dict):
        stored["learner"], upgraded = upgrade_stored(stored["learner"])
    changed, added = config_differences(stored, want)
    return changed, added, upgraded


def stale_fields(result: dict[str, Any], algo: str) -> list[str]:
    """The configuration fields of ``result``'s ``algo`` that the present code would run
    differently (empty: the stored figures are what a rerun would measure, up to noise)."""
    record = result["algos"][algo]
    args = argparse.Namespace(
        scenario=result["scenario"],
        seeds=len(record["seeds"]),
        seed=min(record["seeds"]),
        steps=result["decisions"],
        eval_episodes=result["episodes"],
        eval_every=result.get("eval_every", tasks.report_for(result["scenario"]).eval_every),
        chunk=None,
    )
    return record_differences(args, algo, record)[0]


def kept_results(args: argparse.Namespace, skip: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The algorithms of an earlier ``OUT.json`` (not in ``skip``) that match this comparison.

    Returns ``{ALGO: record}``. A record whose scenario, budget, episodes or resolved
    configuration differ is dropped, and the message says which; a configuration field the
    stored record lacks was added to the code after it ran (new switches default to the old
    behaviour), and one the code no longer has was removed as never read
    (``config.REMOVED_FIELDS``, ``config.upgrade_stored``): both are listed, not counted.
    """
    path = args.out.with_suffix(".json")
    if not path.is_file():
        return {}
    old = json.loads(path.read_text())
    same = {"scenario": args.scenario, "decisions": args.steps, "episodes": args.eval_episodes}
    if args.eval_every:  # the curves of a result evaluated during training
        same["eval_every"] = args.eval_every
    diff = [f"{k} {old.get(k)!r} (asked {v!r})" for k, v in same.items() if old.get(k) != v]
    kept: dict[str, Any] = {}
    for algo, record in old.get("algos", {}).items():
        if algo in skip:
            continue
        if diff:
            print(f"{algo}: dropped from {path}: {', '.join(diff)}", file=sys.stderr)
            continue
        changed, added, upgraded = record_differences(args, algo, record)
        if changed:
            print(
                f"{algo}: dropped from {path}: {', '.join(changed)} differ from what the present "
                "code runs; rerun it with --algos",
                file=sys.stderr,
            )
            continue
        note = f"; fields added since: {', '.join(added)}" if added else ""
        note += f"; read as today's: {', '.join(upgraded)}" if upgraded else ""
        print(f"{algo}: kept from {path} (same budget and configuration{note})", file=sys.stderr)
        kept[algo] = record
    return kept


def write_results(args: argparse.Namespace, roots: dict[str, Path]) -> dict[str, Any]:
    """(Re)write OUT.{json,md,png} from the finished run directories in ``roots`` and the
    matching algorithms of an earlier OUT.json (:func:`kept_results`)."""
    task = tasks.report_for(args.scenario)
    grid = curve_grid(args.steps)
    kept = kept_results(args, list(roots))
    fresh = {a: algo_result(r, grid, task) for a, r in roots.items()}
    result: dict[str, Any] = {
        "scenario": args.scenario,
        "task": task.kind,
        "decisions": args.steps,
        "episodes": args.eval_episodes,
        **({"eval_every": args.eval_every} if args.eval_every else {}),
        "algos": {**kept, **fresh},
        "baselines": baselines_of(next(iter(roots.values())), task),
        "paper": tasks.paper_record(args.scenario),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rdir.write_json(args.out.with_suffix(".json"), result)
    args.out.with_suffix(".md").write_text(markdown(result))
    curves = {a: stored_curves(r, task) for a, r in result["algos"].items()}
    plot(result, curves, grid, args.out.with_suffix(".png"))
    return result


def _validate(args: argparse.Namespace) -> tuple[list[str], dict[str, list[str]], Path]:
    check_budget(args, "--scenario", args.scenario, min_seeds=1)
    if args.eval_every is None:
        args.eval_every = tasks.report_for(args.scenario).eval_every
    if args.eval_every < 0:
        raise CompareError(f"--eval-every={args.eval_every}: must be an integer >= 0")
    algos = _parse_algos(args.algos, args.scenario)
    sets = _parse_sets(args.set, algos)
    runs = args.runs or Path("runs") / f"compare_{args.scenario}_{args.steps}"
    for algo in algos:
        if (runs / algo / "config.json").is_file():
            check_same_run(runs / algo, args, algo)
    return algos, sets, runs


def main(argv: Sequence[str] | None = None) -> int:
    args = st.parse_cli(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a bad option (2)
        return args
    try:
        algos, sets, runs = _validate(args)
    except CompareError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_OPTIONS
    return run_all(args, [(a, a, sets[a], runs / a) for a in algos], write_results)


if __name__ == "__main__":
    sys.exit(main())
