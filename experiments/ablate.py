"""Ablations of Qrainbow's parts on one grid-world scenario, seeds vmapped, robust statistics.

    python -m experiments.ablate --task 4R-SmallEmpty --seeds 5 --steps 24000

Every variant is a named set of ``--set`` overrides on the ``qrainbow`` preset
(:data:`VARIANTS`): the full method, each Rainbow part removed in turn, all three removed
(Qatten), each unused Rainbow part added in turn, synchronous targets, and VDN or QMIX in place
of Qatten. Each variant's seeds train in one program (``python -m experiments.train``) in
``RUNS/<variant>/``; a run directory that is there is resumed, or read once it has finished, so
an interrupted ablation continues where it stopped. Variants change static switches (network
heads, replay, target windows), so each is its own compiled program.

After every variant ``OUT.{json,md,png}`` is (re)written (OUT defaults to
``benchmarks/results/ablation_<task>``):

- JSON ``{"task", "decisions", "episodes", "variants": {NAME: {"sets", "seeds", METRIC: [...],
  "summary": {METRIC: {"mean", "mean_ci95", "iqm", "iqm_ci95", "p_improvement",
  "p_improvement_ci95"}}}}, "statistics"}``: per seed the mean over the final greedy
  evaluation's episodes; the interquartile mean (IQM, the mean of the middle 50% of seeds, as
  ``scipy.stats.trim_mean(x, 0.25)``) and the mean, each with a 95% percentile-bootstrap
  interval over seeds; the probability of improvement over the full Qrainbow, P(X > Y) for
  cubes and return and P(X < Y) for time cost and collisions (ties count one half), with a 95%
  bootstrap interval resampling both variants' seeds. With one task the stratified bootstrap of
  Agarwal et al. (2021) is the plain bootstrap over seeds. The ``rliable`` package installs but
  does not import with this project's pinned stack (its ``arch`` dependency fails on pandas 3),
  so the same statistics are computed with ``scipy.stats.bootstrap``.
- Markdown: one table per metric, a row per variant.
- PNG: an interval plot, a row per variant: the IQM and its interval per metric, and the
  probability of improvement on cubes delivered.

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
from scipy import stats as sps

from experiments import compare
from experiments import run_dir as rdir
from experiments import settings as st

EXIT_BAD_OPTIONS = 2
BASE_PRESET = "qrainbow"
FULL = "qrainbow"
VARIANTS: dict[str, tuple[str, ...]] = {
    FULL: (),
    "no_double_q": ("double_q=false",),
    "no_dueling": ("dueling=false",),
    "no_per": ("replay.per=false",),
    "qatten": ("double_q=false", "dueling=false", "replay.per=false"),
    "plus_nstep": ("multistep=nstep", "n_steps=3"),
    "plus_quantiles": ("distributional=qr",),
    "plus_noisy": ("noisy=true",),
    "synchronous_targets": ("async_macro=false",),
    "vdn_mixer": ("mixer.kind=vdn",),
    "qmix_mixer": ("mixer.kind=qmix",),
}
METRICS = tuple(compare.METRICS)  # cubes, time_cost, collisions, return
HIGHER_IS_BETTER = {"cubes": True, "time_cost": False, "collisions": False, "return": True}
RESAMPLES = 10_000


class AblateError(ValueError):
    """A bad option; the message names the value and the allowed ones."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.ablate",
        description="Train every ablation variant of Qrainbow (seeds vmapped per variant) on one "
        "grid-world scenario and compare their final greedy evaluations: mean and IQM with 95%% "
        "bootstrap CIs, probability of improvement over the full method. Resumable.",
    )
    p.add_argument("--task", default="4R-SmallEmpty", help="grid-world scenario (%(default)s)")
    p.add_argument("--seeds", type=int, default=5, help="seeds per variant (default: 5)")
    p.add_argument("--seed", type=int, default=0, help="first seed value (default: 0)")
    p.add_argument("--steps", type=int, default=24_000, help="robot decisions per seed")
    p.add_argument("--eval-episodes", type=int, default=20, help="final greedy episodes per seed")
    p.add_argument("--chunk", type=int, default=None, help="iterations per compiled chunk")
    p.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help=f"comma-separated, from {list(VARIANTS)} (default: all; {FULL} always runs)",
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


def _parse_variants(text: str) -> list[str]:
    names = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names:
        raise AblateError(
            f"--variants {text!r}: unknown {bad or 'empty list'}; allowed: {list(VARIANTS)}"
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
    if stored != _stored_sets(VARIANTS[name]):
        raise AblateError(
            f"{root} was trained with --set {stored}, not variant {name!r}'s "
            f"{_stored_sets(VARIANTS[name])}; choose another --runs"
        )


def run_variant(args: argparse.Namespace, name: str, root: Path) -> int:
    """Train (or resume) one variant's run directory; 0 once it has finished."""
    from experiments import train

    status = rdir.RunDir(root).status
    if status.is_file() and json.loads(status.read_text()).get("state") == "finished":
        print(f"{name}: {root} has finished; reading it", file=sys.stderr)
        return 0
    if (root / "config.json").is_file():
        print(f"{name}: resuming {root}", file=sys.stderr)
        return train.main(["--resume", str(root)])
    print(f"{name}: training in {root}", file=sys.stderr)
    return train.main(compare.train_argv(_as_compare_args(args), BASE_PRESET, VARIANTS[name], root))


# --------------------------------------------------------------------------------------------
# writing


def results(args: argparse.Namespace, roots: dict[str, Path]) -> dict[str, Any]:
    per = {name: compare.algo_result(root) for name, root in roots.items()}
    full = per[FULL]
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
            "sets": list(VARIANTS[name]),
            "seeds": r["seeds"],
            **{m: r[m] for m in METRICS},
            "summary": {m: summarise(r[m], full[m], HIGHER_IS_BETTER[m]) for m in METRICS},
        }
    return out


def markdown(res: dict[str, Any]) -> str:
    lines = [
        f"### Ablations on {res['task']}, {res['decisions']} robot decisions per seed",
        "",
        f"Final greedy evaluation, {res['episodes']} episodes per seed. IQM and mean over seeds "
        "[95% bootstrap CI]; P(improvement) over the full Qrainbow [95% CI] "
        "(higher cubes and return, lower time cost and collisions count as better).",
    ]
    labels = {"cubes": "cubes delivered", "time_cost": "time cost (s)"}
    for m in METRICS:
        lines += ["", f"**{labels.get(m, m)}**", ""]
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

    names = list(res["variants"])
    panels = [(m, "iqm", f"{m} (IQM)") for m in ("cubes", "time_cost", "collisions")]
    panels.append(("cubes", "p_improvement", "P(improvement), cubes"))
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
    from gridworld import parse_scenario

    try:
        parse_scenario(args.task)
    except ValueError as e:
        raise AblateError(
            f"--task: {e} (ablations run on grid-world scenarios; SMAX maps are not supported "
            "by this command yet)"
        ) from None
    problem = st.below_minimum(
        (
            ("--seeds", args.seeds, 2),
            ("--seed", args.seed, 0),
            ("--steps", args.steps, 1),
            ("--eval-episodes", args.eval_episodes, 1),
            ("--chunk", args.chunk if args.chunk is not None else 1, 1),
        )
    )
    if problem:
        raise AblateError(problem)
    names = _parse_variants(args.variants)
    runs = args.runs or Path("runs") / f"ablate_{args.task}_{args.steps}"
    args.out = args.out or Path("benchmarks/results") / f"ablation_{args.task}"
    for name in names:
        if (runs / name / "config.json").is_file():
            _check_variant_dir(runs / name, args, name)
    return names, runs


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        names, runs = _validate(args)
    except AblateError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_OPTIONS
    done: dict[str, Path] = {}
    for name in names:
        code = run_variant(args, name, runs / name)
        if code != 0:
            print(f"error: {name} stopped with exit code {code}; rerun to resume", file=sys.stderr)
            return code
        done[name] = runs / name
        write_results(args, done)
        print(f"{name}: results in {args.out}.{{json,md,png}}", file=sys.stderr)
    print(args.out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
