"""The Qrainbow learner: one update step for every mixer and switch (docs/algorithm.md §4–§8).

Public API
----------
``HyperParams`` (flax.struct): traced scalars lr, gamma, attend_reg_coef, target_period, tau,
    grad_clip. ``HyperParams.from_config(cfg)``; stack several with ``stack_hyperparams`` and
    ``jax.vmap`` the update over them.
``LearnerState`` (flax.struct): params {"agents", "mixer"}, target_params, opt_state, step; the
    static ``spec`` (config + modules) rides along as a non-pytree field.
``init_learner(key, cfg, team_networks, mixer, example_batch) -> LearnerState``
``update(learner_state, batch, weights, key, hparams) -> (learner_state, metrics, td_abs)``
    jittable, vmappable over seeds and over ``HyperParams``. ``td_abs`` f32[B] is |δ| per joint
    item (the per-item quantile loss for ``distributional="qr"``); raw PER priorities are
    ``losses.priorities(td_abs, mask, eps)``.
``loss_fn(params, target_params, batch, weights, keys, hparams, spec) -> (loss, aux)``

Module contracts
----------------
``team_networks``: a ``qrainbow_jax.team.TeamNetworks`` (per-type params, padded actions), or
any flax module with ``apply(params, obs[N, ...], deterministic=...) -> (q f32[N, A(, K)],
features f32[N, F])`` (QMapNet, MLPAgent shared by the team). Feed-forward agents only. With
``cfg.noisy`` the update draws noise (one draw for the online net, used for Q(τ, m) and the
argmax at τ', an independent one for the target net).
``mixer``: a flax module, ``apply(params, qs[B, N(, K)], state[B, ...], agent_features[B, N, U])
-> (q_tot f32[B(, K)], aux)``; ``aux`` may hold the unscaled attention regulariser under
"attend_reg". With ``cfg.mixer.kind == "none"`` the mixer is not called (IQL: per-agent loss).

Batch layout: a :class:`~qrainbow_jax.types.MacTransition` with leading axis B, or [B, n] for
``multistep="nstep"`` or ``"macro"`` (record j and the n−1 records after it; ``mask`` marks
records that belong to record j's episode).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from qrainbow_jax import losses, targets
from qrainbow_jax.config import LearnerConfig
from qrainbow_jax.types import MacTransition

NOISE_RNG = "noise"


@struct.dataclass
class HyperParams:
    """Settings the update reads as traced scalars (vmappable)."""

    lr: jax.Array
    gamma: jax.Array
    attend_reg_coef: jax.Array
    target_period: jax.Array
    tau: jax.Array
    grad_clip: jax.Array

    @classmethod
    def from_config(cls, cfg: LearnerConfig, **overrides: float) -> HyperParams:
        values = {
            "lr": cfg.lr,
            "gamma": cfg.gamma,
            "attend_reg_coef": cfg.mixer.attend_reg_coef,
            "target_period": cfg.target_period,
            "tau": cfg.tau,
            "grad_clip": cfg.grad_clip,
        }
        unknown = set(overrides) - set(values)
        if unknown:
            raise ValueError(
                f"unknown HyperParams fields {sorted(unknown)}; fields: {list(values)}"
            )
        values.update(overrides)
        return cls(
            **{
                k: jnp.asarray(v, jnp.int32 if k == "target_period" else jnp.float32)
                for k, v in values.items()
            }
        )


def stack_hyperparams(*hps: HyperParams) -> HyperParams:
    """Stack settings on a leading axis for ``jax.vmap(update, in_axes=(..., 0))``."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *hps)


@dataclasses.dataclass(frozen=True)
class LearnerSpec:
    """Static part of the learner: config and modules (hashable, never traced)."""

    cfg: LearnerConfig
    team_networks: Any  # TeamNetworks or a flax module (see module docstring)
    mixer: nn.Module | None
    # the same networks for the passes that take no gradient (None: team_networks)
    forward_networks: Any = None


@struct.dataclass
class LearnerState:
    params: Any  # {"agents": ..., "mixer": ...}
    target_params: Any
    opt_state: Any
    step: jax.Array  # i32[] updates done
    spec: LearnerSpec = struct.field(pytree_node=False)


def make_optimiser(cfg: LearnerConfig) -> optax.GradientTransformation:
    """Direction-only optimiser; the update scales by −lr itself (lr is traced).

    Gradients are clipped before this (torch ``clip_grad_norm_`` order), and weight decay is
    added to the clipped gradient as torch's SGD/Adam ``weight_decay`` does.
    """
    parts = []
    if cfg.weight_decay > 0:
        parts.append(optax.add_decayed_weights(cfg.weight_decay))
    if cfg.optimiser == "sgd":
        if cfg.momentum > 0:
            parts.append(optax.trace(decay=cfg.momentum, nesterov=False))
    else:
        parts.append(optax.scale_by_adam(eps=cfg.adam_eps))
    return optax.chain(*parts) if parts else optax.identity()


def _is_mixed(cfg: LearnerConfig) -> bool:
    return cfg.mixer.kind != "none"


def init_learner(
    key: jax.Array,
    cfg: LearnerConfig,
    team_networks: Any,
    mixer: nn.Module | None,
    example_batch: MacTransition,
    forward_networks: Any = None,
) -> LearnerState:
    """Fresh online params, a bit-identical target copy, optimiser state and step 0.

    Runs under ``jit`` (eager flax init is slow); vmap it over keys for several seeds.
    ``forward_networks``: ``team_networks`` with other convolutions for the passes that take
    no gradient (``LearnerSpec.forward_networks``; see ``train.forward_networks``).
    """
    if _is_mixed(cfg) and mixer is None:
        raise ValueError(f"mixer.kind={cfg.mixer.kind!r} needs a mixer module, got None")
    spec = LearnerSpec(cfg, team_networks, mixer if _is_mixed(cfg) else None, forward_networks)
    params, target, opt_state = _init_arrays(key, example_batch, spec)
    return LearnerState(params, target, opt_state, jnp.zeros((), jnp.int32), spec)


@partial(jax.jit, static_argnums=2)
def _init_arrays(key: jax.Array, example_batch: MacTransition, spec: LearnerSpec):
    cfg = spec.cfg
    k_agents, k_mixer = jax.random.split(key)
    ex = example_batch
    if cfg.windowed:
        ex = jax.tree.map(lambda x: x[:, 0], ex)
    obs0 = ex.obs[0]
    agent_params = team_init(spec.team_networks, k_agents, obs0)
    q, feats, _ = team_forward(spec.team_networks, agent_params, obs0, None)
    params = {"agents": agent_params, "mixer": {}}
    if _is_mixed(cfg):
        q_sel = q[:, 0]
        keys = feats if ex.agent_features is None else ex.agent_features[0]
        params["mixer"] = spec.mixer.init(k_mixer, q_sel[None], ex.state[:1], keys[None])
    target = jax.tree.map(jnp.copy, params)
    opt_state = make_optimiser(cfg).init(params)
    return params, target, opt_state


# --------------------------------------------------------------------------------------------
# forward helpers


def team_init(team_networks: Any, key: jax.Array, obs: jax.Array) -> Any:
    """Agent params from one team's obs [N, ...] (TeamNetworks or a plain flax module)."""
    if hasattr(team_networks, "agent_types"):  # qrainbow_jax.team.TeamNetworks
        return team_networks.init(key, obs)
    return team_networks.init(key, obs, deterministic=True)


def team_forward(
    team_networks: Any, agent_params: Any, obs: jax.Array, noise_key: jax.Array | None
) -> tuple[jax.Array, jax.Array, jax.Array | None]:
    """One team: obs [N, ...] -> (q [N, A(, K)], features [N, F], action_mask [N, A] or None).

    ``noise_key=None`` is the deterministic (μ-only) forward. TeamNetworks splits the key into
    per-agent noise itself; a plain flax module gets one draw for the team.
    """
    deterministic = noise_key is None
    if hasattr(team_networks, "agent_types"):
        out = team_networks.apply(agent_params, obs, key=noise_key, deterministic=deterministic)
        return out.q, out.features, out.action_mask
    rngs = None if deterministic else {NOISE_RNG: noise_key}
    q, f = team_networks.apply(agent_params, obs, deterministic=deterministic, rngs=rngs)
    return q, f, None


def agent_q(
    spec: LearnerSpec,
    agent_params: Any,
    obs: jax.Array,
    noise_key: jax.Array | None,
    no_grad: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Per-agent Q for a batch. obs [B, N, ...] -> (q [B, N, A(, K)], features [B, N, F]).

    With ``cfg.noisy`` and a key, one noise draw is shared by the whole batch. ``no_grad``:
    the pass is never differentiated, so it may use ``spec.forward_networks``.
    """
    key = noise_key if spec.cfg.noisy else None
    use_forward = no_grad and spec.forward_networks is not None
    nets = spec.forward_networks if use_forward else spec.team_networks

    def one(o):
        q, f, _ = team_forward(nets, agent_params, o, key)
        return q, f

    return jax.vmap(one)(obs)


def mix(
    spec: LearnerSpec, mixer_params: Any, qs: jax.Array, state: jax.Array, keys: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Q_tot per item and the per-item unscaled attention regulariser.

    qs [B, N(, K)], state [B, ...], keys [B, N, U] -> (q_tot [B(, K)], reg [B]).
    """
    q_tot, aux = spec.mixer.apply(mixer_params, qs, state, keys)
    reg = aux.get("attend_reg") if isinstance(aux, dict) else None
    if reg is None:
        reg = jnp.zeros(qs.shape[:1], jnp.float32)
    return q_tot, jnp.broadcast_to(reg, qs.shape[:1])


def build_mixer(
    cfg: LearnerConfig,
    n_agents: int,
    state_kind: str = "vector",
    state_embed_dim: int | None = None,
):
    """``mixers.make_mixer`` with the dimensions of ``cfg.mixer`` (None for ``kind="none"``)."""
    from qrainbow_jax.mixers import make_mixer

    m = cfg.mixer
    if m.kind == "none":
        return None
    return make_mixer(
        m.kind,
        n_agents=n_agents,
        state_kind=state_kind,
        state_embed_dim=state_embed_dim,
        embed_dim=m.embed_dim,
        hypernet_dim=m.hypernet_embed,
        n_heads=m.n_heads,
        weighted_head=m.weighted_head,
        state_bias=m.state_bias,
        head_init=m.head_init,
    )


def _take(q: jax.Array, a: jax.Array) -> jax.Array:
    """q [B, N, A(, K)], a i32[B, N] -> [B, N(, K)]."""
    idx = a.reshape(*a.shape, *([1] * (q.ndim - 2)))
    return jnp.take_along_axis(q, idx, axis=2, mode="clip")[:, :, 0]


def _means(q: jax.Array, cfg: LearnerConfig) -> jax.Array:
    return jnp.mean(q, axis=-1) if cfg.distributional == "qr" else q


def _split_window(batch: MacTransition, cfg: LearnerConfig, gamma: jax.Array, n_agents: int):
    """(record j, bootstrap record, G [B] or [B, N], factor [B], item mask [B])."""
    if not cfg.windowed:
        rec = batch
        mask = jnp.ones(rec.rc.shape, jnp.float32) if rec.mask is None else rec.mask
        g, factor = jax.vmap(
            lambda r, d, t: targets.one_step_return(r, d, t, gamma, cfg.discount_mode)
        )(rec.rc, rec.dur, rec.terminal)
        rewards = _agent_rewards(rec, cfg, n_agents)
        if rewards is not None:  # IQL with per-agent rewards: G_i = rc_i
            g = rewards
        return rec, rec, g, factor, mask.astype(jnp.float32)

    valid = jnp.ones(batch.rc.shape, jnp.float32) if batch.mask is None else batch.mask
    if cfg.multistep == "macro":  # end each window once every agent has re-decided
        valid = jax.vmap(targets.macro_window)(batch.done_next, valid)
    rec = jax.tree.map(lambda x: x[:, 0], batch)
    ret = jax.vmap(lambda r, d, t, v: targets.nstep_return(r, d, t, v, gamma, cfg.discount_mode))
    g, factor, last = ret(batch.rc, batch.dur, batch.terminal, valid)
    rewards = _agent_rewards(batch, cfg, n_agents)  # [B, n, N] or None
    if rewards is not None:
        per_agent = jax.vmap(ret, in_axes=(2, None, None, None), out_axes=1)
        g = per_agent(rewards, batch.dur, batch.terminal, valid)[0]
    b = jnp.arange(batch.rc.shape[0])
    boot = jax.tree.map(lambda x: x[b, last], batch)
    return rec, boot, g, factor, valid[:, 0].astype(jnp.float32)


def _iql_agent_mean(x: jax.Array, rec: MacTransition, cfg: LearnerConfig) -> jax.Array:
    """f32[B, N] per-agent TD terms of IQL records -> f32[B].

    "joint": the mean over every agent. "own": the mean over the agents whose macro-action ends
    in the record (``done_next``; at least one does in every record), so that each robot
    macro-action is one transition: from the observation it decided on (held) to the one it
    decides on next, with the reward it collected on the way (``rc_agents``).
    """
    if cfg.iql_transitions == "joint":
        return x.mean(axis=1)
    w = rec.done_next.astype(jnp.float32)
    return (x * w).sum(axis=1) / jnp.maximum(w.sum(axis=1), 1.0)


def _agent_rewards(rec: MacTransition, cfg: LearnerConfig, n_agents: int) -> jax.Array | None:
    if _is_mixed(cfg) or cfg.iql_reward == "team":
        return None
    if rec.rc_agents is None:
        raise ValueError("iql_reward='agent' needs MacTransition.rc_agents")
    return rec.rc_agents


# --------------------------------------------------------------------------------------------
# loss


def loss_fn(
    params: Any,
    target_params: Any,
    batch: MacTransition,
    weights: jax.Array,
    keys: tuple[jax.Array, jax.Array],
    hparams: HyperParams,
    spec: LearnerSpec,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted TD loss + attention regulariser; aux carries td_abs and metrics.

    ``target_params`` enters only through ``stop_gradient``; differentiate w.r.t. ``params``.
    """
    cfg = spec.cfg
    key_online, key_target = keys
    target_params = jax.lax.stop_gradient(target_params)
    n_agents = batch.act.shape[-1]
    rec, boot, g, factor, mask = _split_window(batch, cfg, hparams.gamma, n_agents)
    bsz = rec.act.shape[0]
    chex.assert_shape(weights, (bsz,))

    # the same online noise draw serves Q(τ, m) and the argmax at τ'; the argmax forward is
    # outside the gradient so its backward pass is never built
    q_online, feats = agent_q(spec, params["agents"], rec.obs, key_online)
    q_next_online, _ = agent_q(
        spec, jax.lax.stop_gradient(params["agents"]), boot.next_obs, key_online, no_grad=True
    )
    q_next_target, f_next_target = agent_q(
        spec, target_params["agents"], boot.next_obs, key_target, no_grad=True
    )

    done_next = boot.done_next if cfg.async_macro else jnp.ones_like(boot.done_next)
    a_star = jax.vmap(targets.bootstrap_actions, in_axes=(0, 0, 0, 0, 0, None))(
        _means(q_next_online, cfg),
        _means(q_next_target, cfg),
        boot.avail_next,
        done_next,
        boot.act if boot.next_act is None else boot.next_act,
        cfg.double_q,
    )
    q_sel = _take(q_online, rec.act)  # [B, N(, K)]
    q_next_sel = _take(q_next_target, a_star)

    if _is_mixed(cfg):
        keys_now = (
            jax.lax.stop_gradient(feats) if rec.agent_features is None else rec.agent_features
        )
        keys_next = f_next_target if boot.next_agent_features is None else boot.next_agent_features
        pred, reg = mix(spec, params["mixer"], q_sel, rec.state, keys_now)
        nxt, _ = mix(spec, target_params["mixer"], q_next_sel, boot.next_state, keys_next)
        fac = factor[:, None] if cfg.distributional == "qr" else factor
        gg = g[:, None] if cfg.distributional == "qr" else g
        y = jax.lax.stop_gradient(gg + fac * nxt)  # [B(, K)]
        per_item, td_abs, delta = _item_losses(pred, y, cfg)
    else:  # IQL: every agent regresses its own Q_i on the (team or own) reward
        gg = g if g.ndim == 2 else jnp.broadcast_to(g[:, None], (bsz, n_agents))
        fac = factor[:, None]
        if cfg.distributional == "qr":
            gg, fac = gg[..., None], fac[..., None]
        y = jax.lax.stop_gradient(gg + fac * q_next_sel)  # [B, N(, K)]
        flat = lambda x: x.reshape(bsz * n_agents, *x.shape[2:])  # noqa: E731
        li, ai, di = _item_losses(flat(q_sel), flat(y), cfg)
        per_item, td_abs, delta = (
            _iql_agent_mean(x.reshape(bsz, n_agents), rec, cfg) for x in (li, ai, di)
        )
        pred = _means(q_sel, cfg).sum(axis=1)
        reg = jnp.zeros((bsz,), jnp.float32)

    valid = mask > 0  # padded items: zero contribution even if their data is garbage
    per_item = jnp.where(valid, per_item, 0.0)
    reg = jnp.where(valid, reg, 0.0)
    delta = jnp.where(valid, delta, 0.0)
    td = losses.weighted_mean(per_item, weights, mask)
    reg_mean = losses.weighted_mean(reg, jnp.ones_like(reg), mask)
    total = td + hparams.attend_reg_coef * reg_mean
    td_abs = jnp.where(valid, td_abs, 0.0)
    m = jnp.maximum(mask.sum(), 1.0)
    aux = {
        "td_abs": jax.lax.stop_gradient(td_abs),
        "loss": total,
        "td_loss": td,
        "attend_reg": reg_mean,
        "q_taken": jnp.sum(jnp.where(valid, pred.mean(axis=-1) if pred.ndim > 1 else pred, 0.0))
        / m,
        "td_error": jnp.sum(mask * delta) / m,
        "td_abs_mean": jnp.sum(td_abs) / m,
        "target": jnp.sum(jnp.where(valid, y.reshape(bsz, -1).mean(axis=1), 0.0)) / m,
    }
    return total, aux


def _item_losses(pred: jax.Array, y: jax.Array, cfg: LearnerConfig):
    """Per-item loss, |δ| (priority) and δ for pred/y [B] or quantiles [B, K]."""
    if cfg.distributional == "qr":
        per_item = jax.vmap(losses.quantile_huber_loss)(pred, y)
        delta = jnp.mean(y, axis=-1) - jnp.mean(pred, axis=-1)
        return per_item, jax.lax.stop_gradient(per_item), delta
    delta = y - pred
    per_item = jax.vmap(lambda d: losses.td_loss(d, cfg.loss, cfg.huber_delta))(delta)
    return per_item, jnp.abs(jax.lax.stop_gradient(delta)), delta


# --------------------------------------------------------------------------------------------
# update


def update(
    learner_state: LearnerState,
    batch: MacTransition,
    weights: jax.Array,
    key: jax.Array,
    hparams: HyperParams,
) -> tuple[LearnerState, dict[str, jax.Array], jax.Array]:
    """One gradient step, then the target update when ``step % target_period == 0``.

    Args:
      learner_state: current state.
      batch: MacTransition [B, ...] (or [B, n, ...] for n-step).
      weights: f32[B] importance weights (ones for uniform replay).
      key: PRNG key (noise draws for noisy nets; unused otherwise).
      hparams: traced settings.

    Returns:
      (new state, metrics dict of f32[] scalars, td_abs f32[B]).
    """
    spec = learner_state.spec
    cfg = spec.cfg
    k_online, k_target = jax.random.split(key)
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (_, aux), grads = grad_fn(
        learner_state.params,
        learner_state.target_params,
        batch,
        weights,
        (k_online, k_target),
        hparams,
        spec,
    )
    gnorm = optax.tree.norm(grads)
    clip = jnp.minimum(1.0, hparams.grad_clip / (gnorm + 1e-6))
    grads = jax.tree.map(lambda g: g * clip, grads)
    updates, opt_state = make_optimiser(cfg).update(
        grads, learner_state.opt_state, learner_state.params
    )
    params = jax.tree.map(lambda p, u: p - hparams.lr * u, learner_state.params, updates)
    step = learner_state.step + 1
    due = (step % hparams.target_period) == 0
    tau = hparams.tau

    def blend(t, o):
        soft = tau * o + (1.0 - tau) * t
        return jnp.where(due, jnp.where(tau >= 1.0, o, soft), t)

    target = jax.tree.map(blend, learner_state.target_params, params)
    td_abs = aux.pop("td_abs")
    metrics = dict(aux, grad_norm=gnorm, target_updated=due.astype(jnp.float32))
    new_state = learner_state.replace(
        params=params, target_params=target, opt_state=opt_state, step=step
    )
    return new_state, metrics, td_abs
