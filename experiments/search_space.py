"""The search-space file of :mod:`experiments.sweep`: the run, the space and the objective.

A TOML file holds the options of ``experiments.train`` (``scenario``, ``algo``, ``steps``,
``seeds``, ``chunk``, ``eval_every``, ...), its ``[set]`` table of fixed overrides, and::

    [space]                  # one entry per searched hyperparameter (a sweepable key)
    lr = {low = 1e-4, high = 3e-3, log = true}      # float, log-uniform
    gamma = {low = 0.95, high = 0.995}              # float, uniform
    target_period = {low = 100, high = 1000, step = 100}   # int (both bounds integers)
    eps_decay_frac = {choices = [0.1, 0.2, 0.3]}    # categorical

    [objective]              # optional; defaults shown
    metric = "cubes_delivered"   # a final-evaluation metric (see OBJECTIVE_METRICS)
    direction = "maximize"       # default: minimize for time_cost and robot_collisions

Every error names the file, the entry and the allowed values, before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from experiments import settings as st

# final-evaluation metrics (experiments.logging_utils.EVAL_LABELS) -> default direction
OBJECTIVE_METRICS = {
    "cubes_delivered": "maximize",
    "time_cost": "minimize",
    "robot_collisions": "minimize",
    "return": "maximize",
    "win_rate": "maximize",
}
SAMPLERS = ("tpe", "random", "grid")
_ENTRY_KEYS = {"low", "high", "log", "step", "choices"}


@dataclasses.dataclass(frozen=True)
class Param:
    """One searched hyperparameter: ``kind`` "float", "int" or "categorical"."""

    name: str
    kind: str
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    step: float | int | None = None
    choices: tuple[Any, ...] = ()

    def distribution(self) -> Any:
        """The Optuna distribution of this entry."""
        from optuna import distributions as d

        if self.kind == "categorical":
            return d.CategoricalDistribution(self.choices)
        if self.kind == "int":
            return d.IntDistribution(self.low, self.high, log=self.log, step=self.step or 1)
        return d.FloatDistribution(self.low, self.high, log=self.log, step=self.step)

    def grid(self) -> list[Any]:
        """Every value of this entry, for the grid sampler (floats need ``choices``)."""
        if self.kind == "categorical":
            return list(self.choices)
        if self.kind == "int" and not self.log:
            return list(range(int(self.low), int(self.high) + 1, int(self.step or 1)))
        raise st.ConfigError(
            f"--sampler grid: {self.name!r} is a continuous range; give it choices = [...] "
            "(the grid sampler needs every entry categorical or a linear int range)"
        )


@dataclasses.dataclass(frozen=True)
class SearchFile:
    """A parsed search-space file: the run's options, the space and the objective."""

    run: dict[str, Any]  # experiments.train options and the [set] table
    space: dict[str, Param]
    metric: str
    direction: str


def parse_entry(name: str, entry: Any, where: str) -> Param:
    """One ``[space]`` entry (see the module docstring)."""
    if not isinstance(entry, Mapping):
        raise st.ConfigError(f"{where}: space entry {name!r} must be a table like {{low, high}}")
    bad = sorted(set(entry) - _ENTRY_KEYS)
    if bad:
        raise st.ConfigError(
            f"{where}: space entry {name!r} has unknown fields {bad}; allowed: "
            f"{sorted(_ENTRY_KEYS)}"
        )
    if "choices" in entry:
        choices = entry["choices"]
        if set(entry) != {"choices"}:
            raise st.ConfigError(f"{where}: {name!r}: choices cannot be mixed with low/high")
        if not isinstance(choices, list) or not choices:
            raise st.ConfigError(f"{where}: {name!r}: choices must be a non-empty list")
        return Param(name, "categorical", choices=tuple(choices))
    if "low" not in entry or "high" not in entry:
        raise st.ConfigError(f"{where}: {name!r} needs low and high (or choices = [...])")
    low, high = entry["low"], entry["high"]
    for bound, value in (("low", low), ("high", high)):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise st.ConfigError(f"{where}: {name!r}: {bound} = {value!r} is not a number")
        if not math.isfinite(value):
            raise st.ConfigError(f"{where}: {name!r}: {bound} = {value!r} is not finite")
    if not low < high:
        raise st.ConfigError(f"{where}: {name!r}: low = {low!r} must be below high = {high!r}")
    log = entry.get("log", False)
    if not isinstance(log, bool):
        raise st.ConfigError(f"{where}: {name!r}: log = {log!r} must be true or false")
    if log and low <= 0:
        raise st.ConfigError(f"{where}: {name!r}: log = true needs low > 0 (got {low!r})")
    step = entry.get("step")
    if step is not None and (isinstance(step, bool) or not step > 0):
        raise st.ConfigError(f"{where}: {name!r}: step = {step!r} must be a positive number")
    if step is not None and log:
        raise st.ConfigError(f"{where}: {name!r}: step and log = true cannot be combined")
    is_int = isinstance(low, int) and isinstance(high, int)
    if is_int and step is not None and not isinstance(step, int):
        raise st.ConfigError(f"{where}: {name!r}: an int range needs an integer step")
    return Param(name, "int" if is_int else "float", low, high, log, step)


def parse_space(space: Any, sweepable: Mapping[str, str], where: str) -> dict[str, Param]:
    """The ``[space]`` table: names must be sweepable keys (short or full)."""
    if not isinstance(space, Mapping) or not space:
        raise st.ConfigError(f"{where}: needs a non-empty [space] table")
    out = {}
    for name, entry in space.items():
        st.sweepable_key(name, sweepable, f"{where}: {name!r}")
        out[name] = parse_entry(name, entry, where)
    return out


def load(path: Path, sweepable: Mapping[str, str]) -> SearchFile:
    """Read and check a search-space file (raises ``settings.ConfigError``)."""
    where = f"--space {str(path)!r}"
    if not path.is_file():
        raise st.ConfigError(f"{where}: no such file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise st.ConfigError(f"{where}: cannot parse ({e})") from None
    space = parse_space(data.pop("space", None), sweepable, where)
    objective = data.pop("objective", {})
    if not isinstance(objective, Mapping) or set(objective) - {"metric", "direction"}:
        raise st.ConfigError(f"{where}: [objective] takes only metric and direction")
    metric = objective.get("metric", "cubes_delivered")
    if metric not in OBJECTIVE_METRICS:
        raise st.ConfigError(
            f"{where}: objective metric {metric!r} unknown; allowed: {', '.join(OBJECTIVE_METRICS)}"
        )
    direction = objective.get("direction", OBJECTIVE_METRICS[metric])
    if direction not in ("maximize", "minimize"):
        raise st.ConfigError(
            f"{where}: objective direction {direction!r} not in ('maximize', 'minimize')"
        )
    run = st.check_config_data(data, where, ("set",))
    return SearchFile(dict(run), space, metric, direction)


def toml_value(x: Any) -> str:
    """A TOML literal for a scalar (str, bool, int, float)."""
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, int | float):
        return repr(x)
    if isinstance(x, str):
        return '"' + x.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"no TOML literal for {x!r}")


def config_toml(options: Mapping[str, Any], overrides: Mapping[str, Any], comment: str) -> str:
    """An ``experiments.train --config`` file: options, then the ``[set]`` table."""
    lines = [f"# {line}" for line in comment.splitlines()]
    lines += [f"{k} = {toml_value(v)}" for k, v in options.items()]
    lines += ["", "[set]"]
    lines += [f'"{k}" = {toml_value(v)}' for k, v in overrides.items()]
    return "\n".join(lines) + "\n"
