"""Host-side logging: chunk summaries, JSONL metrics, TensorBoard, curves, evaluation tables.

* :func:`summarise_chunk` turns a chunk's per-iteration metrics ([K, S, T] arrays) into one row
  per member: cumulative decisions/episodes, the means over the episodes that finished in the
  chunk (time cost, cubes, collisions, return; ``null`` when none finished), the mean loss and
  decisions per second.
* :class:`MetricsLog` appends JSONL rows and can truncate every file back to recorded byte
  offsets (resume).
* :class:`TensorBoard` writes one event directory per member; on resume it opens with
  ``purge_step`` so TensorBoard drops any events written after the checkpoint.
* :func:`plot_curves`: mean over seeds with a 95% Student-t confidence interval of the mean
  (t_{0.975, S-1} · sd / sqrt(S); no band with one seed), one line per setting.
* :func:`eval_summary` / :func:`eval_markdown`: mean ± std over episodes per seed and pooled
  over seeds (pooled std = population std over all the seeds' episodes together).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

EPISODE_SUMS = ("time_cost", "cubes", "collisions", "return", "won")
# evaluation metric of the logs and tables -> its key in EvalMetrics.as_dict()
EVAL_KEYS = {
    "time_cost": "time_cost",
    "robot_collisions": "robot_collisions",
    "cubes_delivered": "cubes_delivered",
    "return": "return",
    "win_rate": "won",
}
EVAL_LABELS = {
    "time_cost": "time cost (s)",
    "robot_collisions": "robot collisions",
    "cubes_delivered": "cubes delivered",
    "return": "return",
    "win_rate": "win rate",
}


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def summarise_chunk(
    metrics: Mapping[str, np.ndarray],
    totals: dict[str, np.ndarray],
    chunk: int,
    wall_s: float,
    active: np.ndarray | None = None,
) -> list[list[dict[str, Any]]]:
    """[K][S] rows for one chunk; updates ``totals`` (decisions, episodes, iterations) in place.

    ``active`` (bool [K, S], default all) marks the runs that still had budget at the chunk's
    start; the others stood still through it and count no iterations.

    ``metrics`` holds [K, S, T] arrays (the trainer's ChunkMetrics): ``decisions``
    (cumulative), ``episodes`` (ended in the iteration), the SUMS over those episodes of
    ``time_cost``, ``cubes``, ``collisions``, ``return`` and ``won``, ``loss`` (mean over the
    iteration's updates) and ``n_updates``. Episode means are over the episodes that ended in
    the chunk; the loss is the mean over iterations that ran updates.
    """
    cum = np.asarray(metrics["decisions"], np.int64)[..., -1]
    dec = cum - totals["decisions"]
    eps = np.asarray(metrics["episodes"]).sum(-1)
    n_iter = np.asarray(metrics["decisions"]).shape[-1]
    totals["decisions"] = cum
    totals["episodes"] = totals["episodes"] + eps
    ran = np.ones(cum.shape, bool) if active is None else np.asarray(active, bool)
    totals["iterations"] = totals["iterations"] + n_iter * ran
    loss = np.asarray(metrics["loss"], np.float64)
    updated = np.asarray(metrics.get("n_updates", np.ones(loss.shape)), np.int64) > 0
    sums = {k: np.asarray(metrics[k], np.float64).sum(-1) for k in EPISODE_SUMS if k in metrics}
    extra = {k: np.asarray(metrics[k]) for k in ("updates", "epsilon", "beta") if k in metrics}
    k_n, s_n = dec.shape
    rows = []
    for k in range(k_n):
        row_k = []
        for s in range(s_n):
            ok = updated[k, s] & np.isfinite(loss[k, s])
            row: dict[str, Any] = {
                "chunk": chunk,
                "iterations": int(totals["iterations"][k, s]),
                "decisions": int(totals["decisions"][k, s]),
                "episodes": int(totals["episodes"][k, s]),
                "chunk_decisions": int(dec[k, s]),
                "chunk_episodes": int(eps[k, s]),
            }
            for name, v in sums.items():
                key = "win_rate" if name == "won" else name
                row[key] = _finite_or_none(v[k, s] / eps[k, s]) if eps[k, s] else None
            row["loss"] = _finite_or_none(loss[k, s][ok].mean()) if ok.any() else None
            for name, v in extra.items():
                row[name] = v[k, s][-1].item()
            row["steps_per_s"] = float(dec[k, s] / wall_s) if wall_s > 0 else None
            row["wall_s"] = float(wall_s)
            row_k.append(row)
        rows.append(row_k)
    return rows


def progress_line(rows: Sequence[Sequence[Mapping[str, Any]]], steps: int) -> str:
    """One line on a chunk's [K][S] rows: decisions so far and the training episodes' means.

    Episode means are averaged over the runs whose episodes ended in the chunk (names as in
    the rows: ``cubes``, ``collisions`` and ``return`` on the robot task, ``return`` and
    ``win_rate`` without cubes); runs without an ended episode in the chunk are skipped.
    """
    flat = [r for row in rows for r in row]
    parts = [f"{min(r['decisions'] for r in flat):,}/{steps:,} decisions per run"]
    shown = []
    keys = ("cubes", "collisions", "return") if "cubes" in flat[0] else ("return", "win_rate")
    for key in keys:
        vals = [r[key] for r in flat if r.get(key) is not None]
        if vals:
            shown.append(f"{key.replace('_', ' ')} {np.mean(vals):.2f}")
    if shown:
        parts.append("training episodes: " + ", ".join(shown))
    return ", ".join(parts)


class MetricsLog:
    """JSONL files under a run directory, with byte offsets for exact truncation on resume."""

    def __init__(self, root: Path):
        self.root = root
        self._files: dict[str, Any] = {}

    def append(self, rel: str, row: Mapping[str, Any]) -> None:
        f = self._files.get(rel)
        if f is None:
            path = self.root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            f = self._files[rel] = open(path, "a", encoding="utf-8")  # noqa: SIM115
        f.write(json.dumps(row, allow_nan=False) + "\n")

    def flush(self) -> None:
        for f in self._files.values():
            f.flush()

    def offsets(self, rels: Sequence[str]) -> dict[str, int]:
        self.flush()
        return {r: (self.root / r).stat().st_size if (self.root / r).exists() else 0 for r in rels}

    def truncate(self, offsets: Mapping[str, int], rels: Sequence[str]) -> None:
        """Cut each file in ``rels`` back to ``offsets[rel]`` bytes (0 if absent)."""
        self.close()
        for rel in rels:
            path = self.root / rel
            if path.exists():
                with open(path, "r+b") as f:
                    f.truncate(int(offsets.get(rel, 0)))

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class TensorBoard:
    """One tensorboardX writer per member (created lazily)."""

    def __init__(self, root: Path, purge_steps: Mapping[str, int] | None = None):
        self.root = root
        self.purge = dict(purge_steps or {})
        self._writers: dict[str, Any] = {}

    def _writer(self, member: str):
        if member not in self._writers:
            from tensorboardX import SummaryWriter

            self._writers[member] = SummaryWriter(
                str(self.root / member), purge_step=self.purge.get(member), flush_secs=30
            )
        return self._writers[member]

    def scalars(self, member: str, prefix: str, row: Mapping[str, Any], step: int) -> None:
        w = self._writer(member)
        for k, v in row.items():
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                w.add_scalar(f"{prefix}/{k}", v, step)

    def close(self) -> None:
        for w in self._writers.values():
            w.close()
        self._writers.clear()


def t_interval(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, low, high) over axis 0 ignoring NaN: 95% Student-t interval of the mean."""
    from scipy import stats

    values = np.asarray(values, np.float64)
    n = np.sum(np.isfinite(values), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # columns with < 2 finite values
        mean = np.nanmean(np.where(n > 0, values, 0.0), axis=0)
        mean = np.where(n > 0, mean, np.nan)
        sd = np.nanstd(values, axis=0, ddof=1) if values.shape[0] > 1 else np.zeros_like(mean)
        half = stats.t.ppf(0.975, np.maximum(n - 1, 1)) * sd / np.sqrt(np.maximum(n, 1))
    half = np.where(n > 1, half, 0.0)
    return mean, mean - half, mean + half


CURVE_LABELS = {
    "return": "episode return",
    "time_cost": "time cost (s)",
    "cubes": "cubes delivered",
    "collisions": "robot collisions",
    "win_rate": "win rate (training episodes)",
    "loss": "loss",
    "eval_time_cost": "evaluation time cost (s)",
    "eval_return": "test return",
    "eval_win_rate": "test win rate",
}
# the grid world's figures (a backend may name others: ``backend.CURVES``)
CURVES = ("return", "time_cost", "cubes", "collisions", "loss", "eval_time_cost")


def plot_curves(
    logs: Sequence[Sequence[list[dict[str, Any]]]],
    evals: list[dict[str, Any]],
    labels: Sequence[str],
    out_dir: Path,
    title: str,
    names: Sequence[str] = CURVES,
    x_label: str = "robot decisions (per seed)",
) -> list[Path]:
    """One PNG per metric; ``logs[k][s]`` are member rows. Returns the written paths.

    A metric that no row has gets no figure."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names:
        label = CURVE_LABELS[name]
        fig, ax = plt.subplots(figsize=(6, 3.6))
        drawn = False
        for k, members in enumerate(logs):
            xs, ys = _curve_data(name, k, members, evals)
            if ys is None or not np.isfinite(ys).any():
                continue
            mean, lo, hi = t_interval(ys)
            x = np.nanmean(xs, axis=0)
            (line,) = ax.plot(x, mean, label=labels[k] if len(logs) > 1 else "mean over seeds")
            if ys.shape[0] > 1:
                ax.fill_between(x, lo, hi, alpha=0.25, color=line.get_color(), linewidth=0)
            drawn = True
        if not drawn:
            plt.close(fig)
            continue
        n_seeds = len(logs[0])
        band = f"95% t-interval over {n_seeds} seeds" if n_seeds > 1 else "1 seed (no band)"
        ax.set_xlabel(x_label)
        ax.set_ylabel(label)
        ax.set_title(f"{title}\n{band}", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = out_dir / f"{name}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def _curve_data(name, k, members, evals):
    if name.startswith("eval_"):
        metric = name[len("eval_") :]
        rows = [r for r in evals if r.get("k", 0) == k]
        seeds = sorted({r["seed"] for r in rows})
        per = [[r for r in rows if r["seed"] == s] for s in seeds]
        return _padded(per, lambda r: r["decisions"], lambda r: _nan(r.get(f"{metric}_mean")))
    return _padded(members, lambda r: r["decisions"], lambda r: _nan(r.get(name)))


def _padded(members, x_of, y_of):
    """[members, longest] arrays of x and y; a member that stopped sooner (its own budget)
    is padded with NaN, so the tail is the mean of the members still running."""
    n = max((len(m) for m in members), default=0)
    if n == 0:
        return None, None
    pad = lambda vals: vals + [np.nan] * (n - len(vals))  # noqa: E731
    xs = np.array([pad([float(x_of(r)) for r in m]) for m in members], np.float64)
    ys = np.array([pad([y_of(r) for r in m]) for m in members], np.float64)
    return xs, ys


def _nan(v: Any) -> float:
    return float("nan") if v is None else float(v)


def metrics_as_dict(metrics: Any) -> dict[str, Any]:
    """A metrics object (mapping, ``as_dict()``, NamedTuple, dataclass) as a plain dict."""
    if isinstance(metrics, Mapping):
        return dict(metrics)
    if hasattr(metrics, "as_dict"):
        return dict(metrics.as_dict())
    if hasattr(metrics, "_asdict"):
        return dict(metrics._asdict())
    import dataclasses

    if dataclasses.is_dataclass(metrics):
        return {f.name: getattr(metrics, f.name) for f in dataclasses.fields(metrics)}
    return dict(vars(metrics))


def eval_episodes(metrics: Any) -> dict[str, np.ndarray]:
    """Canonical per-episode arrays [K, S, E] of an evaluation (known metrics only)."""
    d = {k: np.asarray(v) for k, v in metrics_as_dict(metrics).items()}
    out = {}
    for metric, key in EVAL_KEYS.items():
        if key in d and d[key].ndim == 3:
            out[metric] = d[key].astype(np.float64)
    return out


def eval_summary(
    metrics: Any, seeds: Sequence[int], settings: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """Per-member and pooled (over seeds) mean ± std of every evaluation metric."""
    eps = eval_episodes(metrics)
    if not eps:
        known = sorted(metrics_as_dict(metrics))
        raise ValueError(f"no known metric in the evaluation output ({known})")
    k_n, s_n, e_n = next(iter(eps.values())).shape
    members, pooled = [], []
    for k in range(k_n):
        for s in range(s_n):
            row: dict[str, Any] = {"k": k, "seed": int(seeds[s]), "episodes": e_n}
            for name, v in eps.items():
                row[f"{name}_mean"] = float(v[k, s].mean())
                row[f"{name}_std"] = float(v[k, s].std())
            members.append(row)
        row = {"k": k, "seed": "pooled", "episodes": e_n * s_n}
        for name, v in eps.items():
            row[f"{name}_mean"] = float(v[k].mean())
            row[f"{name}_std"] = float(v[k].std())
        pooled.append(row)
    return {
        "metrics": list(eps),
        "settings": [dict(s) for s in settings] or [{}],
        "members": members,
        "pooled": pooled,
        "std": "population std over episodes; pooled = all seeds' episodes together",
    }


def eval_markdown(summary: Mapping[str, Any], labels: Sequence[str], title: str) -> str:
    names = summary["metrics"]
    head = "| setting | seed | episodes | " + " | ".join(EVAL_LABELS[n] for n in names) + " |"
    sep = "|" + "---|" * (3 + len(names))
    lines = [f"### {title}", "", head, sep]
    rows = list(summary["members"])
    for p in summary["pooled"]:
        idx = max(i for i, r in enumerate(rows) if r["k"] == p["k"]) + 1
        rows.insert(idx, p)
    for r in rows:
        digits = {"win_rate": 2, "return": 2}
        cells = [
            f"{r[f'{n}_mean']:.{digits.get(n, 1)}f} ± {r[f'{n}_std']:.{digits.get(n, 1)}f}"
            for n in names
        ]
        seed = "**pooled**" if r["seed"] == "pooled" else str(r["seed"])
        lines.append(f"| {labels[r['k']]} | {seed} | {r['episodes']} | " + " | ".join(cells) + " |")
    lines += ["", "mean ± std over episodes (population std); pooled = all seeds' episodes."]
    return "\n".join(lines) + "\n"


def baselines_markdown(
    summary: Mapping[str, Any], baselines: Mapping[str, Mapping[str, float]], labels: Sequence[str]
) -> str:
    """The baselines' rows and, per setting, the learned policy against each baseline.

    ``summary`` is :func:`eval_summary`'s (its pooled rows are compared); ``baselines`` maps a
    policy name to ``{"<metric>_mean", "<metric>_std", "episodes"}`` for some of the metrics.
    """
    names = [n for n in summary["metrics"] if f"{n}_mean" in next(iter(baselines.values()))]
    head = "| policy | episodes | " + " | ".join(EVAL_LABELS[n] for n in names) + " |"
    lines = ["#### baselines on the same scenario", "", head, "|" + "---|" * (2 + len(names))]
    for name, row in baselines.items():
        cells = [f"{row[f'{n}_mean']:.1f} ± {row[f'{n}_std']:.1f}" for n in names]
        lines.append(f"| {name} | {row['episodes']} | " + " | ".join(cells) + " |")
    lines.append("")
    for p in summary["pooled"]:
        for name, row in baselines.items():
            parts = []
            for n in names:
                mine, theirs = p[f"{n}_mean"], row[f"{n}_mean"]
                ratio = f", ×{mine / theirs:.2f}" if theirs > 0 else ""
                diff = f"{mine - theirs:+.1f}{ratio}"
                parts.append(f"{EVAL_LABELS[n]} {mine:.1f} vs {theirs:.1f} ({diff})")
            lines.append(f"- {labels[p['k']]} (pooled) vs {name}: " + "; ".join(parts))
    return "\n".join(lines) + "\n"


def eval_brief(summary: Mapping[str, Any]) -> str:
    """Short text for the progress bar: setting 0's pooled time cost, cubes and collisions
    (grid world) or win rate and return (SMAX)."""
    p = summary["pooled"][0]
    parts = []
    if "time_cost_mean" in p:
        parts.append(f"eval time {p['time_cost_mean']:.1f}±{p['time_cost_std']:.1f}s")
    if "cubes_delivered_mean" in p:
        parts.append(f"cubes {p['cubes_delivered_mean']:.1f}")
    if "robot_collisions_mean" in p:
        parts.append(f"coll {p['robot_collisions_mean']:.1f}")
    if "win_rate_mean" in p and "cubes_delivered_mean" not in p:
        parts.append(f"win rate {p['win_rate_mean']:.2f} return {p['return_mean']:.2f}")
    return " ".join(parts)
