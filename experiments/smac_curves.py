"""The SMAC-style benchmark on JaxMARL SMAX: win-rate curves (Fig. 2) and a Table II.

    python -m experiments.smac_curves                  # the CPU profile: 3m, 5 seeds, 100k steps
    python -m experiments.smac_curves --maps 3m 3s5z 3s_vs_5z 5m_vs_6m --steps 2000000
    python -m experiments.smac_curves --quick          # the tiny profile the tests run

For every map this runs ``python -m experiments.compare --scenario smax:<map>`` (each
algorithm's seeds in one program through ``python -m experiments.train``, greedy test episodes
every ``--eval-every`` chunks, run directories under ``RUNS/<map>/<algo>/``), which writes
``OUT/smax_<map>.{json,md,png}``, then draws the maps together from those files:

- ``OUT/smax_winrates.png``: the test win rate against env steps, mean over seeds and a 95%
  bootstrap band, one panel per map (Fig. 2);
- ``OUT/smax_winrates.md``: the final test win rate and return, mean [95% bootstrap CI over
  seeds], per algorithm and map, beside the paper's Table II on the SMAC map each SMAX map
  stands for (``experiments.paper.SMAC_STAND_IN``: 3m for 2s_vs_1sc, which has a building
  SMAX lacks);
- ``OUT/smax_winrates.json``: ``{"runs": runs_view(...), "maps": {MAP: the comparison's
  JSON}, "command"}``; ``runs[MAP][ALGO]["seeds"][i]`` holds ``final_test_win_rate`` and the
  test ``curve`` of seed i.

Everything is resumable as the comparison is: rerun the same command to continue. Training
settings go through ``--set`` as in ``experiments.train`` (``--set train.n_envs=4``,
``--set learner.replay.batch_size=32``, ``--set ALGO:lr=5e-4`` for one algorithm).
Exit codes: 0 done, 2 bad options, else the training run's code.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from experiments import compare, paper, tasks
from experiments import run_dir as rdir

EXIT_BAD_OPTIONS = 2
ALGOS = ("qrainbow", "qatten", "qmix", "vdn")
# the CPU profile that the committed results come from (`make smac-curves`); the paper's maps
# with its budget are the full protocol: --maps 3m 3s5z 3s_vs_5z 5m_vs_6m --steps 2000000
MAPS = ("3m",)
# the count options: name -> (default, help); chunk None = the training CLI's default
DEFAULTS = {
    "seeds": (5, "seeds per run"),
    "seed": (0, "first seed value"),
    "steps": (100_000, "env steps per seed"),
    "eval_every": (2, "test every N chunks"),
    "eval_episodes": (32, "greedy test episodes per seed"),
    "chunk": (None, "iterations per compiled chunk"),
}
# --quick: one map, one algorithm, 2 seeds, a few hundred env steps, tiny replay and batch
QUICK = {
    "maps": ["3m"],
    "algos": ["qrainbow"],
    "seeds": 2,
    "steps": 300,
    "eval_every": 2,
    "eval_episodes": 4,
    "chunk": 2,
    "set": [
        "train.n_envs=2",
        "learner.replay.batch_size=2",
        "train.capacity=16",
        "train.row_buckets=1",
    ],
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.smac_curves",
        description="Train every algorithm on every SMAX map (seeds vmapped) and draw the test "
        "win-rate curves and the final win-rate table beside the paper's Table II. Resumable.",
    )
    p.add_argument("--quick", action="store_true", help="the tiny test profile (one map)")
    p.add_argument("--maps", nargs="+", default=None, help=f"SMAX maps (default: {list(MAPS)})")
    p.add_argument("--algos", nargs="+", default=None, help=f"presets (default: {list(ALGOS)})")
    for name, (default, text) in DEFAULTS.items():
        flag = "--" + name.replace("_", "-")
        p.add_argument(flag, type=int, default=None, help=f"{text} (default: {default})")
    compare.add_set_option(p)
    p.add_argument(
        "--runs", type=Path, default=Path("runs/smax"), help="run directories (%(default)s)"
    )
    p.add_argument(
        "--out", type=Path, default=Path("benchmarks/results"), help="results (%(default)s)"
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="only redraw the figure and table from OUT/smax_<map>.json",
    )
    return p


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Options given win; the rest come from ``QUICK`` with ``--quick``, else ``DEFAULTS``."""
    args = build_parser().parse_args(argv)
    if args.quick:
        args.set = [*QUICK["set"], *args.set]
    for key, (default, _) in DEFAULTS.items():
        if getattr(args, key) is None:
            setattr(args, key, QUICK.get(key, default) if args.quick else default)
    quick = args.quick
    args.maps = args.maps or (QUICK["maps"] if quick else list(MAPS))
    args.algos = args.algos or (QUICK["algos"] if quick else list(ALGOS))
    return args


def compare_argv(args: argparse.Namespace, smax_map: str) -> list[str]:
    """The ``experiments.compare`` command line of one map."""
    argv = [
        "--scenario", f"smax:{smax_map}", "--algos", ",".join(args.algos),
        "--seeds", str(args.seeds), "--seed", str(args.seed), "--steps", str(args.steps),
        "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
        "--runs", str(args.runs / smax_map), "--out", str(map_prefix(args, smax_map)),
    ]  # fmt: skip
    if args.chunk is not None:
        argv += ["--chunk", str(args.chunk)]
    for item in args.set:
        argv += ["--set", item]
    return argv


def map_prefix(args: argparse.Namespace, smax_map: str) -> Path:
    return args.out / f"smax_{smax_map}"


# --------------------------------------------------------------------------------------------
# the maps together


def _cell(values: Sequence[float], digits: int) -> str:
    lo, hi = compare.bootstrap_ci(values)
    return f"{np.mean(values):.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def table(results: dict[str, dict]) -> str:
    """Table II: final test win rate (and return) per algorithm and map."""
    maps = list(results)
    algos = list(dict.fromkeys(a for m in maps for a in results[m]["algos"]))

    def header(what: str) -> list[str]:
        cols = [f"{m} ({paper.SMAC_STAND_IN.get(m, m)})" for m in maps]
        return [f"| {what} | " + " | ".join(cols) + " |", "|---|" + "---|" * len(maps)]

    def rows(metric: str) -> list[str]:
        out = []
        for a in algos:
            recs = [results[m]["algos"].get(a) for m in maps]
            cells = [_cell(r[metric], 2) if r else "–" for r in recs]
            out.append(f"| {a} | " + " | ".join(cells) + " |")
        return out

    lines = header("test win rate") + rows("win_rate")
    for method in paper.SMAC_WIN_RATE:
        cells = [
            f"{p['win_rate']:.2f}"
            if (p := results[m]["paper"].get(paper.SMAC_NAMES[method]))
            else "–"
            for m in maps
        ]
        lines.append(f"| paper: {paper.SMAC_NAMES[method]} | " + " | ".join(cells) + " |")
    lines += ["", *header("test return"), *rows("return")]
    budget = {(r["decisions"], r["episodes"]) for r in results.values()}
    steps = ", ".join(f"{d} env steps per seed, {e} test episodes" for d, e in sorted(budget))
    intro = (
        f"Final greedy test on SMAX ({steps}): mean [95% bootstrap CI over seeds]. Column "
        "header: SMAX map (the SMAC map of the paper's Table II it stands for). SMAX's return "
        "is the enemy health removed plus 1 for a win (at most 2)."
    )
    return intro + "\n\n" + "\n".join(lines) + "\n"


def figure(results: dict[str, dict], path: Path) -> None:
    """Fig. 2: the test win-rate curves, one panel per map."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    maps = list(results)
    fig, axes = plt.subplots(1, len(maps), figsize=(4 * len(maps), 3.2), squeeze=False)
    for ax, m in zip(axes[0], maps, strict=True):
        grid = compare.curve_grid(results[m]["decisions"])
        for algo, rec in results[m]["algos"].items():
            curves = compare.stored_curves(rec, tasks.SMAX)
            if curves is None:
                continue
            mean, lo, hi = compare.curve_band(curves["win_rate"])
            (line,) = ax.plot(grid, mean, label=f"{algo} ({len(rec['seeds'])} seeds)")
            ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.2)
        ax.set_title(f"{m} (for {paper.SMAC_STAND_IN.get(m, m)})", fontsize=10)
        ax.set_xlabel("env steps per seed")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("test win rate")
    axes[0][-1].legend(fontsize=8)
    fig.suptitle("SMAX: mean over seeds, 95% bootstrap band", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def runs_view(results: dict[str, dict]) -> dict[str, dict]:
    """``{MAP: {ALGO: {"seeds": [{"seed", "final_test_win_rate", "final_test_return",
    "curve": {"env_steps", "test_win_rate", "test_return"}}], "env_steps"}}}``: per seed its
    final greedy test and its test curve on the comparison's grid (null before its first test
    or past its last env step)."""
    view: dict[str, dict] = {}
    for m, res in results.items():
        view[m] = {}
        for algo, rec in res["algos"].items():
            curves = rec.get("curves", {})
            grid = curves.get("decisions", [])
            seeds = []
            for i, seed in enumerate(rec["seeds"]):
                curve = {"env_steps": grid}
                for name, key in (
                    ("test_win_rate", "win_rate"),
                    ("test_return", "return"),
                ):
                    curve[name] = curves[key][i] if key in curves else []
                seeds.append({
                    "seed": seed,
                    "final_test_win_rate": rec["win_rate"][i],
                    "final_test_return": rec["return"][i],
                    "curve": curve,
                })  # fmt: skip
            view[m][algo] = {"seeds": seeds, "env_steps": rec.get("decisions", [])}
    return view


def write(args: argparse.Namespace, command: str) -> dict:
    """(Re)write OUT/smax_winrates.{json,md,png} from the maps' comparison files."""
    results = {}
    for m in args.maps:
        path = map_prefix(args, m).with_suffix(".json")
        if path.is_file():
            results[m] = json.loads(path.read_text())
    if not results:
        raise FileNotFoundError(f"no comparison results for {args.maps} under {args.out}")
    out = {"runs": runs_view(results), "maps": results, "command": command}
    rdir.write_json(args.out / "smax_winrates.json", out)
    (args.out / "smax_winrates.md").write_text(table(results))
    figure(results, args.out / "smax_winrates.png")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    command = "python -m experiments.smac_curves " + " ".join(argv or sys.argv[1:])
    if not args.report_only:
        for m in args.maps:
            code = compare.main(compare_argv(args, m))
            if code != 0:
                print(
                    f"error: smax:{m} stopped with exit code {code}; rerun to resume",
                    file=sys.stderr,
                )
                return code
    try:
        write(args, command)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_OPTIONS
    print((args.out / "smax_winrates.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
