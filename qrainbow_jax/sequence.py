"""Episode items, the sequence (RNN) loss and the episode training loop (algo-spec §3.3, §6).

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

Loss (spec §3.3), with mask_t = filled_t · Π_{t'<t} (1 − terminated_t'):
    δ_{b,t} = Q_tot(τ_t, a_t, s_t) − [r_t + γ (1 − term_t) Q⁻_tot(τ_{t+1}, a*_{t+1}, s_{t+1})]
    L = Σ_b w_b Σ_t mask δ² / Σ mask + attend_reg_coef · Σ mask·reg / Σ mask
    p_b = Σ_t mask |δ| / sqrt(Σ_t mask)    (PyMARL2 nq_learner; the buffer adds ε_p)
a* is the online masked argmax (double Q) or the target one.

Public API
----------
``build_trainer(cfg, env, settings) -> Trainer``; ``init_runner(trainer, key) -> RunnerState``
``train_chunk(trainer, runner, n_iters) -> (runner, metrics)``: ``n_iters`` iterations of
    [collect ``settings.n_envs`` episodes ε-greedily → add → one learning step → target check].
``evaluate(trainer, params, key, n_episodes) -> {"win_rate", "return", "length"}`` (greedy).
``episode_masks``, ``sequence_td``, ``sequence_loss``, ``episode_priorities``: the loss pieces.
Seeds are a vmap axis: ``jax.jit(jax.vmap(partial(train_chunk, trainer, n_iters=K)))``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from qrainbow_jax import acting, losses, replay, targets
from qrainbow_jax.config import LearnerConfig
from qrainbow_jax.learner import HyperParams, build_mixer, make_optimiser
from qrainbow_jax.networks import GRUAgent, MLPAgent, agent_inputs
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
    """Episode-loop settings (algo-spec §8, SMAC-like column; CPU-sized defaults).

    n_envs: episodes collected per iteration (PyMARL2: 8 parallel envs, 1 update each).
    capacity: buffer size in episodes (PyMARL2: 5000). epsilon_*: linear ε schedule over
    ``epsilon_anneal_steps`` env steps (PyMARL2: 1.0 → 0.05 over 100k). total_updates: the
    length of PER's β annealing (β0 → β_final).
    """

    n_envs: int = 8
    capacity: int = 5000
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_anneal_steps: int = 100_000
    total_updates: int = 10_000

    def __post_init__(self) -> None:
        for f in ("n_envs", "capacity", "epsilon_anneal_steps", "total_updates"):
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


def _check_cfg(cfg: LearnerConfig) -> None:
    bad = {
        "mixer.kind": (cfg.mixer.kind, ("vdn", "qmix", "qatten")),
        "distributional": (cfg.distributional, ("off",)),
        "multistep": (cfg.multistep, ("none",)),
        "network.agent": (cfg.network.agent, ("gru", "mlp")),
        "noisy": (cfg.noisy, (False,)),
    }
    for name, (value, allowed) in bad.items():
        if value not in allowed:
            raise ValueError(
                f"the episode loop does not support {name}={value!r}; allowed: {list(allowed)}"
            )


def build_trainer(cfg: LearnerConfig, env: SmaxEnv, settings: LoopSettings) -> Trainer:
    """Modules and buffer for ``cfg`` on ``env`` (validated; see ``_check_cfg``)."""
    _check_cfg(cfg)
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
    """
    obs = jnp.swapaxes(batch.obs, 0, 1)  # [T+1, B, N, O]
    resets = jnp.swapaxes(batch.reset, 0, 1)  # [T+1, B]
    acts = jnp.swapaxes(batch.actions, 0, 1)  # [T, B, N]
    last = jnp.concatenate([jnp.full_like(acts[:1], -1), acts], axis=0)
    h0 = jnp.zeros((*obs.shape[1:3], trainer.cfg.network.hidden_dim), jnp.float32)

    def step(h, inp):
        o, la, r = inp
        return agent_step(trainer, agent_params, h, o, la, r)

    _, q = jax.lax.scan(step, h0, (obs, last, resets))
    return q


# --------------------------------------------------------------------------------------------
# loss


def episode_masks(filled: jax.Array, terminated: jax.Array) -> jax.Array:
    """mask_t = filled_t · Π_{t'<t}(1 − terminated_t'). bool[..., T] x2 -> f32[..., T]."""
    term = terminated.astype(jnp.float32)
    alive_before = jnp.cumprod(1.0 - term, axis=-1)
    before = jnp.concatenate([jnp.ones_like(term[..., :1]), alive_before[..., :-1]], axis=-1)
    return filled.astype(jnp.float32) * before


def _mix(trainer: Trainer, mixer_params, qs, state, feats):
    """qs f32[T, B, N], state f32[T, B, S], feats f32[T, B, N, U] -> (q_tot, reg) f32[T, B]."""
    t, b = qs.shape[:2]
    flat = lambda x: x.reshape(t * b, *x.shape[2:])  # noqa: E731
    q_tot, aux = trainer.mixer.apply(mixer_params, flat(qs), flat(state), flat(feats))
    return q_tot.reshape(t, b), aux["attend_reg"].reshape(t, b)


def _masked_argmax(q: jax.Array, avail: jax.Array) -> jax.Array:
    """q f32[..., N, A], avail bool[..., N, A] -> i32[..., N] (targets.masked_argmax)."""
    lead = q.shape[:-2]
    flat = jax.vmap(targets.masked_argmax)(
        q.reshape(-1, *q.shape[-2:]), avail.reshape(-1, *avail.shape[-2:])
    )
    return flat.reshape(*lead, q.shape[-2])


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
    chosen = _take(q[:-1], acts)  # [T, B, N]
    selector = jax.lax.stop_gradient(q[1:]) if cfg.double_q else q_tgt[1:]
    a_next = _masked_argmax(selector, avail[1:])
    q_tot, reg = _mix(trainer, params["mixer"], chosen, state[:-1], feats[:-1])
    q_next, _ = _mix(
        trainer, target_params["mixer"], _take(q_tgt[1:], a_next), state[1:], feats[1:]
    )
    term = sw(batch.terminated).astype(jnp.float32)
    y = sw(batch.reward) + gamma * (1.0 - term) * q_next
    delta = q_tot - jax.lax.stop_gradient(y)
    mask = episode_masks(batch.filled, batch.terminated)
    delta = jnp.where(mask > 0, sw(delta), 0.0)  # padding never carries values (no NaN leaks)
    return delta, mask, jnp.where(mask > 0, sw(reg), 0.0)


def episode_priorities(delta: jax.Array, mask: jax.Array) -> jax.Array:
    """Raw PER priority per episode: Σ_t mask|δ| / sqrt(Σ_t mask). f32[B, T] x2 -> f32[B]."""
    n = jnp.sum(mask, axis=-1)
    return jnp.sum(mask * jnp.abs(delta), axis=-1) / jnp.sqrt(jnp.maximum(n, 1.0))


def sequence_loss(params, target_params, batch: Episode, weights, hp: HyperParams, trainer):
    """Weighted masked sequence loss (module docstring). weights f32[B] -> (loss, aux)."""
    cfg = trainer.cfg
    delta, mask, reg = sequence_td(trainer, params, target_params, batch, hp.gamma)
    per = jax.vmap(lambda d: losses.td_loss(d, cfg.loss, cfg.huber_delta))(delta.reshape(-1))
    per = per.reshape(delta.shape)
    denom = jnp.maximum(jnp.sum(mask), 1.0)
    td = jnp.sum(weights[:, None] * mask * per) / denom
    reg_term = hp.attend_reg_coef * jnp.sum(mask * reg) / denom
    aux = {
        "td_loss": td,
        "attend_reg": reg_term,
        "priorities": jax.lax.stop_gradient(episode_priorities(delta, mask)),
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
    a = acting.select_from_q(q, ob.avail, decide, jnp.zeros((n,), jnp.int32), epsilon, k_act)
    env_state, ob2, out = trainer.env.step(k_env, env_state, a)
    filled = ~done_before
    rec = (ob, a, jnp.where(filled, out.reward, 0.0), out.terminated & filled, filled, t == 0)
    rec = rec + (out.won & filled,)
    return (env_state, ob2, hidden, a, done_before | out.done), rec


def run_episode(trainer: Trainer, params, key: jax.Array, epsilon) -> Episode:
    """One ε-greedy episode from ``reset``, padded to T = episode_limit transitions."""
    env = trainer.env
    k_reset, k_steps = jax.random.split(key)
    env_state, ob = env.reset(k_reset)
    n, t = env.n_agents, env.episode_limit
    hidden = jnp.zeros((n, trainer.cfg.network.hidden_dim), jnp.float32)
    carry = (env_state, ob, hidden, jnp.full((n,), -1, jnp.int32), jnp.zeros((), jnp.bool_))

    def step(c, inp):
        return _episode_step(trainer, params, epsilon, c, inp)

    inputs = (jnp.arange(t), jax.random.split(k_steps, t))
    (_, last_ob, _, _, _), rec = jax.lax.scan(step, carry, inputs)
    obs_seq, acts, rew, term, filled, reset, won = rec
    cat = lambda seq, last: jnp.concatenate([seq, last[None]], axis=0)  # noqa: E731
    return Episode(
        obs=cat(obs_seq.obs, last_ob.obs),
        state=cat(obs_seq.state, last_ob.state),
        features=cat(obs_seq.features, last_ob.features),
        avail=cat(obs_seq.avail, last_ob.avail),
        actions=acts,
        reward=rew,
        terminated=term,
        filled=filled,
        reset=cat(reset, jnp.zeros((), jnp.bool_)),
        won=jnp.any(won),
    )


def collect(trainer: Trainer, params, key: jax.Array, epsilon, n_episodes: int) -> Episode:
    """``n_episodes`` episodes in parallel (vmap). -> Episode with a leading axis."""
    keys = jax.random.split(key, n_episodes)
    return jax.vmap(lambda k: run_episode(trainer, params, k, epsilon))(keys)


def evaluate(trainer: Trainer, params, key: jax.Array, n_episodes: int) -> dict[str, jax.Array]:
    """Greedy test episodes: {"win_rate", "return", "length"} f32[] (means over episodes)."""
    eps = collect(trainer, params, key, 0.0, n_episodes)
    return {
        "win_rate": jnp.mean(eps.won.astype(jnp.float32)),
        "return": jnp.mean(jnp.sum(eps.reward, axis=-1)),
        "length": jnp.mean(jnp.sum(eps.filled.astype(jnp.float32), axis=-1)),
    }


# --------------------------------------------------------------------------------------------
# learning


def _beta(trainer: Trainer, updates: jax.Array) -> jax.Array:
    r = trainer.cfg.replay
    frac = jnp.clip(updates.astype(jnp.float32) / trainer.settings.total_updates, 0.0, 1.0)
    return r.beta0 + (r.beta_final - r.beta0) * frac


def learn_step(trainer: Trainer, runner: RunnerState, key: jax.Array, hp: HyperParams):
    """Sample, one clipped optimiser step, new priorities. -> (params, opt_state, buffer, m)."""
    batch = trainer.buffer.sample(runner.buffer, key, _beta(trainer, runner.updates))
    grad_fn = jax.value_and_grad(sequence_loss, has_aux=True)
    (loss, aux), grads = grad_fn(
        runner.params, runner.target_params, batch.items, batch.weights, hp, trainer
    )
    gnorm = optax.tree.norm(grads)
    clip = jnp.minimum(1.0, hp.grad_clip / (gnorm + 1e-6))
    grads = jax.tree.map(lambda g: g * clip, grads)
    upd, opt_state = make_optimiser(trainer.cfg).update(grads, runner.opt_state, runner.params)
    params = jax.tree.map(lambda p, u: p - hp.lr * u, runner.params, upd)
    buf = trainer.buffer.set_priorities(runner.buffer, batch.indices, aux.pop("priorities"))
    return params, opt_state, buf, dict(aux, loss=loss, grad_norm=gnorm)


def _select(pred: jax.Array, new, old):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)


def train_iteration(trainer: Trainer, runner: RunnerState, hp: HyperParams):
    """Collect n_envs episodes, add them, learn once (when a batch fits), maybe copy target."""
    s = trainer.settings
    key, k_col, k_learn = jax.random.split(runner.key, 3)
    eps = acting.linear_epsilon(
        runner.env_steps, s.epsilon_start, s.epsilon_end, s.epsilon_anneal_steps
    )
    episodes = collect(trainer, runner.params, k_col, eps, s.n_envs)
    buf = trainer.buffer.add(runner.buffer, episodes)
    n_steps = jnp.sum(episodes.filled.astype(jnp.int32))
    runner = runner.replace(buffer=buf, key=key, env_steps=runner.env_steps + n_steps)
    ready = buf.size >= trainer.cfg.replay.batch_size
    params, opt_state, buf2, m = learn_step(trainer, runner, k_learn, hp)
    new = (params, opt_state, buf2)
    params, opt_state, buf2 = _select(ready, new, (runner.params, runner.opt_state, buf))
    ep_before, ep_after = runner.episodes, runner.episodes + s.n_envs
    due = ready & (ep_after // hp.target_period > ep_before // hp.target_period)
    target = _select(due, params, runner.target_params)
    runner = runner.replace(
        params=params,
        opt_state=opt_state,
        buffer=buf2,
        target_params=target,
        episodes=ep_after,
        updates=runner.updates + ready.astype(jnp.int32),
    )
    metrics = dict(m, epsilon=eps, train_win=jnp.mean(episodes.won.astype(jnp.float32)))
    return runner, jax.tree.map(lambda x: jnp.where(ready, x, jnp.nan), metrics)


def train_chunk(trainer: Trainer, runner: RunnerState, n_iters: int, hp: HyperParams | None = None):
    """``n_iters`` iterations under ``lax.scan``. -> (runner, metrics averaged over the chunk).

    ``hp`` defaults to ``HyperParams.from_config``; ``target_period`` counts EPISODES here
    (PyMARL2's ``target_update_interval: 200`` episodes).
    """
    hp = HyperParams.from_config(trainer.cfg) if hp is None else hp

    def body(r, _):
        return train_iteration(trainer, r, hp)

    runner, ms = jax.lax.scan(body, runner, None, length=n_iters)
    return runner, jax.tree.map(jnp.nanmean, ms)


_LOGGED = ("loss", "td_abs_mean", "grad_norm", "train_win", "epsilon")


def train_until(trainer: Trainer, runner: RunnerState, target_steps, hp: HyperParams | None = None):
    """Iterate until ``runner.env_steps >= target_steps`` (traced: no recompiling per chunk).

    Under ``vmap`` over seeds every seed stops at its own first iteration past the target (the
    batched while loop freezes finished seeds). -> (runner, metrics: means over the learning
    iterations of this call, NaN when none learned).
    """
    hp = HyperParams.from_config(trainer.cfg) if hp is None else hp
    zeros = {k: jnp.zeros((), jnp.float32) for k in _LOGGED}

    def cond(c):
        return c[0].env_steps < target_steps

    def body(c):
        r, sums, count = c
        r, m = train_iteration(trainer, r, hp)
        ok = ~jnp.isnan(m["loss"])
        sums = {k: sums[k] + jnp.where(ok, m[k], 0.0) for k in _LOGGED}
        return r, sums, count + ok.astype(jnp.float32)

    runner, sums, count = jax.lax.while_loop(cond, body, (runner, zeros, jnp.zeros(())))
    return runner, {k: sums[k] / jnp.where(count > 0, count, jnp.nan) for k in _LOGGED}


def train_and_evaluate(trainer: Trainer, runner: RunnerState, target_steps, n_test: int):
    """``train_until`` then a greedy test on ``n_test`` episodes, in one program.

    -> (runner, {**train metrics, "test_win_rate", "test_return", "test_length"}).
    """
    runner, m = train_until(trainer, runner, target_steps)
    key, k_test = jax.random.split(runner.key)
    test = evaluate(trainer, runner.params, k_test, n_test)
    m.update({f"test_{k}": v for k, v in test.items()})
    return runner.replace(key=key), m
