"""Resolve the experiment configuration once: defaults < ``--config FILE`` < command-line flags.

Everything is validated here, before any run directory is created or touched. A bad value
raises :class:`ConfigError` naming the value and the allowed ones (the CLI exits with code 2).

Override keys (``--set key=value``, repeatable; in a config file the ``set`` table):

* ``learner.<field>`` / ``learner.<section>.<field>`` (``learner.lr=1e-3``,
  ``learner.replay.capacity=64``): :class:`qrainbow_jax.config.LearnerConfig`;
* ``train.<field>`` (``train.n_envs=16``): the trainer's ``TrainConfig``;
* ``env.<name>`` (``env.cells_per_metre=24``, ``env.n_cubes=4``): ``gridworld.make`` overrides;
* a bare name is looked up in that order and must be unambiguous (``lr=1e-3``).

Sweeps (``--sweep key=v1,v2``, repeatable): the grid (Cartesian product) of the values becomes
K hyperparameter settings, each trained with every seed in one compiled program. Only the
trainer's vmappable keys (``backend.SWEEPABLE``) may be swept.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from qrainbow_jax.config import parse_value

FORMAT = 1
SMAX_PREFIX = "smax:"  # scenario names of SMAX maps: smax:<map>
ENV_KEYS = (
    "cells_per_metre",
    "gamma_primitive",
    "primitive_steps_per_cell",
    "n_cubes",
    "robot_penalty",
    "obstacle_penalty",
)
# Top-level options: name -> (default, help). The CLI and config files share these names.
OPTIONS: dict[str, tuple[Any, str]] = {
    "scenario": (
        "4L-SmallEmpty",
        "grid-world scenario: one of the paper's 16, or any team composed the same way "
        "(e.g. 1L-SmallEmpty, 3L1P-LargeEmpty); or smax:<map>",
    ),
    "algo": ("qrainbow", "algorithm preset"),
    "seeds": (1, "number of seeds S (seed values seed, seed+1, ...)"),
    "seed": (0, "first seed value"),
    "steps": (200_000, "robot decisions (SMAX: env steps) to train per seed (per setting)"),
    "chunk": (200, "training iterations per compiled chunk (log/checkpoint granularity)"),
    "eval_every": (10, "evaluate every N chunks (0: only the final evaluation)"),
    "eval_episodes": (20, "episodes per evaluation (per seed and setting)"),
    "checkpoint_every": (5, "save a checkpoint every N chunks (and at the end)"),
    "keep_checkpoints": (2, "complete checkpoints kept on disk (>= 2 keeps a fallback)"),
    "baseline_episodes": (
        20,
        "episodes of the random and scripted policies evaluated beside the final evaluation "
        "(0: none)",
    ),
}
INT_OPTIONS = {
    # name: minimum
    "seeds": 1,
    "seed": 0,
    "steps": 1,
    "chunk": 1,
    "eval_every": 0,
    "eval_episodes": 1,
    "checkpoint_every": 1,
    "keep_checkpoints": 1,
    "baseline_episodes": 0,
}


class ConfigError(ValueError):
    """A bad option value; the message names it and the allowed values."""


def parse_cli(parser: Any, argv: Sequence[str] | None) -> Any:
    """The parsed options, or argparse's exit code as an ``int`` (0 after ``--help``, 2 for a
    bad option) for a ``main`` that returns its code instead of exiting."""
    try:
        return parser.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)


def option_defaults(backend: Any) -> dict[str, Any]:
    """The defaults of ``OPTIONS`` with the backend's own (``backend.OPTION_DEFAULTS``)."""
    return {n: d for n, (d, _) in OPTIONS.items()} | dict(getattr(backend, "OPTION_DEFAULTS", {}))


def check_scenario(scenario: str, backend: Any) -> None:
    """ValueError unless the backend trains on ``scenario`` (the grid world's by default)."""
    check = getattr(backend, "check_scenario", None)
    if check is not None:
        check(scenario)
        return
    from gridworld import parse_scenario

    parse_scenario(scenario)


def env_keys(backend: Any) -> tuple[str, ...]:
    """The ``env.<name>`` override keys of the backend's environment."""
    return tuple(getattr(backend, "ENV_KEYS", ENV_KEYS))


def parse_scalar(text: str, current: Any, key: str) -> Any:
    """Parse ``text`` to the type of ``current`` (see ``config.parse_value``), naming ``key``."""
    try:
        return parse_value(text, current)
    except ValueError as e:
        kind = type(current).__name__
        raise ConfigError(f"malformed value {key}={text!r}: {e} (the field is a {kind})") from None


def below_minimum(checks: Iterable[tuple[str, int, int]]) -> str | None:
    """The error message of the first ``(flag, value, minimum)`` whose value is below its
    minimum, or None when every value is allowed."""
    for flag, value, lo in checks:
        if value < lo:
            return f"{flag}={value} must be an integer >= {lo}"
    return None


def _int_option(name: str, value: Any) -> int:
    lo = INT_OPTIONS[name]
    flag = "--" + name.replace("_", "-")
    if isinstance(value, bool) or not isinstance(value, int | str):
        raise ConfigError(f"{flag}={value!r} must be an integer >= {lo}")
    try:
        v = int(value)
    except ValueError:
        raise ConfigError(f"{flag}={value!r} must be an integer >= {lo}") from None
    if v < lo:
        raise ConfigError(f"{flag}={v} must be an integer >= {lo}")
    return v


def load_config_file(path: Path) -> dict[str, Any]:
    """A JSON or TOML file with the option names, plus ``set`` and ``sweep`` tables."""
    if not path.is_file():
        raise ConfigError(f"--config {str(path)!r}: no such file")
    text = path.read_text()
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"--config {str(path)!r}: cannot parse ({e})") from None
    if isinstance(data, dict) and data.get("format") == FORMAT and "learner" in data:
        data = run_options(data)  # a run directory's config.json: run it again
    return check_config_data(data, f"--config {str(path)!r}", ("set", "sweep"))


def run_options(resolved: Mapping[str, Any]) -> dict[str, Any]:
    """The options, ``set`` and ``sweep`` of a resolved configuration (a run's config.json),
    which resolve to the same configuration again."""
    out = {name: resolved[name] for name in OPTIONS if name in resolved}
    out["set"] = dict(resolved.get("set", {}))
    sweep = resolved.get("sweep", {})
    out["sweep"] = {k: list(v) if not isinstance(v, str) else v for k, v in sweep.items()}
    return out


def check_config_data(data: Any, where: str, tables: Sequence[str]) -> dict[str, Any]:
    """``data`` if it holds only option names and the given tables of key = value."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: top level must be a table/object")
    allowed = set(OPTIONS) | set(tables)
    bad = sorted(set(data) - allowed)
    if bad:
        raise ConfigError(f"{where}: unknown keys {bad}; allowed: {sorted(allowed)}")
    for name in tables:
        if not isinstance(data.get(name, {}), dict):
            raise ConfigError(f"{where}: {name!r} must be a table of key = value")
    return data


def _lookup(key: str, learner: Any, train: Any, backend: Any) -> tuple[str, str]:
    """(section, field) of an override key; section in learner/train/env."""
    from qrainbow_jax import config as qc

    learner_keys = _learner_keys(learner, qc)
    try:
        qc.refuse_removed(key.removeprefix("learner."))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    owned = getattr(backend, "CLI_OWNED", {})
    for name, option in owned.items():
        if key in (name, f"train.{name}"):
            flag = "--" + option.replace("_", "-")
            raise ConfigError(f"{key!r} is set by {flag}; use {flag} instead of --set")
    t_keys = train_keys(backend)
    e_keys = env_keys(backend)
    if "." in key and key in learner_keys:  # "replay.capacity": a learner section
        return "learner", key
    if "." in key:
        section, rest = key.split(".", 1)
        ok = {
            "learner": rest in learner_keys,
            "train": rest in t_keys,
            "env": rest in e_keys,
        }
        if section not in ok:
            raise ConfigError(
                f"unknown key {key!r}: sections are learner., train., env. (or a bare field name)"
            )
        if not ok[section]:
            allowed = {
                "learner": sorted(learner_keys),
                "train": sorted(t_keys),
                "env": list(e_keys),
            }[section]
            names = ", ".join(allowed) or "none"
            raise ConfigError(f"unknown key {key!r}; {section} keys: {names}")
        return section, rest
    owners = [
        s
        for s, keys in (("learner", learner_keys), ("train", t_keys), ("env", set(e_keys)))
        if key in keys
    ]
    if len(owners) == 1:
        return owners[0], key
    if not owners:
        raise ConfigError(
            f"unknown key {key!r}; learner keys: {', '.join(sorted(learner_keys))}; "
            f"train keys: {', '.join(sorted(t_keys))}; env keys: {', '.join(e_keys) or 'none'}"
        )
    raise ConfigError(f"ambiguous key {key!r}: prefix it with one of {[o + '.' for o in owners]}")


def _learner_keys(learner: Any, qc: Any) -> set[str]:
    keys = set()
    for f in dataclasses.fields(learner):
        value = getattr(learner, f.name)
        if dataclasses.is_dataclass(value):
            keys |= {f"{f.name}.{g.name}" for g in dataclasses.fields(value)}
            keys |= {g.name for g in dataclasses.fields(value)} - {
                h.name for h in dataclasses.fields(learner)
            }
        else:
            keys.add(f.name)
    return keys


def _learner_current(learner: Any, field: str) -> Any:
    if "." in field:
        section, name = field.split(".", 1)
        return getattr(getattr(learner, section), name)
    if hasattr(learner, field):
        return getattr(learner, field)
    for f in dataclasses.fields(learner):
        sub = getattr(learner, f.name)
        if dataclasses.is_dataclass(sub) and hasattr(sub, field):
            return getattr(sub, field)
    raise KeyError(field)


def _train_current(train: Any, field: str) -> Any:
    """Current value of a TrainConfig field; for ``None`` defaults a typed stand-in."""
    value = getattr(train, field)
    if value is not None:
        return value
    hint = str({f.name: f.type for f in dataclasses.fields(train)}[field])
    return 0.0 if "float" in hint else 0 if "int" in hint else ""


def _parse_train(raw: Any, train: Any, field: str, key: str) -> Any:
    current = getattr(train, field)
    if current is None and str(raw).strip().lower() in ("none", "null"):
        return None
    return parse_scalar(raw, _train_current(train, field), key)


def train_keys(backend: Any) -> set[str]:
    return set(backend.TRAIN_FIELDS) - set(getattr(backend, "CLI_OWNED", {}))


def apply_overrides(
    algo: str, overrides: Mapping[str, Any], backend: Any, owned: Mapping[str, Any] | None = None
) -> tuple[Any, Any, dict[str, Any]]:
    """(LearnerConfig, TrainConfig, env overrides) for the preset ``algo`` with ``overrides``.

    Values may be strings (parsed to the field's type) or already typed (config files).
    ``owned`` are the TrainConfig fields the CLI sets from its own options (``--steps`` ->
    ``total_decisions``, ``--chunk`` -> ``chunk_iterations``).
    """
    from qrainbow_jax import config as qc

    owned = dict(owned or {})
    try:
        learner = backend.base_learner(algo)
        train = backend.make_train(learner, owned)
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None
    env: dict[str, Any] = {}
    env_defaults = {"cells_per_metre": 24, "gamma_primitive": 0.95}
    env_defaults |= {"primitive_steps_per_cell": 1, "n_cubes": 1}
    from gridworld import constants as gc

    env_defaults |= {"robot_penalty": gc.ROBOT_PENALTY, "obstacle_penalty": gc.OBSTACLE_PENALTY}
    learner_set: dict[str, Any] = {}
    train_set: dict[str, Any] = {}
    for key, raw in overrides.items():
        section, field = _lookup(key, learner, train, backend)
        if section == "learner":
            learner_set[field] = parse_scalar(raw, _learner_current(learner, field), key)
        elif section == "train":
            train_set[field] = _parse_train(raw, train, field, key)
        else:
            env[field] = parse_scalar(raw, env_defaults[field], key)
    try:
        if learner_set:
            learner = qc.with_values(learner, learner_set)  # typed values, validated
        train = backend.make_train(learner, {**owned, **train_set})
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None
    return learner, train, env


def sweepable_key(key: str, sweepable: Mapping[str, str], what: str) -> str:
    """The full config key of a sweepable name (``lr`` or ``learner.lr``), else an error."""
    full = sweepable.get(key) or (key if key in sweepable.values() else None)
    if full is None:
        raise ConfigError(
            f"{what} is not a vmappable hyperparameter; allowed: {', '.join(sorted(sweepable))} "
            "(structural settings change the program's shapes: run them separately)"
        )
    return full


def sweep_settings(sweep: Mapping[str, Any], backend: Any) -> list[dict[str, str]]:
    """The grid of sweep values: a list of K ``{key: value}`` dicts (K = 1 without a sweep)."""
    names, values = [], []
    for key, vals in sweep.items():
        full = sweepable_key(key, backend.SWEEPABLE, f"--sweep {key!r}")
        if isinstance(vals, str):
            vals = [v for v in vals.split(",") if v.strip()]
        if not isinstance(vals, list | tuple) or not vals:
            raise ConfigError(f"--sweep {key}= needs a comma-separated list of values")
        names.append(full)
        values.append([str(v) for v in vals])
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*values)]


def parse_assignments(items: Sequence[str], flag: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        if "=" not in item or not item.split("=", 1)[0].strip():
            raise ConfigError(f"{flag} {item!r} must look like key=value")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def resolve(
    cli: Mapping[str, Any], file_data: Mapping[str, Any] | None, backend: Any
) -> dict[str, Any]:
    """The resolved, validated configuration as a JSON-ready dict.

    Args:
      cli: options given on the command line (None = not given), plus ``set``/``sweep`` dicts.
      file_data: the parsed ``--config`` file or None.
      backend: the trainer module (``TrainConfig``, ``SWEEPABLE``, ``ALGOS``).
    """
    file_data = dict(file_data or {})
    out: dict[str, Any] = {"format": FORMAT}
    defaults = option_defaults(backend)
    for name in OPTIONS:
        value = cli.get(name)
        if value is None:
            value = file_data.get(name, defaults[name])
        out[name] = value
    for name in INT_OPTIONS:
        out[name] = _int_option(name, out[name])
    try:
        check_scenario(out["scenario"], backend)
    except ValueError as err:
        raise ConfigError(f"--scenario: {err}") from None
    algos = tuple(backend.ALGOS)
    if out["algo"] not in algos:
        raise ConfigError(f"unknown --algo {out['algo']!r}; allowed: {', '.join(algos)}")
    overrides = {str(k): v for k, v in dict(file_data.get("set", {})).items()}
    overrides.update(cli.get("set") or {})
    sweep = {str(k): v for k, v in dict(file_data.get("sweep", {})).items()}
    sweep.update(cli.get("sweep") or {})
    settings = sweep_settings(sweep, backend)
    for key in settings[0]:
        if key in overrides or key.split(".", 1)[-1] in overrides:
            raise ConfigError(f"{key!r} is both set (--set) and swept (--sweep); pick one")
    owned = owned_fields(out, backend)
    learner, train, env = apply_overrides(out["algo"], overrides, backend, owned)
    resolved_settings = _typed_settings(out["algo"], overrides, settings, backend, owned)
    validate = getattr(backend, "validate", None)
    if validate is not None:
        try:
            validate(learner, train, out)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    out["seed_values"] = [out["seed"] + i for i in range(out["seeds"])]
    out["set"] = {k: v for k, v in overrides.items()}
    out["sweep"] = {
        k: list(v) if not isinstance(v, str) else v.split(",") for k, v in sweep.items()
    }
    out["settings"] = resolved_settings
    out["env"] = env
    out["learner"] = dataclasses.asdict(learner)
    out["train"] = {k: v for k, v in dataclasses.asdict(train).items() if k != "learner"}
    return out


def _typed_settings(algo, overrides, settings, backend, owned) -> list[dict[str, Any]]:
    """Each setting's values as the config types them (``[{}]`` -> ``[{}]``)."""
    out = []
    for setting in settings:
        l_k, t_k, _ = apply_overrides(algo, {**overrides, **setting}, backend, owned)
        out.append({key: _setting_value(key, l_k, t_k) for key in setting} if setting else {})
    return out


def with_settings(
    resolved: Mapping[str, Any], settings: Sequence[Mapping[str, Any]], backend: Any
) -> dict[str, Any]:
    """``resolved`` (a configuration without a sweep) with K explicit settings instead.

    Each setting maps sweepable names (``backend.SWEEPABLE``: ``lr`` or ``learner.lr``) to
    values; they are validated and typed as ``--sweep`` values are. Used by
    :mod:`experiments.sweep`, whose settings are an optimiser's proposals rather than a grid.
    """
    if any(resolved["settings"]):
        raise ConfigError("with_settings needs a configuration without --sweep")
    if not settings:
        raise ConfigError("with_settings needs at least one setting")
    full_settings = []
    for setting in settings:
        full = {}
        for key, value in setting.items():
            name = sweepable_key(key, backend.SWEEPABLE, repr(key))
            if name in resolved["set"] or name.split(".", 1)[-1] in resolved["set"]:
                raise ConfigError(f"{key!r} is both set (--set) and searched; pick one")
            full[name] = str(value)
        full_settings.append(full)
    owned = owned_fields(resolved, backend)
    out = dict(resolved)
    out["settings"] = _typed_settings(
        resolved["algo"], resolved["set"], full_settings, backend, owned
    )
    return out


def owned_fields(options: Mapping[str, Any], backend: Any) -> dict[str, Any]:
    """TrainConfig fields set from CLI options (``total_decisions`` = ``--steps``, ...)."""
    return {f: options[o] for f, o in getattr(backend, "CLI_OWNED", {}).items()}


def _setting_value(key: str, learner: Any, train: Any) -> Any:
    section, field = key.split(".", 1)
    if section == "train":
        return getattr(train, field)
    return _learner_current(learner, field)


def configs_of(resolved: Mapping[str, Any], backend: Any) -> list[tuple[Any, Any]]:
    """(LearnerConfig, TrainConfig) of every setting k of a resolved configuration."""
    out = []
    for setting in resolved["settings"] or [{}]:
        learner, train, _ = apply_overrides(
            resolved["algo"],
            {**resolved["set"], **{k: str(v) for k, v in setting.items()}},
            backend,
            owned_fields(resolved, backend),
        )
        out.append((learner, train))
    return out


def setting_label(setting: Mapping[str, Any]) -> str:
    """``lr=0.001,gamma=0.99`` (empty dict: ``default``)."""
    if not setting:
        return "default"
    return ",".join(f"{k.split('.', 1)[-1]}={v}" for k, v in setting.items())


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if value is None:
        return '"none"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


def _flat(prefix: str, table: Mapping[str, Any]) -> list[tuple[str, Any]]:
    out = []
    for key, value in table.items():
        if isinstance(value, Mapping):
            out += _flat(f"{prefix}{key}.", value)
        else:
            out.append((f"{prefix}{key}", value))
    return out


def as_toml(resolved: Mapping[str, Any], backend: Any, header: str = "") -> str:
    """A ``--config`` file that spells out every value of a resolved configuration: the
    options, and in ``[set]`` every learner and trainer field (the fields the CLI's own
    options set excepted) and the env overrides. Reading it back resolves to the same
    configuration."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [f"{name} = {_toml_value(resolved[name])}" for name in OPTIONS]
    owned = set(getattr(backend, "CLI_OWNED", {}))
    swept = set(resolved["settings"][0]) if resolved["settings"] else set()
    learner = _flat("learner.", resolved["learner"])
    train = [(k, v) for k, v in _flat("train.", resolved["train"]) if k[6:] not in owned]
    env = _flat("env.", resolved["env"])
    lines += ["", "[set]"]
    pairs = [(k, v) for k, v in learner + train + env if k not in swept]
    lines += [f'"{key}" = {_toml_value(value)}' for key, value in pairs]
    if swept:
        lines += ["", "[sweep]"]
        for key in resolved["settings"][0]:
            values = list(dict.fromkeys(setting[key] for setting in resolved["settings"]))
            lines.append(f'"{key}" = {_toml_value(values)}')
    return "\n".join(lines) + "\n"
