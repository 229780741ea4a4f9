"""The run directory: its layout, creation rules, and small atomic JSON helpers.

Layout::

    RUN_DIR/
        config.json              resolved configuration (versions, seeds, settings, command)
        status.json              running / finished / failed (and why), progress counters
        metrics/<member>.jsonl   one row per chunk per (setting, seed): training metrics
        metrics/eval.jsonl       one row per evaluation per (setting, seed)
        tb/<member>/             TensorBoard event files
        curves/*.png             learning curves: mean over seeds, 95% t-interval band
        final_eval.md|json       final evaluation: per seed and pooled over seeds
        checkpoints/chunk_*/     orbax checkpoints with a sha256 manifest
        eval/                    ``python -m experiments.evaluate`` output

``<member>`` is ``seed<seed>`` with one setting, ``k<k>_seed<seed>`` with a sweep.
Nothing in an existing run directory is replaced unless the caller passed ``--overwrite``
(then only a directory that is empty or holds a ``config.json`` is wiped).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any


class RunDirError(ValueError):
    """The run directory cannot be used as asked (exists, missing, not a run directory)."""


class RunDir:
    """Paths of one run directory."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    config = property(lambda self: self.root / "config.json")
    status = property(lambda self: self.root / "status.json")
    metrics = property(lambda self: self.root / "metrics")
    eval_log = property(lambda self: self.root / "metrics" / "eval.jsonl")
    tb = property(lambda self: self.root / "tb")
    curves = property(lambda self: self.root / "curves")
    checkpoints = property(lambda self: self.root / "checkpoints")
    eval_dir = property(lambda self: self.root / "eval")
    final_md = property(lambda self: self.root / "final_eval.md")
    final_json = property(lambda self: self.root / "final_eval.json")

    def member_log(self, member: str) -> Path:
        return self.metrics / f"{member}.jsonl"

    def read_config(self) -> dict[str, Any]:
        return json.loads(self.config.read_text())


def member_names(n_settings: int, seeds: list[int]) -> list[list[str]]:
    """[K][S] member names (``seed3``, or ``k1_seed3`` with a sweep)."""
    if n_settings == 1:
        return [[f"seed{s}" for s in seeds]]
    return [[f"k{k}_seed{s}" for s in seeds] for k in range(n_settings)]


def default_root(scenario: str, algo: str) -> Path:
    return Path("runs") / f"{scenario}_{algo}_{time.strftime('%Y%m%d-%H%M%S')}"


def check_new(root: Path, overwrite: bool) -> None:
    """Raise :class:`RunDirError` if ``root`` may not be (re)created; touches nothing."""
    if root.exists() and not root.is_dir():
        raise RunDirError(f"--out {str(root)!r} exists and is not a directory")
    if not root.exists() or not any(root.iterdir()):
        return
    if not overwrite:
        raise RunDirError(
            f"run directory {str(root)!r} already exists and is not empty; pass --overwrite to "
            f"replace it or --resume {str(root)!r} to continue it"
        )
    if not (root / "config.json").is_file():
        raise RunDirError(
            f"refusing to --overwrite {str(root)!r}: it is not empty and holds no config.json, "
            "so it does not look like a run directory"
        )


def check_resume(root: Path) -> None:
    if not (root / "config.json").is_file():
        raise RunDirError(
            f"--resume {str(root)!r}: not a run directory (no config.json); "
            "start a new run with --out"
        )


def create(root: Path, overwrite: bool) -> RunDir:
    """Create (or, with ``overwrite``, wipe and recreate) the run directory."""
    check_new(root, overwrite)
    if root.exists() and overwrite:
        shutil.rmtree(root)
    rd = RunDir(root)
    for d in (rd.root, rd.metrics, rd.tb, rd.curves, rd.checkpoints):
        d.mkdir(parents=True, exist_ok=True)
    return rd


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (temporary file + rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=json_default) + "\n")
    os.replace(tmp, path)


def json_default(x: Any) -> Any:
    """``json.dumps(default=...)`` hook: numpy scalars and arrays as Python values, paths as str.

    Raises:
        TypeError: ``x`` is none of these.
    """
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
