"""The compiled training loop of the robot task: acting in vmapped environments, replay, updates.

PureJaxRL's ``make_train`` shape: one ``jax.jit`` over a ``lax.scan`` of iterations, runs
(seeds × settings) on a ``jax.vmap`` axis, module-level pure functions and a named
``RunnerState``. The trainer never imports an environment package; it talks to any
environment that meets the contract of docs/architecture.md (see :mod:`qrainbow_jax.rollout`).

Entry points: ``TrainConfig`` (validated; the learner's config nested as ``learner``),
``TrainHyperParams`` (the traced, vmappable settings), ``build_networks``, ``make_trainer`` ->
``Trainer`` (single-run ``init`` / ``run_chunk`` / ``evaluate`` / ``halt`` and their jitted
versions over a leading run axis), ``make_runs`` (keys and settings of K settings × S seeds,
the same key per seed under every setting). Each class and function states its shapes.

One iteration (all inside the compiled program):

1. ε = linear(decisions; eps_start → eps_end over ``hparams.eps_decay`` decisions);
   β = beta0 → beta_final linearly over ``total_decisions``.
2. Decentralised ε-greedy (or noisy-greedy) selection for the deciding agents from their local
   observations; the others keep their macro-action (:func:`acting.select_actions`).
3. One vmapped ``env.step`` (a macro-step: it runs until some agent's macro-action ends).
4. Mac-JERT records (:func:`rollout.make_records`): terminal = terminated or (truncated and
   not bootstrap_on_truncation), done_next = next decide (all True at an episode end),
   rc = ``team_reward_discounted`` ("duration" mode; the env's ``gamma_primitive`` is the
   run's γ so rc and the γ^dur bootstrap agree) or ``team_reward`` ("per_decision"); busy
   agents appear with their held observation and action (``busy_obs="held"``) or with their
   maps now and the env's ``kept_action`` ("current"). Maps are quantised and added to replay.
5. Once ``decisions >= learning_starts`` the update credit grows by (decisions this
   iteration) / ``train_freq`` (or ``updates_per_iteration`` per iteration, the same count in
   every run of a vmap); floor(credit) updates run (at most ``max_updates_per_iteration``) in a
   ``lax.while_loop``: sample with β, decode, learner ``update`` (the target update every
   ``target_period`` updates; n-step and macro windows read each env's next records), then
   PER priorities ``(|δ| + eps)^per_alpha`` (α applied here so that it can be traced).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from qrainbow_jax import acting, evaluation, replay, rollout
from qrainbow_jax.config import LearnerConfig
from qrainbow_jax.learner import HyperParams, LearnerState, build_mixer, init_learner, update
from qrainbow_jax.pytree import tree_where
from qrainbow_jax.types import MacTransition

# ------------------------------------------------------------------------------------ config


def _positive_int(name: str, value: Any, low: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"TrainConfig.{name}={value!r} must be an integer >= {low}")


def _number(name: str, value: Any, lo: float, hi: float, lo_open: bool = False) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        left = "(" if lo_open else "["
        raise ValueError(f"TrainConfig.{name}={value!r} must be a number in {left}{lo}, {hi}]")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training settings (validated on construction; a bad value names the field).

    Attributes:
      learner: LearnerConfig (networks, mixer, replay, loss, optimiser, Rainbow switches).
      n_envs: environments stepped side by side per run.
      total_decisions: training budget in robot decisions (reference 4 robots: 160k).
      train_freq: robot decisions per update (reference: n_robots = 4).
      updates_per_iteration: None (default): one update per ``train_freq`` decisions of the
        run, so the count of an iteration follows how many robots decided in it. A number u:
        u updates per iteration on average, spread by the iteration index alone, so that every
        run of a vmap over seeds or settings does the same number in each iteration. Under a
        vmap the update loop runs as many trips as the busiest run needs and computes every
        run's update on each trip, so the decision-based count wastes the trips where runs
        differ (``python -m benchmarks.train_bench --updates-per-iteration``).
      max_updates_per_iteration: cap on the updates of one iteration (static loop bound).
      learning_starts: robot decisions before the first update (None: 2.5% of the budget).
      eps_start, eps_end, eps_decay_frac: ε-greedy schedule, linear over
        eps_decay_frac · total_decisions decisions (the default of ``hparams.eps_decay``;
        0.2 rather than the reference 0.1 because ``make train`` runs a short budget).
      guide_frac: share of the exploratory (ε) actions taken from a guide policy (the grid
        world's scripted heuristic, passed to ``make_trainer`` as ``guide``) instead of uniform
        random actions; 0 (default, the paper's ε-greedy) needs no guide. Off-policy Q-learning
        learns from these transitions like from any others; ε still decays to ``eps_end``.
      beta_decay_frac: β goes from replay.beta0 to replay.beta_final over this fraction.
      eval_episodes, eval_interval: episodes per evaluation (20) and robot decisions between
        evaluations (the CLI's schedule; the trainer only evaluates when asked).
      eval_epsilon: ε of the evaluation policy (None: 0.01, or 0 with noisy nets).
      eval_max_steps: cap on macro-steps of an evaluation episode.
      chunk_iterations: default iterations per ``run_chunk``.
      storage_dtype, storage_scale: observation maps in replay (see ``rollout.Storage``).
    """

    learner: LearnerConfig = dataclasses.field(default_factory=LearnerConfig)
    n_envs: int = 8
    total_decisions: int = 160_000
    train_freq: float = 4.0
    updates_per_iteration: float | None = None
    max_updates_per_iteration: int = 8
    learning_starts: int | None = None
    eps_start: float = 1.0
    eps_end: float = 0.01
    eps_decay_frac: float = 0.2
    guide_frac: float = 0.0
    beta_decay_frac: float = 1.0
    eval_episodes: int = 20
    eval_interval: int = 10_000
    eval_epsilon: float | None = None
    eval_max_steps: int = 5_000
    chunk_iterations: int = 500
    storage_dtype: str = "uint8"
    storage_scale: float = 128.0

    def __post_init__(self) -> None:
        if not isinstance(self.learner, LearnerConfig):
            raise ValueError(f"TrainConfig.learner={self.learner!r} must be a LearnerConfig")
        for name in (
            "n_envs",
            "total_decisions",
            "max_updates_per_iteration",
            "eval_episodes",
            "eval_interval",
            "eval_max_steps",
            "chunk_iterations",
        ):
            _positive_int(name, getattr(self, name))
        if self.learning_starts is not None:
            _positive_int("learning_starts", self.learning_starts, 0)
        _number("train_freq", self.train_freq, 0.0, math.inf, lo_open=True)
        if self.updates_per_iteration is not None:
            _number(
                "updates_per_iteration",
                self.updates_per_iteration,
                0.0,
                float(self.max_updates_per_iteration),
                lo_open=True,
            )
        _number("eps_start", self.eps_start, 0.0, 1.0)
        _number("eps_end", self.eps_end, 0.0, 1.0)
        _number("eps_decay_frac", self.eps_decay_frac, 0.0, 1.0, lo_open=True)
        _number("guide_frac", self.guide_frac, 0.0, 1.0)
        _number("beta_decay_frac", self.beta_decay_frac, 0.0, 1.0, lo_open=True)
        if self.eval_epsilon is not None:
            _number("eval_epsilon", self.eval_epsilon, 0.0, 1.0)
        rollout.Storage(self.storage_dtype, self.storage_scale)  # validates both
        if self.learner.multistep == "td_lambda":
            raise ValueError(
                "TrainConfig: learner.multistep='td_lambda' is for the episode learner (SMAX); "
                "the robot trainer replays macro-transitions: allowed 'none', 'nstep' or 'macro'"
            )
        if self.learner.windowed and self.learner.bootstrap_on_truncation:
            raise ValueError(
                f"TrainConfig: learner.multistep={self.learner.multistep!r} needs "
                "bootstrap_on_truncation=False "
                "(the replay's windows are cut at terminal records, and only then is every "
                "episode end terminal); got bootstrap_on_truncation=True"
            )
        if self.learner.effective_n_steps * self.n_envs > self.learner.replay.capacity:
            raise ValueError(
                f"TrainConfig: learner.n_steps * n_envs = "
                f"{self.learner.effective_n_steps * self.n_envs} must be <= "
                f"learner.replay.capacity={self.learner.replay.capacity}"
            )
        if self.learner.replay.batch_size > self.learner.replay.capacity:
            raise ValueError("TrainConfig: learner.replay.batch_size must be <= capacity")

    @property
    def learning_starts_decisions(self) -> int:
        if self.learning_starts is not None:
            return self.learning_starts
        return int(round(0.025 * self.total_decisions))

    @property
    def eval_eps(self) -> float:
        if self.eval_epsilon is not None:
            return self.eval_epsilon
        return 0.0 if self.learner.noisy else 0.01

    @property
    def storage(self) -> rollout.Storage:
        return rollout.Storage(self.storage_dtype, self.storage_scale)


def make_train_config(algo: str = "qrainbow", **train_overrides: Any) -> TrainConfig:
    """The ``make train`` configuration of ``algo``: ``preset(algo)`` and TrainConfig's defaults."""
    from qrainbow_jax.config import preset

    return TrainConfig(learner=preset(algo), **train_overrides)


@struct.dataclass
class TrainHyperParams:
    """Traced, vmappable settings of one run (see module docstring)."""

    learner: HyperParams
    per_alpha: jax.Array  # f32[]
    beta0: jax.Array  # f32[]
    eps_decay: jax.Array  # f32[] robot decisions over which ε decays

    @classmethod
    def from_config(cls, cfg: TrainConfig, **overrides: float) -> TrainHyperParams:
        own = {
            "per_alpha": cfg.learner.replay.alpha,
            "beta0": cfg.learner.replay.beta0,
            "eps_decay": cfg.eps_decay_frac * cfg.total_decisions,
        }
        learner_names = {f.name for f in dataclasses.fields(HyperParams)}
        unknown = set(overrides) - set(own) - learner_names
        if unknown:
            raise ValueError(
                f"unknown TrainHyperParams fields {sorted(unknown)}; fields: "
                f"{sorted(learner_names | set(own))}"
            )
        own.update({k: v for k, v in overrides.items() if k in own})
        learner = HyperParams.from_config(
            cfg.learner, **{k: v for k, v in overrides.items() if k in learner_names}
        )
        return cls(learner, **{k: jnp.asarray(v, jnp.float32) for k, v in own.items()})


def stack_hparams(*hps: TrainHyperParams) -> TrainHyperParams:
    """Stack settings on a leading axis (vmap over it)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *hps)


def make_runs(
    key: jax.Array, settings: Sequence[TrainHyperParams], n_seeds: int
) -> tuple[jax.Array, TrainHyperParams]:
    """Keys [R] and hparams [R] for ``len(settings) × n_seeds`` runs (setting-major)."""
    seed_keys = jax.random.split(key, n_seeds)
    keys = jnp.concatenate([seed_keys] * len(settings))
    hps = [h for h in settings for _ in range(n_seeds)]
    return keys, stack_hparams(*hps)


# ------------------------------------------------------------------------------------ networks


def build_networks(
    cfg: LearnerConfig,
    robot_types: Sequence[str],
    n_action_channels: Sequence[int],
    state_kind: str = "map",
):
    """(TeamNetworks with one QMapNet per distinct robot type, mixer or None)."""
    from qrainbow_jax.networks import QMapNet
    from qrainbow_jax.team import TeamNetworks

    kinds = list(dict.fromkeys(robot_types))
    channels = {t: c for t, c in zip(robot_types, n_action_channels, strict=True)}
    net = cfg.network
    modules = tuple(
        QMapNet(
            n_action_channels=channels[t],
            width=net.trunk_channels[0],
            dueling=cfg.dueling,
            noisy=cfg.noisy,
            sigma0=net.noisy_sigma0,
            n_quantiles=cfg.n_quantiles if cfg.distributional == "qr" else None,
            pixel_hidden=net.pixel_hidden,
        )
        for t in kinds
    )
    team = TeamNetworks(tuple(kinds.index(t) for t in robot_types), modules)
    mixer = build_mixer(cfg, len(robot_types), state_kind, net.state_embed_dim)
    return team, mixer


# ------------------------------------------------------------------------------------ state


@struct.dataclass
class RunnerState:
    """Everything one run carries between iterations (E = n_envs, N agents).

    ``env_state`` [E], ``obs`` [E] (latest observation), ``held`` f32[E, N, ...] (each agent's
    macro-observation at its last decision), ``actions`` i32[E, N], ``ep_return`` f32[E],
    ``learner`` (LearnerState), ``buffer`` (replay state), ``key``, ``hparams``
    (TrainHyperParams), ``iteration`` i32[], ``decisions`` i32[] (robot decisions),
    ``update_credit`` f32[], ``episodes`` i32[], ``nonfinite`` bool[] (sticky), ``halted``
    bool[] (set by ``Trainer.halt``: the run neither acts nor learns again).
    """

    env_state: Any
    obs: Any
    held: jax.Array
    actions: jax.Array
    ep_return: jax.Array
    learner: LearnerState
    buffer: Any
    key: jax.Array
    hparams: TrainHyperParams
    iteration: jax.Array
    decisions: jax.Array
    update_credit: jax.Array
    episodes: jax.Array
    nonfinite: jax.Array
    halted: jax.Array  # bool[]: stopped before its budget (``halt``); stands still from then


@struct.dataclass
class ChunkMetrics:
    """Per-iteration metrics; every field [T] (``as_dict()`` names ``ret`` "return").

    ``decisions``, ``updates`` (cumulative), ``n_updates`` (this iteration), ``epsilon``,
    ``beta``, ``loss``, ``td_abs``, ``q_taken``, ``grad_norm`` (means over the iteration's
    updates, 0 if none), ``nonfinite`` (a non-finite loss in this iteration), ``episodes``
    (episodes that ended in the iteration) and SUMS over those episodes of ``time_cost`` (s),
    ``cubes``, ``collisions``, ``ret`` (undiscounted team return) and ``won``: divide by
    ``episodes`` for means.
    """

    decisions: jax.Array  # i32 cumulative robot decisions
    updates: jax.Array  # i32 cumulative learner updates
    n_updates: jax.Array  # i32 updates in this iteration
    epsilon: jax.Array
    beta: jax.Array
    loss: jax.Array
    td_abs: jax.Array
    q_taken: jax.Array
    grad_norm: jax.Array
    nonfinite: jax.Array  # bool: a non-finite loss in this iteration
    episodes: jax.Array  # i32 episodes that ended in this iteration
    time_cost: jax.Array  # f32 sum of their time cost (s)
    cubes: jax.Array
    collisions: jax.Array
    ret: jax.Array  # undiscounted team return
    won: jax.Array

    def as_dict(self) -> dict[str, jax.Array]:
        """Field dict with ``ret`` named ``return`` (for logs)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["return"] = d.pop("ret")
        return d


@dataclasses.dataclass(frozen=True)
class _Static:
    """What the pure functions close over (never traced)."""

    cfg: TrainConfig
    env: Any
    team: Any
    mixer: Any
    buffer: Any
    guide: Callable[[jax.Array, Any, Any], jax.Array] | None = None
    forward_team: Any = None  # ``team`` for the learner's passes without gradient (or None)

    @property
    def per(self) -> bool:
        return self.cfg.learner.replay.per

    @property
    def noisy(self) -> bool:
        return self.cfg.learner.noisy

    @property
    def acting_team(self) -> Any:
        """The networks for acting and evaluation (no gradient): ``forward_team`` if set."""
        return self.forward_team if self.forward_team is not None else self.team


def _make_buffer(cfg: TrainConfig):
    rp = cfg.learner.replay
    if rp.per:  # alpha/eps applied by the trainer (traced alpha): leaves = given priorities
        return replay.make_prioritised_buffer(
            rp.capacity, rp.batch_size, alpha=1.0, eps=0.0, is_norm=rp.is_norm
        )
    return replay.make_uniform_buffer(rp.capacity, rp.batch_size)


def _env_params_for(env_params: Any, hp: TrainHyperParams) -> Any:
    """Use the run's γ for the env's discounted team reward (rc), when the env has one."""
    if hasattr(env_params, "gamma_primitive"):
        return env_params.replace(gamma_primitive=hp.learner.gamma.astype(jnp.float32))
    return env_params


def _example_record(st: _Static, obs: Any) -> MacTransition:
    """A zero record with the shapes and storage dtypes of one replay item."""
    o = jax.tree.map(lambda x: x[0], obs)
    n = o.decide.shape[0]
    agent = st.cfg.learner.mixer.kind == "none" and st.cfg.learner.iql_reward == "agent"
    current = st.cfg.learner.busy_obs == "current"
    if current and not hasattr(o, "kept_action"):
        raise ValueError(
            "LearnerConfig.busy_obs='current' needs an environment whose observation has "
            f"kept_action; {type(o).__name__} has none (use busy_obs='held')"
        )
    rec = MacTransition(
        obs=o.local,
        state=o.state,
        act=jnp.zeros((n,), jnp.int32),
        decide=o.decide,
        rc=jnp.float32(0.0),
        dur=jnp.int32(1),
        terminal=jnp.bool_(False),
        done_next=o.decide,
        avail_next=o.action_mask,
        next_obs=o.local,
        next_state=o.state,
        next_act=jnp.zeros((n,), jnp.int32) if current else None,
        rc_agents=jnp.zeros((n,), jnp.float32) if agent else None,
    )
    return rollout.encode_record(rec, st.cfg.storage)


def init_runner(
    st: _Static, env_params: Any, key: jax.Array, hparams: TrainHyperParams
) -> RunnerState:
    """Reset the envs, build the learner and an empty buffer for one run."""
    k_env, k_learner, k_run = jax.random.split(key, 3)
    e = st.cfg.n_envs
    params = _env_params_for(env_params, hparams)
    obs, env_state = jax.vmap(st.env.reset, in_axes=(0, None))(jax.random.split(k_env, e), params)
    example = _example_record(st, obs)
    batch1 = jax.tree.map(lambda x: x[None], rollout.decode_record(example, st.cfg.storage))
    if st.cfg.learner.windowed:  # the learner's example batch is [B, n]
        n = st.cfg.learner.effective_n_steps
        batch1 = jax.tree.map(lambda x: jnp.repeat(x[:, None], n, axis=1), batch1)
    learner = init_learner(
        k_learner, st.cfg.learner, st.team, st.mixer, batch1, forward_networks=st.forward_team
    )
    zi, zf = jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
    return RunnerState(
        env_state=env_state,
        obs=obs,
        held=obs.local.astype(jnp.float32),
        actions=jnp.zeros(obs.decide.shape, jnp.int32),
        ep_return=jnp.zeros((e,), jnp.float32),
        learner=learner,
        buffer=st.buffer.init(example),
        key=k_run,
        hparams=hparams,
        iteration=zi,
        decisions=zi,
        update_credit=zf,
        episodes=zi,
        nonfinite=jnp.zeros((), bool),
        halted=jnp.zeros((), bool),
    )


# ------------------------------------------------------------------------------------ loop


def schedules(cfg: TrainConfig, hp: TrainHyperParams, decisions: jax.Array):
    """(ε, β) at ``decisions`` robot decisions."""
    eps = acting.linear_epsilon(decisions, cfg.eps_start, cfg.eps_end, hp.eps_decay)
    frac = jnp.clip(decisions / (cfg.beta_decay_frac * cfg.total_decisions), 0.0, 1.0)
    beta = hp.beta0 + frac * (cfg.learner.replay.beta_final - hp.beta0)
    return eps, beta


def select(st: _Static, r: RunnerState, eps: jax.Array, key: jax.Array) -> jax.Array:
    """Decentralised ε-greedy / noisy-greedy actions of the deciding agents, i32[E, N].

    With ``cfg.guide_frac`` = g > 0 an exploring agent takes the guide's action with
    probability g and a uniform random one otherwise: guide ε·g, random ε·(1 − g), greedy 1 − ε.
    """
    agents = r.learner.params["agents"]
    g = st.cfg.guide_frac

    def explore(eps_random, key):
        def act(k, held, mask, decide, current):
            return acting.select_actions(
                st.acting_team, agents, held, mask, decide, current, eps_random, k, st.noisy
            )

        keys = jax.random.split(key, st.cfg.n_envs)
        return jax.vmap(act)(keys, r.held, r.obs.action_mask, r.obs.decide, r.actions)

    if g == 0.0:  # plain ε-greedy: no guide is computed
        return explore(eps, key)
    k_act, k_guide, k_coin = jax.random.split(key, 3)
    eps_random = eps * (1.0 - g) / jnp.maximum(1.0 - eps * g, 1e-6)  # random | not guided
    actions = explore(eps_random, k_act)
    guided = jax.vmap(st.guide)(jax.random.split(k_guide, st.cfg.n_envs), r.obs, r.env_state)
    coin = jax.random.uniform(k_coin, actions.shape) < eps * g
    return jnp.where(coin & r.obs.decide, guided.astype(actions.dtype), actions)


def act_and_step(st: _Static, env_params: Any, r: RunnerState, eps: jax.Array, key: jax.Array):
    """Action selection + one vmapped env macro-step.

    Returns (actions i32[E, N], (obs, env_state, reward, terminated, truncated, info)).
    """
    k_act, k_step = jax.random.split(key)
    actions = select(st, r, eps, k_act)
    step = jax.vmap(st.env.step, in_axes=(0, 0, 0, None))
    keys = jax.random.split(k_step, st.cfg.n_envs)
    return actions, step(keys, r.env_state, actions, env_params)


def replay_windows(items: Any, write_index: jax.Array, indices: jax.Array, n: int, stride: int):
    """The n-step windows of the sampled records (``multistep="nstep"``).

    Every iteration adds one record per env, in env order, so the same env's next record sits
    ``stride`` = n_envs slots later (modulo the capacity C). Args: items (leaves [C, ...]),
    write_index i32[] (the next slot to write), indices i32[B]. Returns (items with leaves
    [B, n, ...], valid bool[B, n]): slot k of a window is valid once that record has been
    written. Episode ends inside a window are cut by its terminal records (every episode end is
    terminal: ``TrainConfig`` requires ``bootstrap_on_truncation=False`` for n-step).
    """
    capacity = jax.tree.leaves(items)[0].shape[0]
    k = stride * jnp.arange(n, dtype=jnp.int32)
    slots = (indices[:, None] + k[None, :]) % capacity
    age = (write_index - 1 - indices) % capacity  # 0 = the newest record
    valid = age[:, None] >= k[None, :]
    return jax.tree.map(lambda x: x[slots], items), valid


def _update_once(st: _Static, hp: TrainHyperParams, beta, key, learner, buf):
    """Sample, decode, one learner update, PER priorities. Returns (learner, buf, metrics)."""
    k_sample, k_update = jax.random.split(key)
    sample = st.buffer.sample(buf, k_sample, beta)
    items = sample.items
    if st.cfg.learner.windowed:
        n = st.cfg.learner.effective_n_steps
        items, valid = replay_windows(buf.items, buf.write_index, sample.indices, n, st.cfg.n_envs)
        items = items.replace(mask=valid)
    batch = rollout.decode_record(items, st.cfg.storage)
    learner, metrics, td_abs = update(learner, batch, sample.weights, k_update, hp.learner)
    if st.per:
        eps = jnp.float32(st.cfg.learner.replay.eps)
        buf = st.buffer.set_priorities(buf, sample.indices, (td_abs + eps) ** hp.per_alpha)
    return learner, buf, metrics


_UPDATE_METRICS = ("loss", "td_abs_mean", "q_taken", "grad_norm")


def run_updates(st: _Static, r: RunnerState, n_updates: jax.Array, beta, key):
    """``n_updates`` (traced) learner updates in a while loop. Returns (runner, sums [4], bad)."""
    hp = r.hparams

    def cond(c):
        return c[0] < n_updates

    # The stored records are read-only here: keep them out of the loop carry (only priorities
    # change), so XLA does not thread the whole replay array through every update.
    items = r.buffer.items

    def body(c):
        i, learner, rest, sums, bad = c
        buf = rest.replace(items=items)
        learner, buf, m = _update_once(st, hp, beta, jax.random.fold_in(key, i), learner, buf)
        vals = jnp.stack([m[k] for k in _UPDATE_METRICS]).astype(jnp.float32)
        rest = buf.replace(items=None)
        return i + 1, learner, rest, sums + vals, bad | ~jnp.isfinite(m["loss"])

    rest0 = r.buffer.replace(items=None)
    init = (jnp.int32(0), r.learner, rest0, jnp.zeros((4,), jnp.float32), jnp.bool_(False))
    _, learner, rest, sums, bad = jax.lax.while_loop(cond, body, init)
    return r.replace(learner=learner, buffer=rest.replace(items=items)), sums, bad


def _n_updates(st: _Static, r: RunnerState, new_decisions: jax.Array):
    """(updates to run now i32[], credit left f32[]) from the decision-based schedule."""
    cfg = st.cfg
    started = (r.decisions >= cfg.learning_starts_decisions) & st.buffer.can_sample(
        r.buffer, cfg.learner.replay.batch_size
    )
    if cfg.updates_per_iteration is None:
        earned = new_decisions / cfg.train_freq
    else:  # by the iteration index only: the same in every vmapped run once it has started
        u, t = jnp.float32(cfg.updates_per_iteration), r.iteration.astype(jnp.float32)
        earned = jnp.floor((t + 1.0) * u) - jnp.floor(t * u)
    credit = r.update_credit + jnp.where(started, earned, 0.0)
    cap = cfg.max_updates_per_iteration
    n = jnp.minimum(jnp.floor(credit), cap).astype(jnp.int32)
    return n, jnp.minimum(credit - n, cap)


def iteration(st: _Static, env_params: Any, r: RunnerState, _=None, active=True):
    """One training iteration (module docstring steps 1-5). Returns (runner, ChunkMetrics).

    ``active`` (``bool[]``) False leaves the runner as it is (the replay store is not copied)
    and gives a metrics row with no decisions, episodes or updates.
    """
    active = jnp.asarray(active, bool)
    cfg = st.cfg
    key, k_step, k_update = jax.random.split(r.key, 3)
    eps, beta = schedules(cfg, r.hparams, r.decisions)
    params = _env_params_for(env_params, r.hparams)
    actions, (obs, env_state, reward, term, trunc, info) = act_and_step(st, params, r, eps, k_step)
    lc = cfg.learner
    recs = rollout.make_records(
        r.held,
        r.obs,
        actions,
        reward,
        term,
        trunc,
        info,
        discount_mode=lc.discount_mode,
        bootstrap_on_truncation=lc.bootstrap_on_truncation,
        agent_rewards=lc.mixer.kind == "none" and lc.iql_reward == "agent",
        busy_obs=lc.busy_obs,
    )
    buf = st.buffer.add(r.buffer, rollout.encode_record(recs, cfg.storage), active)
    ended = (term | trunc) & active
    ep_return = r.ep_return + info["team_reward"].astype(jnp.float32)
    stats = rollout.episode_stats(ended, ep_return, info)
    new_dec = jnp.where(active, jnp.sum(r.obs.decide, dtype=jnp.int32), 0)
    moved = r.replace(
        env_state=env_state,
        obs=obs,
        held=rollout.update_held(recs.next_obs, obs.local, obs.decide),
        actions=actions,
        ep_return=jnp.where(ended, 0.0, ep_return),
        key=key,
    )
    bare = lambda x: x.replace(buffer=None, learner=None)  # noqa: E731
    r = tree_where(active, bare(moved), bare(r)).replace(buffer=buf, learner=r.learner)
    n, credit = _n_updates(st, r, new_dec)
    n, credit = jnp.where(active, n, 0), jnp.where(active, credit, r.update_credit)
    r, sums, bad = run_updates(st, r, n, beta, k_update)
    means = sums / jnp.maximum(n, 1).astype(jnp.float32)
    r = r.replace(
        iteration=r.iteration + active.astype(jnp.int32),
        decisions=r.decisions + new_dec,
        update_credit=credit,
        episodes=r.episodes + jnp.sum(ended, dtype=jnp.int32),
        nonfinite=r.nonfinite | bad,
    )
    done = stats.done.astype(jnp.float32)
    total = lambda x: jnp.sum(done * x)  # noqa: E731
    metrics = ChunkMetrics(
        decisions=r.decisions,
        updates=r.learner.step,
        n_updates=n,
        epsilon=eps,
        beta=beta,
        loss=means[0],
        td_abs=means[1],
        q_taken=means[2],
        grad_norm=means[3],
        nonfinite=bad,
        episodes=jnp.sum(ended, dtype=jnp.int32),
        time_cost=total(stats.time_cost),
        cubes=total(stats.cubes),
        collisions=total(stats.collisions),
        ret=total(stats.ret),
        won=total(stats.won),
    )
    return r, metrics


def run_chunk(st: _Static, env_params: Any, r: RunnerState, n_iterations: int):
    """``n_iterations`` iterations in one ``lax.scan``. Returns (runner, ChunkMetrics [T]).

    A run that starts the chunk with its budget spent (``decisions >= total_decisions``) or
    halted stays as it is through the chunk, with rows of no decisions: under a vmap every run
    stops after the chunk in which it reaches its budget, as it would alone, however long the
    others go on.
    """
    active = (r.decisions < st.cfg.total_decisions) & ~r.halted
    body = lambda carry, x: iteration(st, env_params, carry, x, active)  # noqa: E731
    return jax.lax.scan(body, r, None, length=n_iterations)


def evaluate(
    st: _Static, env_params: Any, runner_or_params: Any, key: jax.Array, n_episodes: int
) -> evaluation.EvalMetrics:
    """Greedy-ish decentralised evaluation of one run (ε = ``cfg.eval_eps``)."""
    if isinstance(runner_or_params, RunnerState):
        params = _env_params_for(env_params, runner_or_params.hparams)
        agents = runner_or_params.learner.params["agents"]
    else:
        params, agents = env_params, runner_or_params
    return evaluation.evaluate_policy(
        key,
        agents,
        st.env,
        params,
        st.acting_team,
        n_episodes,
        st.cfg.eval_eps,
        st.cfg.eval_max_steps,
    )


# ------------------------------------------------------------------------------------ trainer


@dataclasses.dataclass(frozen=True)
class Trainer:
    """Single-run pure functions and their jitted versions over a leading run axis R.

    ``init(key, hparams) -> RunnerState``; ``run_chunk(runner, n [static]) -> (runner,
    ChunkMetrics [n])``: one ``lax.scan`` of n iterations (2 chunks of n equal 1 of 2n while
    the run has budget; a run without budget or halted stands still); ``evaluate(runner or
    agent params, key, n_episodes [static]) -> EvalMetrics [n_episodes]`` (ε = ``eval_eps``);
    ``halt(runner, stop bool[])``; ``done(runner)``; ``default_hparams(**overrides)``.
    ``jit_init(keys [R], hparams [R])``, ``jit_run_chunk(runner [R], n)`` (the input runner
    is DONATED: checkpoint before the call) and ``jit_evaluate(runner [R], keys [R], n)``.
    """

    cfg: TrainConfig
    init: Callable[[jax.Array, TrainHyperParams], RunnerState]
    run_chunk: Callable[[RunnerState, int], tuple[RunnerState, ChunkMetrics]]
    evaluate: Callable[[Any, jax.Array, int], evaluation.EvalMetrics]
    jit_init: Callable[[jax.Array, TrainHyperParams], RunnerState]
    jit_run_chunk: Callable[..., tuple[RunnerState, ChunkMetrics]]
    jit_evaluate: Callable[..., evaluation.EvalMetrics]

    def default_hparams(self, **overrides: float) -> TrainHyperParams:
        return TrainHyperParams.from_config(self.cfg, **overrides)

    def done(self, runner: RunnerState) -> jax.Array:
        return (runner.decisions >= self.cfg.total_decisions) | runner.halted

    @staticmethod
    def halt(runner: RunnerState, stop: jax.Array) -> RunnerState:
        """Where ``stop`` (``bool[]``), end the run now: it neither acts nor learns again."""
        return runner.replace(halted=runner.halted | stop)


def forward_networks(forward_conv: str, team_networks: Any) -> Any:
    """The team networks for the learner's passes without gradient, or None (the same ones).

    ``forward_conv`` is ``LearnerConfig.forward_conv``: "xla" (the default; XLA:CPU's
    convolution is faster than ``MatmulConv`` for a forward pass, for one run and, as it runs
    one convolution per run under a vmap over runs, for many: docs/results.md) or "matmul"
    (None: the differentiated pass's ``MatmulConv`` everywhere). Both compute the same function
    of the same parameters (tests/test_networks.py).
    """
    if forward_conv == "matmul" or not hasattr(team_networks, "with_conv_impl"):
        return None
    return team_networks.with_conv_impl(forward_conv)


def make_trainer(
    cfg: TrainConfig,
    env: Any,
    env_params: Any,
    team_networks: Any,
    mixer: Any,
    guide: Callable[[jax.Array, Any, Any], jax.Array] | None = None,
) -> Trainer:
    """Close the pure functions over the static parts and draw the jit boundaries.

    ``guide(key, obs, env_state) -> i32[N]`` (one env) is the exploration guide that
    ``cfg.guide_frac > 0`` needs."""
    if getattr(team_networks, "recurrent", False):
        raise ValueError("make_trainer: recurrent agents are not supported by this trainer yet")
    if cfg.guide_frac > 0 and guide is None:
        raise ValueError(
            f"TrainConfig.guide_frac={cfg.guide_frac!r} needs a guide policy; pass guide= or "
            "set guide_frac=0"
        )
    fwd = forward_networks(cfg.learner.forward_conv, team_networks)
    st = _Static(cfg, env, team_networks, mixer, _make_buffer(cfg), guide, fwd)

    def init_one(key, hparams):
        return init_runner(st, env_params, key, hparams)

    def run_chunk_one(runner, n_iterations):
        return run_chunk(st, env_params, runner, n_iterations)

    def evaluate_one(runner_or_params, key, n_episodes):
        return evaluate(st, env_params, runner_or_params, key, n_episodes)

    chunk = jax.jit(jax.vmap(run_chunk_one, in_axes=(0, None)), static_argnums=1, donate_argnums=0)
    ev = jax.jit(jax.vmap(evaluate_one, in_axes=(0, 0, None)), static_argnums=2)

    def jit_run_chunk(runner, n_iterations: int | None = None):
        return chunk(runner, n_iterations or cfg.chunk_iterations)

    def jit_evaluate(runner_or_params, keys, n_episodes: int | None = None):
        return ev(runner_or_params, keys, n_episodes or cfg.eval_episodes)

    return Trainer(
        cfg=cfg,
        init=init_one,
        run_chunk=run_chunk_one,
        evaluate=evaluate_one,
        jit_init=jax.jit(jax.vmap(init_one)),
        jit_run_chunk=jit_run_chunk,
        jit_evaluate=jit_evaluate,
    )
