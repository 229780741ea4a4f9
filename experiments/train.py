"""Train S seeds × K hyperparameter settings in one compiled program and write a run directory.

    python -m experiments.train --scenario 4L-SmallEmpty --algo qrainbow --seeds 4 --steps 200000
    python -m experiments.train --set learner.lr=1e-3 --set train.n_envs=16 --sweep lr=1e-3,3e-4
    python -m experiments.train --config experiments/configs/smoke.toml --out runs/smoke
    python -m experiments.train --resume runs/smoke              # continue from the last checkpoint

``--steps`` counts robot decisions per seed. Every option is validated before the run directory
is created or touched; a bad value exits with code 2. See :mod:`experiments.run_dir` for what
is written, :mod:`experiments.checkpoint` for checkpoints. Exit codes: 0 done, 2 bad options,
3 non-finite loss (the last good checkpoint is kept), 130 interrupted.
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from experiments import run_dir as rdir
from experiments import settings as st
from experiments.loop import EXIT_INTERRUPTED, EXIT_NONFINITE, TrainLoop

EXIT_BAD_OPTIONS = 2
__all__ = ["EXIT_BAD_OPTIONS", "EXIT_INTERRUPTED", "EXIT_NONFINITE", "main"]
RESUME_CHANGEABLE: tuple[str, ...] = ()


def build_parser(sweepable: Sequence[str] = ()) -> argparse.ArgumentParser:
    sweep_names = f"Sweepable (vmapped) keys: {', '.join(sweepable)}. " if sweepable else ""
    p = argparse.ArgumentParser(
        prog="python -m experiments.train",
        description="Train Qrainbow (or a baseline) on a grid-world scenario: S seeds × K "
        "hyperparameter settings in one compiled JAX program, with logs, TensorBoard, curves, "
        "evaluation tables and resumable checkpoints in a run directory.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Override keys: learner.<field> (e.g. learner.lr, learner.replay.capacity), "
        "train.<field> (e.g. train.n_envs), env.<name> (cells_per_metre, n_cubes, "
        "gamma_primitive, primitive_steps_per_cell, robot_penalty, obstacle_penalty); a bare "
        "name if unambiguous. "
        f"{sweep_names}Exit codes: 0 done, 2 bad option, 3 non-finite loss, 130 interrupted.",
    )
    add_run_options(p)
    p.add_argument(
        "--sweep",
        dest="sweep",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="sweep a vmappable hyperparameter over comma-separated values; repeatable, "
        "the grid of all values is trained in one program (default: none)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="JSON or TOML file with these options and 'set'/'sweep' tables; "
        "command-line flags win (default: none)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="run directory (default: runs/<scenario>_<algo>_<date-time>)",
    )
    p.add_argument(
        "--resume",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="continue RUN_DIR from its latest complete checkpoint, with its stored "
        "configuration (default: off)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing run directory (default: refuse)",
    )
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the resolved configuration as a --config TOML file that spells out every "
        "value, and exit without training (default: off)",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress output (default: a bar when stderr is a terminal, else one line per "
        "evaluation)",
    )
    return p


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options every command that trains shares (``settings.OPTIONS``) and ``--set``."""
    from gridworld import SCENARIOS
    from qrainbow_jax.config import PRESETS
    from qrainbow_jax.smax import MAPS

    smax = ", ".join(st.SMAX_PREFIX + m for m in MAPS)
    choices = {"scenario": (*SCENARIOS, f"or a SMAX map: {smax}"), "algo": PRESETS}
    for name, (default, help_) in st.OPTIONS.items():
        flag = "--" + name.replace("_", "-")
        if name in choices:
            help_ = f"{help_}: {', '.join(choices[name])}"
        p.add_argument(
            flag,
            dest=name,
            default=None,
            metavar=name.upper(),
            help=f"{help_} (default: {default})",
        )
    p.add_argument(
        "--set",
        dest="set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value; repeatable (default: none)",
    )


def enable_compilation_cache() -> None:
    """jax's persistent compilation cache ($JAX_COMPILATION_CACHE_DIR, else <repo>/.cache/jax)."""
    import os

    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    root = Path(__file__).resolve().parents[1] / ".cache" / "jax"
    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(root)
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def load_backend(scenario: str | None = None) -> Any:
    """The trainer backend of ``scenario`` (imported on first use): :mod:`experiments.smax_backend`
    for ``smax:<map>``, else :mod:`experiments.backend` (the grid world). Turns on jax's
    persistent compilation cache first (:func:`enable_compilation_cache`).

    Raises:
        settings.ConfigError: the backend cannot be imported (for example jax is missing).
    """
    enable_compilation_cache()
    try:
        if scenario is not None and str(scenario).startswith(st.SMAX_PREFIX):
            from experiments import smax_backend as backend
        else:
            from experiments import backend
    except ImportError as e:
        raise st.ConfigError(f"the trainer is not available ({e})") from None
    return backend


def scenario_of(args: argparse.Namespace) -> str | None:
    """The scenario a command asks for: ``--scenario``, else the ``--config`` file's, else the
    stored run's with ``--resume`` (None: the default). Unreadable files are left to the
    checks that name them."""
    try:
        if args.resume is not None:
            return rdir.RunDir(args.resume).read_config().get("scenario")
        if args.scenario is not None:
            return args.scenario
        if args.config is not None:
            return st.load_config_file(args.config).get("scenario")
    except (OSError, ValueError, rdir.RunDirError):
        return None
    return None


def versions() -> dict[str, Any]:
    """Library versions, devices and the git commit, for the resolved config."""
    import importlib.metadata as md

    import jax

    out: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("jax", "jaxlib", "flax", "optax", "chex", "orbax-checkpoint", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    out["devices"] = [str(d) for d in jax.devices()]
    try:
        root = Path(__file__).resolve().parents[1]
        git = ["git", "-C", str(root)]
        out["git_commit"] = subprocess.run(
            [*git, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            [*git, "status", "--porcelain"], capture_output=True, text=True, timeout=5
        ).stdout
        out["git_dirty"] = bool(dirty.strip())
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def _resolve_options(args: argparse.Namespace, backend: Any) -> dict[str, Any]:
    """The configuration the options and ``--config`` file resolve to (nothing written)."""
    file_data = st.load_config_file(args.config) if args.config else None
    cli = {name: getattr(args, name) for name in st.OPTIONS}
    cli["set"] = st.parse_assignments(args.set, "--set")
    cli["sweep"] = st.parse_assignments(args.sweep, "--sweep")
    return st.resolve(cli, file_data, backend)


def _resolve_new(args: argparse.Namespace, backend: Any) -> tuple[dict[str, Any], Path]:
    resolved = _resolve_options(args, backend)
    out = args.out or rdir.default_root(resolved["scenario"], resolved["algo"])
    rdir.check_new(out, args.overwrite)
    return resolved, out


def _resolve_resume(args: argparse.Namespace, backend: Any) -> dict[str, Any]:
    given = [n for n in st.OPTIONS if getattr(args, n) is not None and n not in RESUME_CHANGEABLE]
    given += [f for f, v in (("set", args.set), ("sweep", args.sweep)) if v]
    given += [f for f, v in (("config", args.config), ("out", args.out)) if v is not None]
    given += ["overwrite"] if args.overwrite else []
    if given:
        flags = ", ".join("--" + g.replace("_", "-") for g in given)
        raise st.ConfigError(
            f"--resume takes the configuration from RUN_DIR/config.json; {flags} cannot be "
            f"changed (allowed with --resume: --no-progress)"
        )
    rdir.check_resume(args.resume)
    stored = rdir.RunDir(args.resume).read_config()
    cli = {n: stored[n] for n in st.OPTIONS}
    cli["set"] = dict(stored["set"])
    cli["sweep"] = {k: ",".join(map(str, v)) for k, v in stored["sweep"].items()}
    resolved = st.resolve(cli, None, backend)
    for key in ("learner", "train", "settings", "seed_values", "env"):
        if _jsonable(resolved[key]) != stored[key]:
            print(
                f"warning: the {key!r} section resolves differently from {args.resume}/config.json "
                "(changed defaults in the code?); using the stored run's overrides",
                file=sys.stderr,
            )
    for key in ("versions", "created", "command", "history"):
        if key in stored:
            resolved[key] = stored[key]
    return resolved


def _jsonable(x: Any) -> Any:
    import json

    return json.loads(json.dumps(x, default=rdir.json_default))


def main(
    argv: Sequence[str] | None = None,
    backend: Any = None,
    on_chunk: Callable[[int, str], None] | None = None,
) -> int:
    """CLI entry point; returns the exit code.

    ``backend`` replaces the real trainer (tests); ``on_chunk(chunk, stage)`` is called after
    each chunk's metrics are written (``stage="logged"``) and after its checkpoint
    (``"saved"``): tests raise from it to simulate a kill.
    """
    try:
        sweepable = tuple((backend or load_backend()).SWEEPABLE)
    except (ImportError, ValueError, AttributeError):
        sweepable = ()
    args = st.parse_cli(build_parser(sweepable), argv)
    if isinstance(args, int):  # --help (0) or a bad option (2)
        return args
    try:
        backend = backend or load_backend(scenario_of(args))
        if args.print_config:
            print(st.as_toml(_resolve_options(args, backend), backend), end="")
            return 0
        if args.resume is not None:
            resolved = _resolve_resume(args, backend)
            root, resume = args.resume, True
        else:
            resolved, root = _resolve_new(args, backend)
            resume = False
        from experiments.program import Program

        program = Program(resolved, backend)
    except (ValueError, rdir.RunDirError) as e:  # ConfigError, or the trainer's own checks
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_OPTIONS
    if resume:
        rd = rdir.RunDir(root)
        history = list(resolved.get("history", []))
        history.append({"resumed": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": list(argv or [])})
        resolved["history"] = history
    else:
        rd = rdir.create(root, args.overwrite)
        resolved["versions"] = versions()
        resolved["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        resolved["command"] = ["python", "-m", "experiments.train", *(argv or sys.argv[1:])]
    rdir.write_json(rd.config, resolved)
    loop = TrainLoop(resolved, rd, program, progress=not args.no_progress, on_chunk=on_chunk)
    try:
        return loop.run(resume)
    except KeyboardInterrupt:
        loop.close()
        loop.status("interrupted")
        print(f"\ninterrupted; continue with --resume {rd.root}", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
