"""The SMAX learner's episode training loop (docs/algorithm.md §6), PyMARL2-style.

The SMAC-like task (SMAX, ``qrainbow_jax.smax``) trains recurrent agents on whole sampled
episodes. Everything here is a pure function of explicit arguments; the static parts
(modules, config, env, buffer functions) ride in the frozen ``Trainer``. The pieces live
beside it: the items and their collection in :mod:`qrainbow_jax.episodes`, the agents'
Q-values over episodes in :mod:`qrainbow_jax.unroll`, the loss in
:mod:`qrainbow_jax.episode_loss` and the packing of sampled episodes into rows in
:mod:`qrainbow_jax.packing`.

Public API
----------
``build_trainer(cfg, env, settings) -> Trainer``; ``init_runner(trainer, key) -> RunnerState``
``train_iteration(trainer, runner, hp, seed_axis, active) -> (runner, metrics)``: collect
    ``settings.n_envs`` episodes ε-greedily → add → one learning step → target check (the
    iteration ``experiments.smax_backend`` scans in the training CLI's chunks).
``learn_step(trainer, runner, key, hp, seed_axis)``: sample, one optimiser step, priorities.
``train_until(trainer, runner, target_steps, hp, seed_axis)``: iterations until a step count
    (the throughput benchmark's loop).
Seeds are a vmap axis; name it and pass the name, which keeps the loop predicates unbatched:
``jax.jit(jax.vmap(partial(train_until, trainer, seed_axis="seed"), (0, None), axis_name="seed"))``.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from qrainbow_jax import acting, packing, replay
from qrainbow_jax.config import LearnerConfig
from qrainbow_jax.episode_loss import episode_masks, sequence_loss
from qrainbow_jax.episodes import Episode, collect, example_episode
from qrainbow_jax.learner import HyperParams, build_mixer, make_optimiser
from qrainbow_jax.networks import GRUAgent, MLPAgent
from qrainbow_jax.pytree import tree_where
from qrainbow_jax.smax import SmaxEnv


@dataclasses.dataclass(frozen=True)
class LoopSettings:
    """Episode-loop settings (docs/algorithm.md §9.4; CPU-sized defaults).

    n_envs: episodes collected per iteration (PyMARL2: 8 parallel envs, 1 update each).
    capacity: buffer size in episodes (PyMARL2: 5000). epsilon_*: linear ε schedule over
    ``epsilon_anneal_steps`` env steps (PyMARL2: 1.0 → 0.05 over 100k). total_updates: the
    length of PER's β annealing (β0 → β_final). collect_chunk: collection steps per chunk
    (episodes stop being stepped after the chunk in which the last one ended). row_buckets:
    how many row counts (B/k, 2B/k, .., B) the learner packs the sampled episodes into
    (``_loss_grads``, :mod:`qrainbow_jax.packing`; each is compiled, so more buckets cost
    compile time).
    """

    n_envs: int = 8
    capacity: int = 5000
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_anneal_steps: int = 100_000
    total_updates: int = 10_000
    collect_chunk: int = 10
    row_buckets: int = 1

    def __post_init__(self) -> None:
        fields = (
            "n_envs",
            "capacity",
            "epsilon_anneal_steps",
            "total_updates",
            "collect_chunk",
            "row_buckets",
        )
        for f in fields:
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"LoopSettings.{f}={v!r} must be an integer >= 1")
        for f in ("epsilon_start", "epsilon_end"):
            v = getattr(self, f)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"LoopSettings.{f}={v!r} must be in [0, 1]")
        if self.n_envs > self.capacity:
            raise ValueError(
                f"LoopSettings.n_envs={self.n_envs} must be <= capacity={self.capacity}"
            )


@dataclasses.dataclass(frozen=True, eq=False)
class Trainer:
    """Static part of the episode loop: config, modules, env, buffer functions, settings."""

    cfg: LearnerConfig
    env: SmaxEnv
    agent: nn.Module
    mixer: nn.Module
    buffer: Any
    settings: LoopSettings

    @property
    def recurrent(self) -> bool:
        return isinstance(self.agent, GRUAgent)


@struct.dataclass
class RunnerState:
    """Everything one seed's loop carries (vmap the whole state for a seed axis)."""

    params: Any  # {"agents", "mixer"}
    target_params: Any
    opt_state: Any
    buffer: Any
    key: jax.Array
    env_steps: jax.Array  # i32[] real (filled) env steps collected
    episodes: jax.Array  # i32[]
    updates: jax.Array  # i32[] learning steps taken


# --------------------------------------------------------------------------------------------
# construction


def check_config(cfg: LearnerConfig) -> None:
    """ValueError naming a learner switch the episode loop does not implement."""
    bad = {
        "mixer.kind": (cfg.mixer.kind, ("vdn", "qmix", "qatten")),
        "distributional": (cfg.distributional, ("off",)),
        "multistep": (cfg.multistep, ("none", "td_lambda")),
        "network.agent": (cfg.network.agent, ("gru", "mlp")),
        "noisy": (cfg.noisy, (False,)),
    }
    for name, (value, allowed) in bad.items():
        if value not in allowed:
            raise ValueError(
                f"the episode loop does not support {name}={value!r}; allowed: {list(allowed)}"
            )


def build_trainer(cfg: LearnerConfig, env: SmaxEnv, settings: LoopSettings) -> Trainer:
    """Modules and buffer for ``cfg`` on ``env`` (validated; see ``check_config``)."""
    check_config(cfg)
    net = cfg.network
    cls = GRUAgent if net.agent == "gru" else MLPAgent
    agent = cls(env.n_actions, net.hidden_dim, dueling=cfg.dueling)
    mixer = build_mixer(cfg, env.n_agents)
    r = cfg.replay
    cap, bsz = settings.capacity, r.batch_size
    if bsz > cap:
        raise ValueError(f"replay.batch_size={bsz} must be <= LoopSettings.capacity={cap}")
    if r.per:
        buf = replay.make_prioritised_buffer(cap, bsz, r.alpha, r.eps, r.is_norm)
    else:
        buf = replay.make_uniform_buffer(cap, bsz)
    return Trainer(cfg, env, agent, mixer, buf, settings)


def _input_dim(trainer: Trainer) -> int:
    env, net = trainer.env, trainer.cfg.network
    return env.obs_dim + env.n_agents * net.obs_agent_id + env.n_actions * net.obs_last_action


def init_params(trainer: Trainer, key: jax.Array) -> dict[str, Any]:
    """Fresh {"agents", "mixer"} parameters (explicit key)."""
    env = trainer.env
    k_a, k_m = jax.random.split(key)
    n = env.n_agents
    x = jnp.zeros((n, _input_dim(trainer)), jnp.float32)
    if trainer.recurrent:
        h = trainer.agent.initial_hidden((n,))
        agents = trainer.agent.init(k_a, h, x, jnp.zeros((n,), jnp.bool_))
    else:
        agents = trainer.agent.init(k_a, x)
    qs = jnp.zeros((1, n), jnp.float32)
    st = jnp.zeros((1, env.state_dim), jnp.float32)
    ft = jnp.zeros((1, n, env.unit_dim), jnp.float32)
    return {"agents": agents, "mixer": trainer.mixer.init(k_m, qs, st, ft)}


def init_runner(trainer: Trainer, key: jax.Array) -> RunnerState:
    """Step-0 state of one seed: params, an identical target copy, empty buffer."""
    k_init, k_run = jax.random.split(key)
    params = init_params(trainer, k_init)
    zero = jnp.zeros((), jnp.int32)
    return RunnerState(
        params=params,
        target_params=jax.tree.map(jnp.array, params),
        opt_state=make_optimiser(trainer.cfg).init(params),
        buffer=trainer.buffer.init(example_episode(trainer.env)),
        key=k_run,
        env_steps=zero,
        episodes=zero + 0,
        updates=zero + 0,
    )


# --------------------------------------------------------------------------------------------
# learning


def _beta(trainer: Trainer, updates: jax.Array) -> jax.Array:
    r = trainer.cfg.replay
    frac = jnp.clip(updates.astype(jnp.float32) / trainer.settings.total_updates, 0.0, 1.0)
    return r.beta0 + (r.beta_final - r.beta0) * frac


def row_counts(trainer: Trainer) -> tuple[int, ...]:
    """The packed row counts the learner picks from (``settings.row_buckets`` of them, up to B)."""
    b, k = trainer.cfg.replay.batch_size, trainer.settings.row_buckets
    return tuple(sorted({-(-b * (i + 1) // k) for i in range(k)}))


def _loss_grads(trainer: Trainer, params, target_params, items: Episode, weights, hp, seed_axis):
    """value_and_grad of ``sequence_loss`` on the sampled episodes packed into rows.

    The B padded episodes are packed head to tail (:mod:`qrainbow_jax.packing`) into the
    fewest of ``row_counts`` rows that hold them (``lax.switch``; with ``seed_axis`` the most
    over the seeds, which keeps the switch a real branch under vmap instead of running every
    count). The loss, gradient and priorities are the padded batch's: only the rows of
    padding are not unrolled.
    """
    grad_fn = jax.value_and_grad(sequence_loss, has_aux=True)
    mask = episode_masks(items.filled, items.terminated)
    lengths = jnp.sum(items.filled.astype(jnp.int32), axis=-1)
    placement = packing.plan(lengths, items.reset.shape[1])
    counts = row_counts(trainer)
    used = placement.rows_used
    if seed_axis is not None:
        used = jax.lax.pmax(used, seed_axis)
    idx = jnp.searchsorted(jnp.asarray(counts), used)  # first count >= used

    def branch(rows, p, tp, it, w):
        packed, slot_episode = packing.pack(it, mask, placement, rows)
        return grad_fn(p, tp, packed, w, hp, trainer, slot_episode)

    branches = [partial(branch, r) for r in counts]
    return jax.lax.switch(idx, branches, params, target_params, items, weights)


def learn_step(
    trainer: Trainer,
    runner: RunnerState,
    key: jax.Array,
    hp: HyperParams,
    seed_axis: str | None = None,
):
    """Sample, one clipped optimiser step, new priorities. -> (params, opt_state, buffer, m)."""
    batch = trainer.buffer.sample(runner.buffer, key, _beta(trainer, runner.updates))
    (loss, aux), grads = _loss_grads(
        trainer, runner.params, runner.target_params, batch.items, batch.weights, hp, seed_axis
    )
    gnorm = optax.tree.norm(grads)
    clip = jnp.minimum(1.0, hp.grad_clip / (gnorm + 1e-6))
    grads = jax.tree.map(lambda g: g * clip, grads)
    upd, opt_state = make_optimiser(trainer.cfg).update(grads, runner.opt_state, runner.params)
    params = jax.tree.map(lambda p, u: p - hp.lr * u, runner.params, upd)
    buf = trainer.buffer.set_priorities(runner.buffer, batch.indices, aux.pop("priorities"))
    return params, opt_state, buf, dict(aux, loss=loss, grad_norm=gnorm)


def train_iteration(
    trainer: Trainer,
    runner: RunnerState,
    hp: HyperParams,
    seed_axis: str | None = None,
    active: jax.Array | bool = True,
):
    """Collect n_envs episodes, add them, learn once (when a batch fits), maybe copy target.

    ``active`` (``bool[]``) False leaves the runner as it was (a run that has its budget or was
    halted stands still under a vmap over runs; the stored episodes are not copied).
    -> (runner, metrics): loss, td_abs_mean, grad_norm, epsilon, the collected episodes' mean
    ``train_win`` and ``train_return``, ``learned`` and ``nonfinite`` (f32 flags).
    """
    s = trainer.settings
    active = jnp.asarray(active, jnp.bool_)
    key, k_col, k_learn = jax.random.split(runner.key, 3)
    eps = acting.linear_epsilon(
        runner.env_steps, s.epsilon_start, s.epsilon_end, s.epsilon_anneal_steps
    )
    episodes = collect(trainer, runner.params, k_col, eps, s.n_envs, seed_axis)
    buf = trainer.buffer.add(runner.buffer, episodes, active)
    n_steps = jnp.where(active, jnp.sum(episodes.filled.astype(jnp.int32)), 0)
    runner = runner.replace(
        buffer=buf,
        key=jnp.where(active, key, runner.key),
        env_steps=runner.env_steps + n_steps,
    )
    ready = active & (buf.size >= trainer.cfg.replay.batch_size)
    params, opt_state, buf2, m = learn_step(trainer, runner, k_learn, hp, seed_axis)
    # learn_step changes only the priorities: select those, never the stored episodes
    new = (params, opt_state, buf2.replace(items=None))
    old = (runner.params, runner.opt_state, buf.replace(items=None))
    params, opt_state, buf2 = tree_where(ready, new, old)
    buf2 = buf2.replace(items=buf.items)
    ep_before = runner.episodes
    ep_after = ep_before + jnp.where(active, s.n_envs, 0)
    due = ready & (ep_after // hp.target_period > ep_before // hp.target_period)
    target = tree_where(due, params, runner.target_params)
    runner = runner.replace(
        params=params,
        opt_state=opt_state,
        buffer=buf2,
        target_params=target,
        episodes=ep_after,
        updates=runner.updates + ready.astype(jnp.int32),
    )
    metrics = dict(m, epsilon=eps, train_win=jnp.mean(episodes.won.astype(jnp.float32)))
    metrics["train_return"] = jnp.mean(jnp.sum(episodes.reward, axis=-1))
    metrics["learned"] = ready.astype(jnp.float32)
    metrics["nonfinite"] = (ready & ~jnp.isfinite(m["loss"])).astype(jnp.float32)
    return runner, metrics


_LOGGED = ("loss", "td_abs_mean", "grad_norm", "train_win", "epsilon")


def _masked_means(sums: dict, learned, nonfinite) -> dict:
    """Per-update means of the logged metrics (NaN only when nothing learned), plus the
    number of updates and of updates whose loss was not finite."""
    out = {k: sums[k] / jnp.where(learned > 0, learned, jnp.nan) for k in _LOGGED}
    return dict(out, updates=learned, nonfinite_updates=nonfinite)


def train_until(
    trainer: Trainer,
    runner: RunnerState,
    target_steps,
    hp: HyperParams | None = None,
    seed_axis: str | None = None,
):
    """Iterate until ``runner.env_steps >= target_steps`` (traced: no recompiling per chunk).

    Under ``vmap`` over seeds, pass the vmap's ``axis_name`` as ``seed_axis``: every seed then
    runs until the SLOWEST seed passes the target (``lax.pmin``), so seeds run the same number
    of iterations and may overshoot by a few. Without it the batched while loop freezes
    finished seeds by selecting the whole carried state, replay buffer included, at every
    iteration (measured: 2 seeds cost more in total than 1). -> (runner, metrics: means over
    the learning iterations of this call, NaN when none learned; ``updates``; and
    ``nonfinite_updates``, the updates whose loss was NaN or inf, which tell a diverged run
    from one that has not started learning).
    """
    hp = HyperParams.from_config(trainer.cfg) if hp is None else hp
    zeros = {k: jnp.zeros((), jnp.float32) for k in _LOGGED + ("learned", "nonfinite")}

    def cond(c):
        steps = c[0].env_steps
        if seed_axis is not None:
            steps = jax.lax.pmin(steps, seed_axis)
        return steps < target_steps

    def body(c):
        r, sums = c
        r, m = train_iteration(trainer, r, hp, seed_axis)
        ok = m["learned"] > 0
        return r, {k: v + jnp.where(ok, m[k], 0.0) for k, v in sums.items()}

    runner, sums = jax.lax.while_loop(cond, body, (runner, zeros))
    return runner, _masked_means(sums, sums["learned"], sums["nonfinite"])
