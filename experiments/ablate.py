"""Ablations of Qrainbow's parts on one scenario, seeds vmapped, robust statistics.

    python -m experiments.ablate --task 4R-SmallEmpty --seeds 5 --steps 24000
    python -m experiments.ablate --task smax:3m --seeds 5 --steps 100000

The task is any scenario the training CLI accepts (a grid-world scenario or ``smax:<map>``);
its metrics are those of :mod:`experiments.tasks` (cubes, time cost, collisions and return on
the grid world; test win rate and return on SMAX). Every variant is a named set of ``--set``
overrides on the ``qrainbow`` preset (:data:`GRID_VARIANTS`, :data:`SMAX_VARIANTS`): the full
method, each Rainbow part removed in turn, all three removed (Qatten), VDN or QMIX in place of
Qatten; on the grid world also each unused Rainbow part added in turn and synchronous targets;
on SMAX one-step targets in place of the preset's λ-returns (the episode learner has no
distributional or noisy heads and no n-step windows). Each variant's seeds train in one
program (``python -m experiments.train``) in ``RUNS/<variant>/``; a run directory that is
there is resumed, or read once it has finished, so an interrupted ablation continues where it
stopped. Variants change static switches (network heads, replay, target windows), so each is
its own compiled program.

After every variant ``OUT.{json,md,png}`` is (re)written (OUT defaults to
``benchmarks/results/ablation_<task>``):

- JSON ``{"task", "decisions", "episodes", "variants": {NAME: {"sets", "seeds", METRIC: [...],
  "summary": {METRIC: {"mean", "mean_ci95", "iqm", "iqm_ci95", "p_improvement",
  "p_improvement_ci95"}}}}, "statistics"}``: per seed the mean over the final greedy
  evaluation's episodes; the interquartile mean (IQM, the mean of the middle 50% of seeds, as
  ``scipy.stats.trim_mean(x, 0.25)``) and the mean, each with a 95% percentile-bootstrap
  interval over seeds; the probability of improvement over the full Qrainbow, P(X > Y) for
  cubes, win rate and return and P(X < Y) for time cost and collisions (ties count one half),
  with a 95% bootstrap interval resampling both variants' seeds. With one task the stratified
  bootstrap of Agarwal et al. (2021) is the plain bootstrap over seeds. The ``rliable`` package
  installs but does not import with this project's pinned stack (its ``arch`` dependency fails
  on pandas 3), so the same statistics are computed with ``scipy.stats.bootstrap``.
- Markdown: one table per metric, a row per variant.
- PNG: an interval plot, a row per variant: the IQM and its interval per metric, and the
  probability of improvement on the task's first metric (cubes delivered, win rate).

Exit codes: 0 done, 2 bad options (nothing written), else the training run's code.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats as sps

from experiments import compare, tasks
from experiments import run_dir as rdir
from experiments import settings as st

EXIT_BAD_OPTIONS = 2
BASE_PRESET = "qrainbow"
FULL = "qrainbow"
_REMOVED = {
    FULL: (),
    "no_double_q": ("double_q=false",),
    "no_dueling": ("dueling=false",),
    "no_per": ("replay.per=false",),
    "qatten": ("double_q=false", "dueling=false", "replay.per=false"),
}
_MIXERS = {"vdn_mixer": ("mixer.kind=vdn",), "qmix_mixer": ("mixer.kind=qmix",)}
GRID_VARIANTS: dict[str, tuple[str, ...]] = {
    **_REMOVED,
    "plus_nstep": ("multistep=nstep", "n_steps=3"),
    "plus_quantiles": ("distributional=qr",),
    "plus_noisy": ("noisy=true",),
    "synchronous_targets": ("async_macro=false",),
    **_MIXERS,
}
SMAX_VARIANTS: dict[str, tuple[str, ...]] = {
    **_REMOVED,
    "one_step_targets": ("multistep=none",),
    **_MIXERS,
}
RESAMPLES = 10_000


def variants_for(task: str) -> dict[str, tuple[str, ...]]:
    """The ablation variants of ``task`` (a grid-world scenario or ``smax:<map>``)."""
    return SMAX_VARIANTS if tasks.report_for(task) is tasks.SMAX else GRID_VARIANTS


class AblateError(ValueError):
    """A bad option; the message names the value and the allowed ones."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.ablate",
        description="Train every ablation variant of Qrainbow (seeds vmapped per variant) on one "
        "scenario and compare their final greedy evaluations: mean and IQM with 95%% "
        "bootstrap CIs, probability of improvement over the full method. Resumable.",
    )
    p.add_argument(
        "--task", default="4R-SmallEmpty", help="a grid-world scenario or smax:<map> (%(default)s)"
    )
    compare.add_budget_options(p, steps=24_000)
    p.add_argument(
        "--variants",
        default=None,
        help=f"comma-separated, from {list(GRID_VARIANTS)} on the grid world or "
        f"{list(SMAX_VARIANTS)} on SMAX (default: all of the task's; {FULL} always runs)",
    )
    p.add_argument("--runs", type=Path, default=None, help="default runs/ablate_<task>_<steps>")
    p.add_argument(
        "--out", type=Path, default=None, help="default benchmarks/results/ablation_<task>"
    )
    return p


# --------------------------------------------------------------------------------------------
# statistics


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50% (trimmed 25% at each end)."""
    return sps.trim_mean(x, 0.25, axis=axis)


def _interval(samples: tuple[np.ndarray, ...], statistic: Callable, seed: int) -> list[float]:
    """95% percentile-bootstrap interval; a degenerate sample (all equal) gives [v, v]."""
    value = float(statistic(*samples))
    if all(np.ptp(s) == 0 for s in samples):
        return [value, value]
    res = sps.bootstrap(
        samples,
        statistic,
        n_resamples=RESAMPLES,
        confidence_level=0.95,
        method="percentile",
        paired=False,
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    lo, hi = res.confidence_interval
    return [float(lo), float(hi)]


def probability_of_improvement(x: np.ndarray, y: np.ndarray, higher: bool, axis: int = -1):
    """P(X > Y) (``higher``) or P(X < Y) over all pairs of seeds, ties counting 1/2."""
    x, y = np.moveaxis(x, axis, -1)[..., :, None], np.moveaxis(y, axis, -1)[..., None, :]
    better = (x > y) if higher else (x < y)
    return np.mean(better + 0.5 * (x == y), axis=(-2, -1))


def summarise(values: Sequence[float], full: Sequence[float], higher: bool) -> dict[str, Any]:
    x, y = np.asarray(values, float), np.asarray(full, float)
    mean = lambda a, axis=-1: np.mean(a, axis=axis)  # noqa: E731
    poi = lambda a, b, axis=-1: probability_of_improvement(a, b, higher, axis)  # noqa: E731
    return {
        "mean": float(x.mean()),
        "mean_ci95": _interval((x,), mean, 0),
        "iqm": float(iqm(x)),
        "iqm_ci95": _interval((x,), iqm, 1),
        "p_improvement": float(poi(x, y)),
        "p_improvement_ci95": _interval((x, y), poi, 2),
    }


# --------------------------------------------------------------------------------------------
# runs


def _parse_variants(text: str, task: str) -> list[str]:
    variants = variants_for(task)
    names = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in names if v not in variants]
    if bad or not names:
        raise AblateError(
            f"--variants {text!r}: unknown {bad or 'empty list'} on {task}; allowed: "
            f"{list(variants)}"
        )
    if len(set(names)) != len(names):
        raise AblateError(f"--variants {text!r} names a variant twice")
    return [FULL] + [v for v in names if v != FULL]


def _as_compare_args(args: argparse.Namespace) -> argparse.Namespace:
    """The fields ``compare.train_argv`` and ``compare.check_same_run`` read."""
    return argparse.Namespace(
        scenario=args.task,
        seeds=args.seeds,
        seed=args.seed,
        steps=args.steps,
        eval_episodes=args.eval_episodes,
        eval_every=0,
        chunk=args.chunk,
    )


def _stored_sets(sets: Sequence[str]) -> dict[str, str]:
    return dict(s.split("=", 1) for s in sets)


def _check_variant_dir(root: Path, args: argparse.Namespace, name: str) -> None:
    try:
        compare.check_same_run(root, _as_compare_args(args), BASE_PRESET)
    except compare.CompareError as e:
        raise AblateError(str(e)) from None
    stored = rdir.RunDir(root).read_config().get("set", {})
    if stored != _stored_sets(variants_for(args.task)[name]):
        raise AblateError(
            f"{root} was trained with --set {stored}, not variant {name!r}'s "
            f"{_stored_sets(variants_for(args.task)[name])}; choose another --runs"
        )


# --------------------------------------------------------------------------------------------
# writing


def results(args: argparse.Namespace, roots: dict[str, Path]) -> dict[str, Any]:
    task = tasks.report_for(args.task)
    grid = compare.curve_grid(args.steps)
    per = {name: compare.algo_result(root, grid, task) for name, root in roots.items()}
    full = per[FULL]
    better = task.higher_is_better
    out: dict[str, Any] = {
        "task": args.task,
        "decisions": args.steps,
        "episodes": args.eval_episodes,
        "variants": {},
        "statistics": "mean and IQM (scipy.stats.trim_mean 0.25) over seeds with 95% "
        "percentile-bootstrap CIs (scipy.stats.bootstrap, 10000 resamples); probability of "
        "improvement over qrainbow with a bootstrap CI resampling both variants' seeds",
    }
    for name, r in per.items():
        out["variants"][name] = {
            "sets": list(variants_for(args.task)[name]),
            "seeds": r["seeds"],
            **{m: r[m] for m in task.metrics},
            "summary": {m: summarise(r[m], full[m], better[m]) for m in task.metrics},
        }
    return out


def markdown(res: dict[str, Any]) -> str:
    task = tasks.report_for(res["task"])
    unit = "env steps" if task is tasks.SMAX else "robot decisions"
    higher = [task.labels[m] for m, up in task.higher_is_better.items() if up]
    lower = [task.labels[m] for m, up in task.higher_is_better.items() if not up]
    rule = f"higher {' and '.join(higher)}" + (f", lower {' and '.join(lower)}" if lower else "")
    lines = [
        f"### Ablations on {res['task']}, {res['decisions']} {unit} per seed",
        "",
        f"Final greedy evaluation, {res['episodes']} episodes per seed. IQM and mean over seeds "
        f"[95% bootstrap CI]; P(improvement) over the full Qrainbow [95% CI] ({rule} count as "
        "better).",
    ]
    for m in task.metrics:
        lines += ["", f"**{task.labels[m]}**", ""]
        lines += ["| variant | seeds | IQM | mean | P(improvement) |", "|---|---|---|---|---|"]
        for name, v in res["variants"].items():
            s = v["summary"][m]
            cells = [
                f"{s['iqm']:.2f} [{s['iqm_ci95'][0]:.2f}, {s['iqm_ci95'][1]:.2f}]",
                f"{s['mean']:.2f} [{s['mean_ci95'][0]:.2f}, {s['mean_ci95'][1]:.2f}]",
                f"{s['p_improvement']:.2f} [{s['p_improvement_ci95'][0]:.2f}, "
                f"{s['p_improvement_ci95'][1]:.2f}]",
            ]
            lines.append(f"| {name} | {len(v['seeds'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    task = tasks.report_for(res["task"])
    names = list(res["variants"])
    first = next(iter(task.metrics))
    panels = [(m, "iqm", f"{task.labels[m]} (IQM)") for m in list(task.metrics)[:3]]
    panels.append((first, "p_improvement", f"P(improvement), {task.labels[first]}"))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 0.45 * len(names) + 1.4))
    y = np.arange(len(names))[::-1]
    for ax, (m, stat, title) in zip(axes, panels, strict=True):
        s = [res["variants"][n]["summary"][m] for n in names]
        point = np.array([v[stat] for v in s])
        lo = np.array([v[f"{stat}_ci95"][0] for v in s])
        hi = np.array([v[f"{stat}_ci95"][1] for v in s])
        ax.errorbar(point, y, xerr=[point - lo, hi - point], fmt="o", capsize=3)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, axis="x")
        if stat == "p_improvement":
            ax.axvline(0.5, color="grey", lw=0.8, ls="--")
            ax.set_xlim(-0.05, 1.05)
    axes[0].set_yticks(y, names)
    for ax in axes[1:]:
        ax.set_yticks(y, [])
    fig.suptitle(f"{res['task']}, {res['decisions']} decisions: 95% bootstrap intervals")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_results(args: argparse.Namespace, roots: dict[str, Path]) -> dict[str, Any]:
    res = results(args, roots)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rdir.write_json(args.out.with_suffix(".json"), res)
    args.out.with_suffix(".md").write_text(markdown(res))
    plot(res, args.out.with_suffix(".png"))
    return res


def _validate(args: argparse.Namespace) -> tuple[list[str], Path]:
    try:
        compare.check_budget(args, "--task", args.task, min_seeds=2)  # IQM needs two seeds
    except compare.CompareError as e:
        raise AblateError(str(e)) from None
    names = _parse_variants(args.variants or ",".join(variants_for(args.task)), args.task)
    runs = args.runs or Path("runs") / f"ablate_{args.task}_{args.steps}"
    args.out = args.out or Path("benchmarks/results") / f"ablation_{args.task}"
    for name in names:
        if (runs / name / "config.json").is_file():
            _check_variant_dir(runs / name, args, name)
    return names, runs


def main(argv: Sequence[str] | None = None) -> int:
    args = st.parse_cli(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a bad option (2)
        return args
    try:
        names, runs = _validate(args)
    except AblateError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_OPTIONS
    sets = variants_for(args.task)
    plan = [(n, BASE_PRESET, sets[n], runs / n) for n in names]
    both = argparse.Namespace(**{**vars(args), **vars(_as_compare_args(args))})
    return compare.run_all(both, plan, write_results)


if __name__ == "__main__":
    sys.exit(main())
