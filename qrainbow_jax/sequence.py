"""Episode items, the sequence (RNN) loss and the episode training loop (docs/algorithm.md §6).

The SMAC-like task (SMAX, ``qrainbow_jax.smax``) trains recurrent agents on whole sampled
episodes, PyMARL2-style. Everything here is a pure function of explicit arguments; the static
parts (modules, config, env, buffer functions) ride in the frozen ``Trainer``.

Layout of one ``Episode`` item (T = episode_limit transitions, N agents, A actions)
----------------------------------------------------------------------------------------
obs f32[T+1, N, O], state f32[T+1, S], features f32[T+1, N, U], avail bool[T+1, N, A]
    (index T is the observation after the last possible step), actions i32[T, N],
reward f32[T], terminated bool[T] (post-step TRUE termination of transition t: no bootstrap),
filled bool[T] (transition t is real), reset bool[T+1] (pre-step flag: the RNN hidden state is
zeroed before observation t is consumed), won bool[].

Done alignment (guards JaxMARL issue #119): ``reset`` and ``terminated`` are two flags. The
unroll resets on ``reset[t]``; the target of transition t bootstraps from step t+1 unless
``terminated[t]``. A time-limit end is not terminal (SMAX truncation bootstraps).

Loss (docs/algorithm.md §6), with mask_t = filled_t · Π_{t'<t} (1 − terminated_t'):
    δ_{b,t} = Q_tot(τ_t, a_t, s_t) − [r_t + γ (1 − term_t) Q⁻_tot(τ_{t+1}, a*_{t+1}, s_{t+1})]
    or, with ``multistep="td_lambda"``, Q_tot − G^λ_t (``targets.lambda_returns``: the
    λ-return over the episode, Q⁻_tot as above at every step)
    L = Σ_b w_b Σ_t mask δ² / Σ mask + attend_reg_coef · Σ mask·reg / Σ mask
    p_b = Σ_t mask |δ| / sqrt(Σ_t mask)    (PyMARL2 nq_learner; the buffer adds ε_p)
a* is the online masked argmax (double Q) or the target one.

Public API
----------
``build_trainer(cfg, env, settings) -> Trainer``; ``init_runner(trainer, key) -> RunnerState``
``train_iteration(trainer, runner, hp, seed_axis, active) -> (runner, metrics)``: collect
    ``settings.n_envs`` episodes ε-greedily → add → one learning step → target check (the
    iteration ``experiments.smax_backend`` scans in the training CLI's chunks).
``collect(trainer, params, key, epsilon, n_episodes, seed_axis) -> Episode`` (ε 0: greedy tests).
``train_until(trainer, runner, target_steps, hp, seed_axis)``: iterations until a step count
    (the throughput benchmark's loop).
``episode_masks``, ``sequence_td``, ``sequence_loss``, ``episode_priorities``: the loss pieces.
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

from qrainbow_jax import acting, losses, packing, replay, targets
from qrainbow_jax.config import LearnerConfig
from qrainbow_jax.gru import gru_recurrence
from qrainbow_jax.heads import VectorQHead
from qrainbow_jax.learner import HyperParams, build_mixer, make_optimiser
from qrainbow_jax.networks import GRUAgent, MLPAgent, agent_inputs
from qrainbow_jax.pytree import tree_where
from qrainbow_jax.smax import SmaxEnv


@struct.dataclass
class Episode:
    """One padded episode (see the module docstring for shapes)."""

    obs: jax.Array
    state: jax.Array
    features: jax.Array
    avail: jax.Array
    actions: jax.Array
    reward: jax.Array
    terminated: jax.Array
    filled: jax.Array
    reset: jax.Array
    won: jax.Array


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


def _example_episode(trainer: Trainer) -> Episode:
    env = trainer.env
    t, n = env.episode_limit, env.n_agents
    f32, b = jnp.float32, jnp.bool_
    return Episode(
        obs=jnp.zeros((t + 1, n, env.obs_dim), f32),
        state=jnp.zeros((t + 1, env.state_dim), f32),
        features=jnp.zeros((t + 1, n, env.unit_dim), f32),
        avail=jnp.zeros((t + 1, n, env.n_actions), b),
        actions=jnp.zeros((t, n), jnp.int32),
        reward=jnp.zeros((t,), f32),
        terminated=jnp.zeros((t,), b),
        filled=jnp.zeros((t,), b),
        reset=jnp.zeros((t + 1,), b),
        won=jnp.zeros((), b),
    )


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
        buffer=trainer.buffer.init(_example_episode(trainer)),
        key=k_run,
        env_steps=zero,
        episodes=zero + 0,
        updates=zero + 0,
    )


# --------------------------------------------------------------------------------------------
# agent forward


def _inputs(trainer: Trainer, obs: jax.Array, last_action: jax.Array) -> jax.Array:
    """obs f32[..., N, O], last_action i32[..., N] (−1 = none) -> f32[..., N, I]."""
    env, net = trainer.env, trainer.cfg.network
    n = env.n_agents
    ids = jnp.broadcast_to(jnp.arange(n), obs.shape[:-1])
    x = agent_inputs(obs, ids, n) if net.obs_agent_id else obs
    if net.obs_last_action:
        x = jnp.concatenate([x, jax.nn.one_hot(last_action, env.n_actions, dtype=x.dtype)], -1)
    return x


def agent_step(trainer: Trainer, agent_params, hidden, obs, last_action, reset):
    """One decision step. hidden f32[..., N, H], reset bool[...] -> (hidden', q f32[..., N, A])."""
    x = _inputs(trainer, obs, last_action)
    if not trainer.recurrent:
        q, _ = trainer.agent.apply(agent_params, x)
        return hidden, q
    r = jnp.broadcast_to(reset[..., None], x.shape[:-1])
    hidden, (q, _) = trainer.agent.apply(agent_params, hidden, x, r)
    return hidden, q


def unroll_q(trainer: Trainer, agent_params, batch: Episode) -> jax.Array:
    """Q over whole episodes, time-major. batch [B, ...] -> q f32[T+1, B, N, A].

    The GRU starts from zeros and resets on ``batch.reset[:, t]`` before consuming obs t.
    Only the recurrence runs inside ``lax.scan`` (``gru_recurrence``); the input layer, the
    GRU's input-side gates and the head act on all T+1 steps at once as 2-D matmuls over
    rows (see ``_rows``). The input layer runs on the batch-major observations with fc1's
    kernel split by input part (``_fc1``), so neither the wide observations are transposed
    nor the agent-id / last-action one-hots concatenated to them: the same function as
    stepping ``GRUAgent`` (tested) at a fraction of the cost on XLA:CPU.
    """
    acts = batch.actions  # [B, T, N]
    last = jnp.concatenate([jnp.full_like(acts[:, :1], -1), acts], axis=1)  # [B, T+1, N]
    if not trainer.recurrent:
        x = _inputs(trainer, batch.obs, last)  # [B, T+1, N, I]
        return jnp.swapaxes(_rows(lambda r: trainer.agent.apply(agent_params, r)[0], x), 0, 1)
    p = agent_params["params"]
    g = p["gru"]
    e = jnp.swapaxes(_fc1(trainer, p["fc1"], batch.obs, last), 0, 1)  # [T+1, B, N, H]
    lead = e.shape[:-1]
    w_i = jnp.concatenate([g[k]["kernel"] for k in ("ir", "iz", "in")], axis=-1)
    b_i = jnp.concatenate([g[k]["bias"] for k in ("ir", "iz", "in")], axis=-1)
    xi = (e.reshape(-1, e.shape[-1]) @ w_i).reshape(lead[0], -1, w_i.shape[-1])  # bias: in-loop
    w_h = jnp.concatenate([g[k]["kernel"] for k in ("hr", "hz", "hn")], axis=-1)
    resets = jnp.repeat(jnp.swapaxes(batch.reset, 0, 1), lead[2], axis=1)  # [T+1, B·N]
    hs = gru_recurrence(w_h, b_i, g["hn"]["bias"], xi, resets)  # [T+1, B·N, H], rows (b, n)
    agent = trainer.agent
    head = VectorQHead(agent.n_actions, agent.dueling, agent.noisy, agent.sigma0, agent.n_quantiles)
    q = head.apply({"params": p["head"]}, hs.reshape(-1, hs.shape[-1]))
    return q.reshape(*lead, *q.shape[1:])


def _fc1(trainer: Trainer, p, obs: jax.Array, last: jax.Array) -> jax.Array:
    """ReLU(fc1([obs, one_hot(id), one_hot(last)])) without building the concatenation.

    obs f32[..., N, O], last i32[..., N] -> f32[..., N, H]. The kernel's rows split by input
    part: obs rows as one 2-D matmul, the id rows added per agent (one_hot(i) · W = W[i]) and
    the last-action rows as a one-hot matmul (all zeros for "none"): the same value as
    ``agent_inputs`` then Dense, up to float rounding.
    """
    env, net = trainer.env, trainer.cfg.network
    n, o = env.n_agents, env.obs_dim
    k = p["kernel"]
    y = _rows(lambda r: r @ k[:o], obs)
    if net.obs_agent_id:
        y = y + k[o : o + n]
    if net.obs_last_action:
        w_a = k[o + n * net.obs_agent_id :]
        y = y + _rows(lambda r: r @ w_a, jax.nn.one_hot(last, env.n_actions, dtype=obs.dtype))
    return jax.nn.relu(y + p["bias"])


def _rows(f, x: jax.Array) -> jax.Array:
    """``f`` on x f32[..., I] flattened to 2-D rows, reshaped back: f32[..., *out].

    XLA:CPU computes a Dense kernel's gradient over a 4-D input (a dot contracting three axes)
    about 6x slower than over the same rows as one 2-D matrix (measured: 79 vs 13 ms for
    fc1 on a 3s5z batch).
    """
    y = f(x.reshape(-1, x.shape[-1]))
    return y.reshape(*x.shape[:-1], *y.shape[1:])


# --------------------------------------------------------------------------------------------
# loss


def episode_masks(
    filled: jax.Array, terminated: jax.Array, reset: jax.Array | None = None
) -> jax.Array:
    """mask_t = filled_t · Π_{t'<t}(1 − terminated_t'). bool[..., T] x2 -> f32[..., T].

    With ``reset`` (bool[..., T], transition t starts an episode) the product runs over the
    transitions since the last reset only, as in a row of packed episodes.
    """
    term = terminated.astype(jnp.float32)
    before = jnp.cumsum(term, axis=-1) - term  # terminations before t
    if reset is not None:
        before = before - jax.lax.cummax(jnp.where(reset, before, 0.0), axis=before.ndim - 1)
    return filled.astype(jnp.float32) * (before == 0)


def _mix(trainer: Trainer, mixer_params, qs, state, feats):
    """qs f32[T, B, N], state f32[T, B, S], feats f32[T, B, N, U] -> (q_tot, reg) f32[T, B]."""
    t, b = qs.shape[:2]
    flat = lambda x: x.reshape(t * b, *x.shape[2:])  # noqa: E731
    q_tot, aux = trainer.mixer.apply(mixer_params, flat(qs), flat(state), flat(feats))
    return q_tot.reshape(t, b), aux["attend_reg"].reshape(t, b)


def _take(q: jax.Array, a: jax.Array) -> jax.Array:
    return jnp.take_along_axis(q, a[..., None], axis=-1)[..., 0]


def sequence_td(trainer: Trainer, params, target_params, batch: Episode, gamma):
    """TD errors of every transition. batch [B, ...] -> (δ f32[B, T], mask f32[B, T], reg)."""
    cfg = trainer.cfg
    q = unroll_q(trainer, params["agents"], batch)  # [T+1, B, N, A]
    q_tgt = jax.lax.stop_gradient(unroll_q(trainer, target_params["agents"], batch))
    sw = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    acts, avail = sw(batch.actions), sw(batch.avail)
    state, feats = sw(batch.state), sw(batch.features)
    chosen = _take(q[:-1], jnp.maximum(acts, 0))  # [T, B, N] (−1: an empty packed slot)
    selector = jax.lax.stop_gradient(q[1:]) if cfg.double_q else q_tgt[1:]
    a_next = targets.masked_argmax(selector, avail[1:])
    q_tot, reg = _mix(trainer, params["mixer"], chosen, state[:-1], feats[:-1])
    q_next, _ = _mix(
        trainer, target_params["mixer"], _take(q_tgt[1:], a_next), state[1:], feats[1:]
    )
    mask = episode_masks(batch.filled, batch.terminated, batch.reset[:, :-1])
    if cfg.multistep == "td_lambda":
        returns = partial(targets.lambda_returns, gamma=gamma, lam=cfg.td_lambda)
        y = sw(jax.vmap(returns)(batch.reward, batch.terminated, mask, sw(q_next)))
    else:
        term = sw(batch.terminated).astype(jnp.float32)
        y = sw(batch.reward) + gamma * (1.0 - term) * q_next
    delta = q_tot - jax.lax.stop_gradient(y)
    delta = jnp.where(mask > 0, sw(delta), 0.0)  # padding never carries values (no NaN leaks)
    return delta, mask, jnp.where(mask > 0, sw(reg), 0.0)


def episode_priorities(
    delta: jax.Array, mask: jax.Array, slot_episode: jax.Array | None = None, n: int = 0
) -> jax.Array:
    """Raw PER priority per episode: Σ_t mask|δ| / sqrt(Σ_t mask). f32[R, T] x2 -> f32[n].

    Without ``slot_episode`` row b is episode b (n = R); with it (i32[R, T], −1 for none) the
    sums run over the slots of each of the ``n`` sampled episodes (a packed batch).
    """
    if slot_episode is None:
        num, n_steps = jnp.sum(mask * jnp.abs(delta), axis=-1), jnp.sum(mask, axis=-1)
    else:
        ids = slot_episode.reshape(-1)
        num = jax.ops.segment_sum((mask * jnp.abs(delta)).reshape(-1), ids, num_segments=n)
        n_steps = jax.ops.segment_sum(mask.reshape(-1), ids, num_segments=n)
    return num / jnp.sqrt(jnp.maximum(n_steps, 1.0))


def sequence_loss(
    params,
    target_params,
    batch: Episode,
    weights,
    hp: HyperParams,
    trainer,
    slot_episode: jax.Array | None = None,
):
    """Weighted masked sequence loss (module docstring). weights f32[B] -> (loss, aux).

    ``batch`` is B padded episodes, or packed rows with ``slot_episode`` (i32[R, T]: the
    sampled episode of each transition slot, −1 for none; :func:`qrainbow_jax.packing.pack`).
    """
    cfg = trainer.cfg
    delta, mask, reg = sequence_td(trainer, params, target_params, batch, hp.gamma)
    per = jax.vmap(lambda d: losses.td_loss(d, cfg.loss, cfg.huber_delta))(delta.reshape(-1))
    per = per.reshape(delta.shape)
    if slot_episode is None:
        slot_w = jnp.broadcast_to(weights[:, None], mask.shape)
    else:
        slot_w = jnp.where(slot_episode >= 0, weights[jnp.maximum(slot_episode, 0)], 0.0)
    denom = jnp.maximum(jnp.sum(mask), 1.0)
    td = jnp.sum(slot_w * mask * per) / denom
    reg_term = hp.attend_reg_coef * jnp.sum(mask * reg) / denom
    priorities = episode_priorities(delta, mask, slot_episode, weights.shape[0])
    aux = {
        "td_loss": td,
        "attend_reg": reg_term,
        "priorities": jax.lax.stop_gradient(priorities),
        "td_abs_mean": jnp.sum(mask * jnp.abs(delta)) / denom,
    }
    return td + reg_term, aux


# --------------------------------------------------------------------------------------------
# acting and episodes


def _episode_step(trainer: Trainer, params, epsilon, carry, inp):
    """One env step of one episode inside ``lax.scan`` (records the pre-step data)."""
    env_state, ob, hidden, last, done_before = carry
    t, key = inp
    k_act, k_env = jax.random.split(key)
    hidden, q = agent_step(trainer, params["agents"], hidden, ob.obs, last, t == 0)
    n = trainer.env.n_agents
    decide = jnp.ones((n,), jnp.bool_)
    mask = ob.action_mask
    a = acting.select_from_q(q, mask, decide, jnp.zeros((n,), jnp.int32), epsilon, k_act)
    ob2, env_state, _, terminated, truncated, info = trainer.env.step_env(k_env, env_state, a)
    filled = ~done_before
    reward = jnp.where(filled, info["team_reward"], 0.0)
    rec = (ob, a, reward, terminated & filled, filled, t == 0, info["won"] & filled)
    return (env_state, ob2, hidden, a, done_before | terminated | truncated), rec


def _chunk_len(limit: int, chunk: int) -> int:
    """The largest divisor of ``limit`` that is <= ``chunk`` (the collection scan length)."""
    return max(d for d in range(1, min(limit, chunk) + 1) if limit % d == 0)


def _bcast(mask: jax.Array, x: jax.Array) -> jax.Array:
    """``mask`` with trailing singleton axes to broadcast against ``x``."""
    return mask.reshape(*mask.shape, *(1,) * (x.ndim - mask.ndim))


def collect(
    trainer: Trainer,
    params,
    key: jax.Array,
    epsilon,
    n_episodes: int,
    seed_axis: str | None = None,
) -> Episode:
    """``n_episodes`` ε-greedy episodes from ``reset`` in parallel, padded to T = episode_limit.

    Time runs in chunks of ``settings.collect_chunk`` steps (a ``lax.scan`` over the vmapped
    episodes) inside a ``while_loop`` that stops after the chunk in which the last episode
    ended, so padding costs at most one chunk instead of T − length steps. ``seed_axis``
    names the caller's vmap axis over seeds: the stop test then waits for every seed
    (``lax.pmax``), which keeps the loop predicate unbatched (a batched predicate would make
    XLA select every carried record at every chunk). Padded transitions are zeros with
    ``filled`` False; the per-step keys are those of one fixed-length scan, so the real steps
    do not depend on the chunking.
    """
    env = trainer.env
    n, t_max = env.n_agents, env.episode_limit
    length = _chunk_len(t_max, trainer.settings.collect_chunk)
    n_chunks = t_max // length
    keys = jax.random.split(key, n_episodes)
    k_reset, k_steps = jax.vmap(jax.random.split, out_axes=1)(keys)
    ob, env_state = jax.vmap(env.reset)(k_reset)
    step_keys = jax.vmap(lambda k: jax.random.split(k, t_max))(k_steps)  # [E, T]
    step_keys = jnp.swapaxes(step_keys, 0, 1).reshape(n_chunks, length, n_episodes)
    hidden = jnp.zeros((n_episodes, n, trainer.cfg.network.hidden_dim), jnp.float32)
    last = jnp.full((n_episodes, n), -1, jnp.int32)
    carry = (env_state, ob, hidden, last, jnp.zeros((n_episodes,), jnp.bool_))
    one = jax.vmap(partial(_episode_step, trainer, params, epsilon), in_axes=(0, (None, 0)))

    def chunk(c, i):
        return jax.lax.scan(one, c, (i * length + jnp.arange(length), step_keys[i]))

    rec_shape = jax.eval_shape(chunk, carry, 0)[1]
    recs = jax.tree.map(lambda x: jnp.zeros((t_max, *x.shape[1:]), x.dtype), rec_shape)

    def cond(s):
        i, c, _ = s
        running = ~jnp.all(c[4])
        if seed_axis is not None:
            running = jax.lax.pmax(running.astype(jnp.int32), seed_axis) > 0
        return (i < n_chunks) & running

    def body(s):
        i, c, r = s
        c, new = chunk(c, i)
        real = new[4]  # filled f32[L, E]: zero the padding (the same under any seed layout)
        new = jax.tree.map(lambda x: jnp.where(_bcast(real, x), x, jnp.zeros_like(x)), new)
        put = lambda big, x: jax.lax.dynamic_update_slice_in_dim(big, x, i * length, 0)  # noqa: E731
        return i + 1, c, jax.tree.map(put, r, new)

    i_end, (_, last_ob, _, _, _), rec = jax.lax.while_loop(cond, body, (0, carry, recs))
    obs_seq, acts, rew, term, filled, reset, won = jax.tree.map(
        lambda x: jnp.swapaxes(x, 0, 1), rec
    )
    # the observation after step T-1 is real only where the episode ran that far
    ran = (i_end == n_chunks) & filled[:, -1]
    last_ob = jax.tree.map(lambda x: jnp.where(_bcast(ran, x), x, jnp.zeros_like(x)), last_ob)
    cat = lambda seq, end: jnp.concatenate([seq, end[:, None]], axis=1)  # noqa: E731
    return Episode(
        obs=cat(obs_seq.obs, last_ob.obs),
        state=cat(obs_seq.state, last_ob.state),
        features=cat(obs_seq.features, last_ob.features),
        avail=cat(obs_seq.action_mask, last_ob.action_mask),
        actions=acts,
        reward=rew,
        terminated=term,
        filled=filled,
        reset=cat(reset, jnp.zeros((n_episodes,), jnp.bool_)),
        won=jnp.any(won, axis=1),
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
