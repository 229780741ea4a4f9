"""Learner configuration: frozen dataclasses validated once, presets, and ``key=value`` overrides.

Defaults (docs/algorithm.md §9) are those of the asynchronous multi-robot task; ``task="smac"`` in
:func:`preset` gives the synchronous SMAC-like variant (GRU agents, Adam 1e-3, γ 0.99, clip 10,
hard target every 200 updates, TD(λ = 0.6) targets). Every switch of docs/algorithm.md §8 is a
field of :class:`LearnerConfig`.

A bad value raises ``ValueError`` naming the field, the value and the allowed range or choices.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

MIXERS = ("qatten", "qmix", "vdn", "none")
AGENTS = ("qmap", "mlp", "gru")
MULTISTEP = ("none", "nstep", "macro", "td_lambda")
DISTRIBUTIONAL = ("off", "qr")
DISCOUNT_MODES = ("duration", "per_decision")
LOSSES = ("mse", "huber")
OPTIMISERS = ("adam", "sgd")
IS_NORMS = ("batch", "buffer")
BUSY_OBS = ("held", "current")
IQL_REWARDS = ("team", "agent")
IQL_TRANSITIONS = ("joint", "own")
HEAD_INITS = ("sum", "plain")
FORWARD_CONVS = ("xla", "matmul")
# Fields that were validated but never read, removed; a config naming one gets this reason.
REMOVED_FIELDS = {
    "network.dueling_mean_over": "the dueling head's mean is always over every action",
    "mixer.nonlinear": "Qatten is only implemented linear in the Q_i (as IGM needs)",
    "mixer.mask_dead": "no learner passes the agents' liveness to the mixer",
    "mixer.qmix_embed_dim": "QMIX's hidden width is mixer.embed_dim",
    "target_update": "tau decides it: 1.0 copies the online network every target_period "
    "updates, below 1 moves the target by tau at those updates",
}
# Values renamed when their alias was removed (stored configurations are read with these).
RENAMED_VALUES = {"forward_conv": {"auto": "xla"}}

# The reference discounts once per robot macro-action by 0.85 (its DQN target on each robot's own
# transition). A robot's macro-action on 4L-SmallEmpty lasts 4.9 primitive steps on average
# (``python -m scripts.macro_durations``), so the per-primitive-step γ of the team learner is
# 0.85 ** (1 / 4.9) = 0.967: the same discount per macro-action, not per joint record.
REFERENCE_GAMMA_PER_MACRO_ACTION = 0.85
MEAN_ROBOT_MACRO_ACTION_STEPS = 4.9


def robot_gamma(discount_mode: str) -> float:
    """The γ that discounts one robot macro-action by the reference's 0.85 in ``discount_mode``.

    ``"per_decision"`` (one discount per transition of a robot's own macro-action, as ``iql_sim``
    learns): 0.85. ``"duration"`` (γ per primitive step, raised to each record's length): 0.967.
    """
    if discount_mode == "per_decision":
        return REFERENCE_GAMMA_PER_MACRO_ACTION
    if discount_mode == "duration":
        per_step = REFERENCE_GAMMA_PER_MACRO_ACTION ** (1.0 / MEAN_ROBOT_MACRO_ACTION_STEPS)
        return round(per_step, 3)
    raise ValueError(f"discount_mode={discount_mode!r} is not one of {list(DISCOUNT_MODES)}")


def _choice(cls: str, field: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{cls}.{field}={value!r} is not one of {list(choices)}")


def _range(
    cls: str,
    field: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    integer: bool = False,
) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if integer:
        ok = isinstance(value, int) and not isinstance(value, bool)
    if ok and isinstance(value, float) and not math.isfinite(value):
        ok = False
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value < hi if hi_open else value <= hi
    if not ok:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else repr(lo)
        hi_s = "inf" if hi is None else repr(hi)
        kind = "an integer" if integer else "a number"
        raise ValueError(f"{cls}.{field}={value!r} must be {kind} in {left}{lo_s}, {hi_s}{right}")


def _bool(cls: str, field: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{cls}.{field}={value!r} must be a bool (True or False)")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Agent network sizes (docs/algorithm.md §2). Consumed by the trainer when it builds them.

    ``agent="qmap"`` is the per-robot-type fully convolutional Q-map net of the robot task,
    ``"mlp"``/``"gru"`` the vector-observation agents of the SMAC-like task.
    """

    agent: str = "qmap"
    hidden_dim: int = 64
    trunk_channels: tuple[int, ...] = (32, 64, 64)
    state_embed_dim: int = 256
    obs_last_action: bool = True
    obs_agent_id: bool = True
    noisy_sigma0: float = 0.5
    pixel_hidden: int = 0

    def __post_init__(self) -> None:
        n = "NetworkConfig"
        _choice(n, "agent", self.agent, AGENTS)
        _range(n, "hidden_dim", self.hidden_dim, 1, integer=True)
        if not self.trunk_channels or any(
            not isinstance(c, int) or isinstance(c, bool) or c < 1 for c in self.trunk_channels
        ):
            raise ValueError(
                f"{n}.trunk_channels={self.trunk_channels!r} must be a non-empty tuple of "
                "integers >= 1"
            )
        _range(n, "state_embed_dim", self.state_embed_dim, 1, integer=True)
        _bool(n, "obs_last_action", self.obs_last_action)
        _bool(n, "obs_agent_id", self.obs_agent_id)
        _range(n, "noisy_sigma0", self.noisy_sigma0, 0.0)
        _range(n, "pixel_hidden", self.pixel_hidden, 0, integer=True)


@dataclasses.dataclass(frozen=True)
class MixerConfig:
    """Mixer choice and Qatten/QMIX dimensions (docs/algorithm.md §3; defaults §9.1)."""

    kind: str = "qatten"
    n_heads: int = 4
    embed_dim: int = 32
    hypernet_embed: int = 64
    weighted_head: bool = True
    state_bias: bool = True
    attend_reg_coef: float = 0.01
    # Qatten's head weights w_h = |MLP(e)|: "sum" starts the last bias at N/H so that
    # k_i = Σ_h w_h λ_hi ≈ 1 and Q_tot ≈ c(s) + Σ_i Q_i at init; "plain" (zero bias) leaves
    # w_h at the scale of the state embedding (≈ 0.02 on the grid world's state maps)
    head_init: str = "sum"

    def __post_init__(self) -> None:
        n = "MixerConfig"
        _choice(n, "kind", self.kind, MIXERS)
        _range(n, "n_heads", self.n_heads, 1, integer=True)
        _range(n, "embed_dim", self.embed_dim, 1, integer=True)
        _range(n, "hypernet_embed", self.hypernet_embed, 1, integer=True)
        for f in ("weighted_head", "state_bias"):
            _bool(n, f, getattr(self, f))
        _range(n, "attend_reg_coef", self.attend_reg_coef, 0.0)
        _choice(n, "head_init", self.head_init, HEAD_INITS)


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """Replay settings (docs/algorithm.md §4.5, §9.1): ``per`` switches prioritised replay."""

    per: bool = True
    capacity: int = 10_000
    batch_size: int = 32
    alpha: float = 0.5
    beta0: float = 0.4
    beta_final: float = 1.0
    eps: float = 1e-6
    is_norm: str = "batch"

    def __post_init__(self) -> None:
        n = "ReplayConfig"
        _bool(n, "per", self.per)
        _range(n, "capacity", self.capacity, 1, integer=True)
        _range(n, "batch_size", self.batch_size, 1, integer=True)
        _range(n, "alpha", self.alpha, 0.0, 1.0)
        _range(n, "beta0", self.beta0, 0.0, 1.0)
        _range(n, "beta_final", self.beta_final, 0.0, 1.0)
        _range(n, "eps", self.eps, 0.0, lo_open=True)
        _choice(n, "is_norm", self.is_norm, IS_NORMS)
        if self.batch_size > self.capacity:
            raise ValueError(
                f"ReplayConfig.batch_size={self.batch_size} must be <= capacity={self.capacity}"
            )


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """Everything the learner's loss and update need (docs/algorithm.md §4–§9).

    Defaults: the robot task with Qrainbow proper (Qatten + double + dueling + PER, async).
    ``lr``, ``gamma``, ``mixer.attend_reg_coef``, ``target_period``, ``tau`` and ``grad_clip``
    are only *defaults* of :class:`qrainbow_jax.learner.HyperParams`, which the update takes
    as traced scalars so that a trainer can vmap over settings.
    """

    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    mixer: MixerConfig = dataclasses.field(default_factory=MixerConfig)
    replay: ReplayConfig = dataclasses.field(default_factory=ReplayConfig)
    # Rainbow switches (docs/algorithm.md §8)
    double_q: bool = True
    dueling: bool = True
    # "nstep": n-step windows of replayed records (robot task); "macro": windows that end once
    # every agent has finished the macro-action it ran in the window's first record, at most
    # ``n_steps`` records (robot task, docs/architecture.md §3); "td_lambda": λ-returns over
    # whole episodes (the episode learner of the SMAX task), with λ = ``td_lambda``
    multistep: str = "none"
    n_steps: int = 3
    td_lambda: float = 0.6
    distributional: str = "off"
    n_quantiles: int = 51
    noisy: bool = False
    async_macro: bool = True
    discount_mode: str = "duration"
    # agents whose macro-action runs on through a record: "held" evaluates them on their
    # observation and action index at their last decision (fixed through the macro-action);
    # "current" on their observation now with the env's ``obs.kept_action`` (the same target
    # re-expressed in the current frame), so their targets see the progress made
    busy_obs: str = "held"
    bootstrap_on_truncation: bool = False
    iql_reward: str = "team"
    # IQL only: "joint" regresses every agent on every joint record (busy agents on their held
    # observation and action); "own" only the agents whose macro-action ends in the record,
    # each on its own accumulated reward: one transition per robot macro-action, as the
    # Spatial Intention Maps baseline learns (needs iql_reward="agent", 1-step, busy_obs held,
    # discount_mode="per_decision": γ once per robot macro-action, not per record's duration)
    iql_transitions: str = "joint"
    # loss and optimiser
    loss: str = "mse"
    huber_delta: float = 1.0
    # Adam with Rainbow's eps and PyMARL2's clip (the reference's SGD is the iql_sim preset's)
    grad_clip: float = 10.0
    optimiser: str = "adam"
    lr: float = 5e-4
    momentum: float = 0.0
    weight_decay: float = 0.0
    adam_eps: float = 1.5e-4
    # 0.85 per robot macro-action, per primitive step (robot_gamma("duration"))
    gamma: float = 0.967
    # in updates: 250 = the reference's 1000 robot decisions at one update per 4 decisions
    target_period: int = 250
    tau: float = 1.0
    # convolutions of the passes that take no gradient (next-state argmax, target network,
    # acting and evaluation in the trainer):
    # "xla" (lax.conv, one convolution per run under a vmap over runs; faster), "matmul"
    # (MatmulConv's patches + matrix product, as the differentiated pass)
    forward_conv: str = "xla"

    def __post_init__(self) -> None:
        n = "LearnerConfig"
        for f, t in (("network", NetworkConfig), ("mixer", MixerConfig), ("replay", ReplayConfig)):
            if not isinstance(getattr(self, f), t):
                raise ValueError(f"{n}.{f}={getattr(self, f)!r} must be a {t.__name__}")
        for f in ("double_q", "dueling", "noisy", "async_macro", "bootstrap_on_truncation"):
            _bool(n, f, getattr(self, f))
        _choice(n, "multistep", self.multistep, MULTISTEP)
        _range(n, "n_steps", self.n_steps, 1, integer=True)
        _range(n, "td_lambda", self.td_lambda, 0.0, 1.0)
        _choice(n, "distributional", self.distributional, DISTRIBUTIONAL)
        _range(n, "n_quantiles", self.n_quantiles, 1, integer=True)
        _choice(n, "discount_mode", self.discount_mode, DISCOUNT_MODES)
        _choice(n, "busy_obs", self.busy_obs, BUSY_OBS)
        _choice(n, "forward_conv", self.forward_conv, FORWARD_CONVS)
        _choice(n, "iql_reward", self.iql_reward, IQL_REWARDS)
        _choice(n, "iql_transitions", self.iql_transitions, IQL_TRANSITIONS)
        if self.iql_transitions == "own":
            needs = {
                "mixer.kind": (self.mixer.kind, "none"),
                "iql_reward": (self.iql_reward, "agent"),
                "multistep": (self.multistep, "none"),
                "busy_obs": (self.busy_obs, "held"),
                "async_macro": (self.async_macro, True),
                # its bootstrap is one robot macro-action away, which a record's duration is not
                "discount_mode": (self.discount_mode, "per_decision"),
            }
            for field, (value, want) in needs.items():
                if value != want:
                    raise ValueError(
                        f"{n}.iql_transitions='own' needs {field}={want!r}, got {value!r}"
                    )
        _choice(n, "loss", self.loss, LOSSES)
        _range(n, "huber_delta", self.huber_delta, 0.0, lo_open=True)
        _range(n, "grad_clip", self.grad_clip, 0.0, lo_open=True)
        _choice(n, "optimiser", self.optimiser, OPTIMISERS)
        _range(n, "lr", self.lr, 0.0, lo_open=True)
        _range(n, "momentum", self.momentum, 0.0, 1.0, hi_open=True)
        _range(n, "weight_decay", self.weight_decay, 0.0)
        _range(n, "adam_eps", self.adam_eps, 0.0, lo_open=True)
        _range(n, "gamma", self.gamma, 0.0, 1.0)
        _range(n, "target_period", self.target_period, 1, integer=True)
        _range(n, "tau", self.tau, 0.0, 1.0, lo_open=True)

    # derived values
    @property
    def windowed(self) -> bool:
        """The learner reads windows of replayed records ([B, n] batches)."""
        return self.multistep in ("nstep", "macro")

    @property
    def effective_n_steps(self) -> int:
        """Records per replayed window: ``n_steps`` when windowed, else 1."""
        return self.n_steps if self.windowed else 1

    @property
    def n_heads_out(self) -> int:
        """Trailing value dimension of the agent heads: 1 (expected value) or N quantiles."""
        return self.n_quantiles if self.distributional == "qr" else 1


# --------------------------------------------------------------------------------------------
# presets

_SUB = {"network": NetworkConfig, "mixer": MixerConfig, "replay": ReplayConfig}


def _robot_base() -> dict[str, Any]:
    return {}


def _smac_base() -> dict[str, Any]:
    return {
        "network": NetworkConfig(agent="gru", hidden_dim=64),
        "replay": ReplayConfig(capacity=5000, batch_size=128, alpha=0.5),
        "mixer.head_init": "plain",
        "async_macro": False,
        "discount_mode": "duration",
        "bootstrap_on_truncation": True,
        "optimiser": "adam",
        "lr": 1e-3,
        "adam_eps": 1e-8,
        "momentum": 0.0,
        "weight_decay": 0.0,
        "grad_clip": 10.0,
        "gamma": 0.99,
        "target_period": 200,
        # PyMARL2's λ-returns (λ = td_lambda = 0.6); on 3m they raised Qrainbow's test win
        # rate at 40k steps from 0.17 to 0.31 (4 seeds) and left QMIX's at 0.33-0.36
        "multistep": "td_lambda",
    }


_PRESETS: dict[str, dict[str, Any]] = {
    # Qrainbow proper: Qatten + double + dueling + PER (+ Mac-JERTs in the async task)
    "qrainbow": {},
    # the mixers without the Rainbow parts (double Q stays: it is the PyMARL target)
    "qatten": {"mixer.kind": "qatten", "dueling": False, "replay.per": False},
    "qmix": {"mixer.kind": "qmix", "dueling": False, "replay.per": False},
    "vdn": {"mixer.kind": "vdn", "dueling": False, "replay.per": False},
    "iql": {"mixer.kind": "none", "dueling": False, "replay.per": False},
    # the paper's robot baseline: independent double DQN with the Spatial Intention Maps settings
    # (SGD, Huber loss, 0.85 per decision, the target copied every 1000 decisions = 250 updates)
    "iql_sim": {
        "mixer.kind": "none",
        "dueling": False,
        "replay.per": False,
        "optimiser": "sgd",
        "lr": 0.01,
        "momentum": 0.9,
        "weight_decay": 1e-4,
        "loss": "huber",
        "grad_clip": 100.0,
        "discount_mode": "per_decision",
        "gamma": REFERENCE_GAMMA_PER_MACRO_ACTION,
        "target_period": 250,
        "iql_reward": "agent",
        "iql_transitions": "own",
    },
}
PRESETS = tuple(_PRESETS)
TASKS = ("robot", "smac")


def with_values(cfg: LearnerConfig, overrides: Mapping[str, Any]) -> LearnerConfig:
    """``cfg`` with already-typed values replaced (no parsing; see :func:`with_overrides`).

    Keys are top-level field names of :class:`LearnerConfig`, nested ones as
    ``"section.field"`` (``"mixer.kind"``) or unambiguous nested names (``"alpha"``).

    Raises:
        ValueError: a key names no field or an ambiguous nested one (the config classes'
            own checks in ``__post_init__`` may raise as well).
    """
    top: dict[str, Any] = {}
    sub: dict[str, dict[str, Any]] = {k: {} for k in _SUB}
    top_fields = {f.name for f in dataclasses.fields(LearnerConfig)}
    for key, value in overrides.items():
        refuse_removed(key)
        if "." in key:
            section, field = key.split(".", 1)
            if section not in _SUB:
                raise ValueError(
                    f"unknown config section {section!r} in {key!r}; sections: {list(_SUB)}"
                )
            names = {f.name for f in dataclasses.fields(_SUB[section])}
            if field not in names:
                raise ValueError(f"unknown field {key!r}; {section} fields: {sorted(names)}")
            sub[section][field] = value
        elif key in top_fields:
            top[key] = value
        else:
            owners = [s for s, c in _SUB.items() if key in {f.name for f in dataclasses.fields(c)}]
            if len(owners) != 1:
                raise ValueError(
                    f"unknown config field {key!r}; LearnerConfig fields: {sorted(top_fields)} "
                    f"(nested fields as section.field, sections {list(_SUB)})"
                )
            sub[owners[0]][key] = value
    for section, values in sub.items():
        if values:
            base = top.get(section, getattr(cfg, section))
            top[section] = dataclasses.replace(base, **values)
    return dataclasses.replace(cfg, **top)


def refuse_removed(key: str) -> None:
    """A clear error for a field that no longer exists (``REMOVED_FIELDS``)."""
    for full, why in REMOVED_FIELDS.items():
        if key in (full, full.split(".")[-1]):
            raise ValueError(f"config field {full!r} was removed: {why}")


def upgrade_stored(learner: Mapping[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """A stored ``LearnerConfig`` dict (a run's config.json) in the present field set.

    Returns the dict without ``REMOVED_FIELDS`` and with ``RENAMED_VALUES`` applied, and the
    dotted keys so changed: neither changed what ran (removed fields were never read, renamed
    values were aliases), so comparisons list them rather than count them.
    """
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in learner.items()}
    notes = []
    for full in REMOVED_FIELDS:
        *section, field = full.split(".")
        table = out[section[0]] if section and section[0] in out else out
        if field in table:
            del table[field]
            notes.append(f"{full} (removed)")
    for field, names in RENAMED_VALUES.items():
        if out.get(field) in names:
            notes.append(f"{field} {out[field]!r} = {names[out[field]]!r}")
            out[field] = names[out[field]]
    return out, notes


def preset(name: str, task: str = "robot", **overrides: Any) -> LearnerConfig:
    """A named preset for ``task`` ("robot" or "smac") with optional overrides.

    Overrides are field names of :class:`LearnerConfig`, nested ones as ``"section__field"``
    keyword (``mixer__kind="vdn"``) or unambiguous nested names (``per=False``, ``alpha=0.6``).
    """
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {list(PRESETS)}")
    _choice("preset", "task", task, TASKS)
    base = LearnerConfig()
    if task == "smac":
        base = with_values(base, _smac_base())
    cfg = with_values(base, _PRESETS[name])
    return with_values(cfg, {k.replace("__", "."): v for k, v in overrides.items()})


def parse_value(text: str, current: Any) -> Any:
    """Parse ``text`` to the type of ``current`` (bool, int, finite float, tuple of ints, str).

    Raises ValueError saying what was expected; callers add the key's name.
    """
    t = str(text).strip()
    if isinstance(current, bool):
        low = t.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"cannot parse {text!r} as a bool (true/false)")
    if isinstance(current, int):
        f = float(t)
        if not f.is_integer():
            raise ValueError(f"cannot parse {text!r} as an integer")
        return int(f)
    if isinstance(current, float):
        value = float(t)
        if not math.isfinite(value):
            raise ValueError(f"cannot parse {text!r} as a finite number")
        return value
    if isinstance(current, tuple):
        return tuple(int(x) for x in t.strip("()[] ").split(",") if x.strip())
    return t


def _current(cfg: LearnerConfig, key: str) -> Any:
    if "." in key:
        section, field = key.split(".", 1)
        return getattr(getattr(cfg, section, None), field, None)
    if hasattr(cfg, key) and not isinstance(getattr(type(cfg), key, None), property):
        return getattr(cfg, key)
    for s in _SUB:
        if hasattr(getattr(cfg, s), key):
            return getattr(getattr(cfg, s), key)
    return None


def with_overrides(cfg: LearnerConfig, *assignments: str) -> LearnerConfig:
    """Apply CLI-style ``"key=value"`` strings (``"mixer.kind=vdn"``, ``"lr=1e-3"``, ``"per=off"``).

    Values are parsed to the type of the current field.
    """
    parsed: dict[str, Any] = {}
    for a in assignments:
        if "=" not in a:
            raise ValueError(f"override {a!r} must look like key=value")
        key, text = a.split("=", 1)
        key = key.strip()
        parsed[key] = parse_value(text, _current(cfg, key))
    return with_values(cfg, parsed)


def to_dict(cfg: LearnerConfig) -> dict[str, Any]:
    """Plain nested dict (for logging)."""
    return dataclasses.asdict(cfg)
