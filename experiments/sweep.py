"""Hyperparameter search on Optuna, each batch of K trials trained as ONE vmapped program.

    python -m experiments.sweep --space experiments/configs/search_4r.toml --study lr-gamma \\
        --trials 32 --batch 8 [--storage URL] [--sampler tpe|random|grid] [--pruner median]

The space file (:mod:`experiments.search_space`) names the run (``experiments.train``'s
options and ``[set]`` table), the searched hyperparameters and the objective (a metric of the
final greedy evaluation, averaged over the seeds of a trial). A worker asks the study for K
trials at once, trains them as K settings of one program (the settings axis of
:mod:`experiments.program`; only vmappable keys can be searched), reports every intermediate
evaluation to the pruner (a pruned trial is halted inside the program: it neither acts nor
learns again, while the others go on), and tells each trial's final metric back. A trial whose
loss turns NaN/inf is halted and told FAIL; the rest of its batch still reports.

Storage (``--storage``): a path (Optuna's journal file; the default is ``OUT/journal.log``),
``sqlite:///FILE``, or any SQLAlchemy URL such as ``postgresql://user@host/db``. Workers
started anywhere with the same ``--storage`` and ``--study`` share the study, each taking its
own trials; together they run ``--trials`` trials. Every trial belongs to a *slot* (its
number, or the slot of the trial it retries); a trial asked past the last slot is told FAIL
and marked ``surplus`` (this happens only when workers race for the last trials).

Faults: each worker writes a heartbeat into its running trials every ``--heartbeat`` seconds.
A worker that starts, or starts a batch, fails the running trials whose heartbeat is older than
three intervals, or that carry its own ``--worker`` name (a worker restarted under the same
name after ``kill -9``), and queues each again in its slot: nothing told before is lost.

Output in ``OUT`` (default ``runs/sweep_<study>``), rewritten after every batch: ``trials.csv``
(one row per trial: number, state, value, parameters, worker, batch, reason),
``best.toml`` (the best settings as an ``experiments.train --config`` file),
``history.png`` and ``importance.png`` (Optuna's plots) and ``batches/`` (each batch's run
directory). Exit codes: 0 done, 2 bad options (nothing written), 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import socket
import sys
import threading
import time
import tomllib
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments import run_dir as rdir
from experiments import search_space as ss
from experiments import settings as st
from experiments.train import EXIT_BAD_OPTIONS, EXIT_INTERRUPTED, add_run_options

PRUNERS = ("none", "median")
STALE_BEATS = 3  # a running trial is stale after this many heartbeat intervals without one


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.sweep",
        description=__doc__.split("\n\n", 1)[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--space", type=Path, required=True, help="search-space TOML file")
    p.add_argument("--study", required=True, help="study name (shared by its workers)")
    p.add_argument("--storage", default=None, help="journal path or SQLAlchemy URL")
    p.add_argument("--trials", type=int, default=32, help="trials in the study (default 32)")
    p.add_argument("--batch", type=int, default=8, help="trials per program (default 8)")
    p.add_argument("--sampler", default="tpe", help=f"one of {', '.join(ss.SAMPLERS)}")
    p.add_argument("--pruner", default="median", help=f"one of {', '.join(PRUNERS)}")
    p.add_argument("--sampler-seed", type=int, default=0, help="the sampler's seed")
    p.add_argument("--out", type=Path, default=None, help="study directory")
    p.add_argument("--worker", default=None, help="worker name (default host-pid)")
    p.add_argument("--heartbeat", type=float, default=60.0, help="seconds between heartbeats")
    p.add_argument("--no-progress", action="store_true", help="no per-chunk progress lines")
    add_run_options(p)
    return p


# ------------------------------------------------------------------------------ options


def _scenario_of(path: Path) -> str | None:
    """The space file's scenario (None when unreadable: ``search_space.load`` says why)."""
    try:
        return tomllib.loads(path.read_text()).get("scenario")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None


def _check(args: argparse.Namespace) -> None:
    problem = st.below_minimum([("--trials", args.trials, 1), ("--batch", args.batch, 1)])
    if problem:
        raise st.ConfigError(problem)
    if args.sampler not in ss.SAMPLERS:
        raise st.ConfigError(f"--sampler {args.sampler!r} unknown; allowed: {ss.SAMPLERS}")
    if args.pruner not in PRUNERS:
        raise st.ConfigError(f"--pruner {args.pruner!r} unknown; allowed: {PRUNERS}")
    if not args.heartbeat > 0:
        raise st.ConfigError(f"--heartbeat {args.heartbeat!r} must be > 0 seconds")


def resolve_run(args: argparse.Namespace, search: ss.SearchFile, backend: Any) -> dict:
    """The trials' shared configuration: the file's run, overridden by the command line."""
    cli = {name: getattr(args, name) for name in st.OPTIONS}
    cli["set"] = st.parse_assignments(args.set, "--set")
    resolved = st.resolve(cli, search.run, backend)
    st.with_settings(resolved, [_mid_point(search.space)], backend)  # types check early
    return resolved


def _mid_point(space: dict[str, ss.Param]) -> dict[str, Any]:
    """A valid value of every entry (to type-check the space before anything runs)."""
    out = {}
    for name, p in space.items():
        if p.kind == "categorical":
            out[name] = p.choices[0]
        elif p.kind == "int":
            out[name] = int(p.low)
        else:
            out[name] = float(p.low)
    return out


def open_storage(url: str | None, out: Path) -> Any:
    """An Optuna storage: a journal file path, or an SQLAlchemy URL."""
    import optuna

    if url is None:
        url = str(out / "journal.log")
    if "://" in url:  # workers started together race to create the schema: try again
        return _retrying(lambda: optuna.storages.RDBStorage(url), f"open {url}")
    Path(url).parent.mkdir(parents=True, exist_ok=True)
    from optuna.storages.journal import JournalFileBackend

    return optuna.storages.JournalStorage(JournalFileBackend(url))


def make_study(args, search: ss.SearchFile, storage: Any) -> Any:
    import optuna

    if args.sampler == "tpe":
        sampler = optuna.samplers.TPESampler(seed=args.sampler_seed, constant_liar=True)
    elif args.sampler == "random":
        sampler = optuna.samplers.RandomSampler(seed=args.sampler_seed)
    else:
        grid = {name: p.grid() for name, p in search.space.items()}
        sampler = optuna.samplers.GridSampler(grid, seed=args.sampler_seed)
    pruner = optuna.pruners.MedianPruner() if args.pruner == "median" else None
    return _retrying(
        lambda: optuna.create_study(
            study_name=args.study,
            storage=storage,
            sampler=sampler,
            pruner=pruner or optuna.pruners.NopPruner(),
            direction=search.direction,
            load_if_exists=True,
        ),
        f"create or load study {args.study!r}",
    )


def _retrying(make, what: str, attempts: int = 6):
    """``make()``, tried again after a short random pause while another worker creates the
    same storage schema or study (a race between workers started together)."""
    import random

    from optuna.exceptions import DuplicatedStudyError
    from sqlalchemy.exc import SQLAlchemyError

    for attempt in range(attempts):
        try:
            return make()
        except (SQLAlchemyError, DuplicatedStudyError) as e:
            if attempt == attempts - 1:
                raise RuntimeError(f"could not {what}: {e}") from e
            time.sleep(0.2 + random.random() * (attempt + 1))


# ------------------------------------------------------------------------------ slots


def slot(trial: Any) -> int:
    """The slot a trial fills: its own number, or that of the trial it retries."""
    return int(trial.user_attrs.get("slot", trial.number))


def _counted(trial: Any) -> bool:
    return not trial.user_attrs.get("surplus", False)


def ask_batch(study: Any, space: dict[str, ss.Param], k: int, n_trials: int, worker: str):
    """Up to ``k`` new trials, none past the study's ``n_trials`` slots."""
    from optuna.trial import TrialState

    dists = {name: p.distribution() for name, p in space.items()}
    batch = []
    for _ in range(k):
        trial = study.ask(dists)
        mine = slot(trial)
        slots = sorted({slot(t) for t in study.get_trials(deepcopy=False) if _counted(t)})
        if slots.index(mine) >= n_trials:
            trial.set_user_attr("surplus", True)
            study.tell(trial, state=TrialState.FAIL)
            break
        trial.set_user_attr("slot", mine)
        trial.set_user_attr("worker", worker)
        trial.set_user_attr("heartbeat", time.time())
        batch.append(trial)
    return batch


def recover(study: Any, worker: str, grace_s: float, say) -> int:
    """Fail stale running trials (and this worker's own) and queue each again in its slot."""
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    storage, now, n = study._storage, time.time(), 0
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        beat = t.user_attrs.get("heartbeat") or t.datetime_start.timestamp()
        if t.user_attrs.get("worker") != worker and now - beat <= grace_s:
            continue
        try:  # a finished trial takes no attributes: the reason goes first
            storage.set_trial_user_attr(t._trial_id, "reason", "abandoned")
            if not storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL):
                continue
        except UpdateFinishedTrialError:
            continue  # it finished meanwhile, or another worker failed it first
        study.enqueue_trial(dict(t.params), user_attrs={"slot": slot(t), "retry_of": t.number})
        say(f"trial {t.number} (worker {t.user_attrs.get('worker')}) was abandoned: queued again")
        n += 1
    return n


class Heartbeat:
    """A thread that stamps the batch's trials every ``interval`` seconds while it trains."""

    def __init__(self, trials: Sequence[Any], interval: float):
        self.trials, self.interval = list(trials), interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        while not self._stop.wait(self.interval):
            for trial in self.trials:
                trial.set_user_attr("heartbeat", time.time())

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()


# ------------------------------------------------------------------------------ one batch


def _objective(summary: dict, k: int, metric: str) -> float:
    return float(summary["pooled"][k][f"{metric}_mean"])


def train_batch(resolved_k: dict, trials: list, search: ss.SearchFile, root: Path, args, backend):
    """Train one batch's trials as the K settings of one program; report, prune and tell."""
    from optuna.trial import TrialState

    from experiments.loop import TrainLoop
    from experiments.program import Program
    from experiments.train import versions

    program = Program(resolved_k, backend)
    rd = rdir.create(root, overwrite=False)
    resolved_k["versions"] = versions()
    resolved_k["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    resolved_k["trials"] = [t.number for t in trials]
    rdir.write_json(rd.config, resolved_k)
    pruned: set[int] = set()

    def on_eval(chunk: int, summary: dict, totals: dict):
        import numpy as np

        stop = np.zeros((program.n_settings, program.n_seeds), bool)
        for k, trial in enumerate(trials):
            value = _objective(summary, k, search.metric)
            if k in pruned or not math.isfinite(value):
                continue
            trial.report(value, chunk)
            if trial.should_prune():
                pruned.add(k)
                stop[k] = True
        return stop

    loop = TrainLoop(
        resolved_k, rd, program, not args.no_progress, on_eval=on_eval, nonfinite="halt"
    )
    with Heartbeat(trials, args.heartbeat):
        loop.run(resume=False)
    summary = json.loads(rd.final_json.read_text())
    diverged = {k for k, _, _ in loop.diverged}
    told = []
    for k, trial in enumerate(trials):
        trial.set_user_attr("batch", rd.root.name)
        value = _objective(summary, k, search.metric)
        if k in diverged or not math.isfinite(value):
            trial.set_user_attr("reason", "nonfinite")
            study_tell(trial, state=TrialState.FAIL)
            told.append((trial.number, "FAIL (non-finite loss)"))
        elif k in pruned:
            study_tell(trial, state=TrialState.PRUNED)
            told.append((trial.number, "PRUNED"))
        else:
            study_tell(trial, values=value)
            told.append((trial.number, f"{search.metric} {value:.4g}"))
    return told


def study_tell(trial: Any, **kwargs: Any) -> None:
    """``study.tell`` for an ask-and-tell trial (its own study)."""
    trial.study.tell(trial, **kwargs)


# ------------------------------------------------------------------------------ outputs


def write_outputs(study: Any, search: ss.SearchFile, resolved: dict, out: Path) -> None:
    """``trials.csv``, ``best.toml``, ``history.png`` and ``importance.png`` in ``out``."""
    trials = [t for t in study.get_trials(deepcopy=False) if _counted(t)]
    names = list(search.space)
    cols = ["number", "state", "value", *names, "slot", "worker", "batch", "reason"]
    rows = []
    for t in trials:
        row = {
            "number": t.number,
            "state": t.state.name,
            "value": "" if t.value is None else t.value,
            "slot": slot(t),
            "worker": t.user_attrs.get("worker", ""),
            "batch": t.user_attrs.get("batch", ""),
            "reason": t.user_attrs.get("reason", ""),
        }
        row.update({n: t.params.get(n, "") for n in names})
        rows.append(row)
    tmp = out / f".trials.csv.{os.getpid()}"
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(out / "trials.csv")
    _write_best(study, resolved, out)
    _write_plots(study, out)


def _write_best(study: Any, resolved: dict, out: Path) -> None:
    from optuna.trial import TrialState

    if not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        return
    best = study.best_trial
    options = {n: resolved[n] for n in st.OPTIONS}
    overrides = {**resolved["set"], **best.params}
    comment = (
        f"Best trial {best.number} of study {study.study_name!r}: value {best.value:.6g}.\n"
        f"  python -m experiments.train --config {out / 'best.toml'}"
    )
    tmp = out / f".best.toml.{os.getpid()}"
    tmp.write_text(ss.config_toml(options, overrides, comment))
    tmp.replace(out / "best.toml")


def _write_plots(study: Any, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna.visualization.matplotlib as ovm
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    plots = [("history.png", ovm.plot_optimization_history, 1)]
    plots.append(("importance.png", ovm.plot_param_importances, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Optuna marks its matplotlib plots experimental
        for name, plot, needed in plots:
            if len(complete) < needed:
                continue
            ax = plot(study)
            ax.figure.tight_layout()
            ax.figure.savefig(out / name, dpi=110)
            plt.close(ax.figure)


# ------------------------------------------------------------------------------ main


def run_worker(args, search: ss.SearchFile, resolved: dict, backend: Any, out: Path) -> int:
    storage = open_storage(args.storage, out)
    study = make_study(args, search, storage)
    worker = args.worker or f"{socket.gethostname()}-{os.getpid()}"
    grace = STALE_BEATS * args.heartbeat
    n_trials = args.trials
    if args.sampler == "grid":
        size = math.prod(len(p.grid()) for p in search.space.values())
        if n_trials > size:
            print(f"--trials {n_trials} > the grid's {size} points: {size} trials", file=sys.stderr)
            n_trials = size
    say = lambda msg: print(f"[{worker}] {msg}", file=sys.stderr)  # noqa: E731
    while True:
        recover(study, worker, grace, say)
        trials = ask_batch(study, search.space, args.batch, n_trials, worker)
        if not trials:
            break
        numbers = [t.number for t in trials]
        resolved_k = st.with_settings(resolved, [t.params for t in trials], backend)
        root = out / "batches" / f"{worker}_trials_{numbers[0]}-{numbers[-1]}"
        say(f"trials {numbers}: one program of {len(trials)} settings × {resolved['seeds']} seeds")
        for number, result in train_batch(resolved_k, trials, search, root, args, backend):
            say(f"trial {number}: {result}")
        write_outputs(study, search, resolved, out)
    write_outputs(study, search, resolved, out)
    say(f"study {args.study!r} has its {n_trials} trials; results in {out}")
    return 0


def main(argv: Sequence[str] | None = None, backend: Any = None) -> int:
    args = st.parse_cli(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a bad option (2)
        return args
    from experiments.train import load_backend

    try:
        _check(args)
        backend = backend or load_backend(_scenario_of(args.space))
        search = ss.load(args.space, dict(backend.SWEEPABLE))
        resolved = resolve_run(args, search, backend)
        if args.sampler == "grid":
            for p in search.space.values():
                p.grid()
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_OPTIONS
    out = args.out or Path("runs") / f"sweep_{args.study}"
    out.mkdir(parents=True, exist_ok=True)
    try:
        return run_worker(args, search, resolved, backend, out)
    except KeyboardInterrupt:
        print("\ninterrupted; start the worker again to continue the study", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
