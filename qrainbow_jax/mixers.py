"""Value-decomposition mixers behind one interface (docs/algorithm.md §3, §8.2 "qr").

Public API
----------
``make_mixer(kind, *, n_agents, state_kind="vector", state_embed_dim=None, **dims) -> Mixer``
    kind ∈ ``MIXER_KINDS`` = ("none", "vdn", "qmix", "qatten"); ``state_kind`` "vector" (state
    used as is when ``state_embed_dim`` is None, else Dense+ReLU) or "map" (``StateEncoder`` CNN,
    ``state_embed_dim`` default 64); ``dims`` are the other ``Mixer`` fields below.
``Mixer(kind, n_agents, state_encoder=None, embed_dim=32, hypernet_dim=64, bias_dim=32,
        n_heads=4, weighted_head=True, state_bias=True, stop_gradient_features=True,
        head_init="plain")``
    ``__call__(qs, state, agent_features=None, alive=None) -> (q_tot, aux)``
    * qs: f32[B, N] chosen per-agent values, or f32[B, N, K] per-agent quantiles (a batch axis
      is REQUIRED: ``qs.ndim`` 2 = expected values, 3 = quantiles).
    * state: raw global state f32[B, ...] (map [B, H, W, C] or vector [B, D]); the mixer embeds
      it with its own ``state_encoder`` (None = identity, for vector states).
    * agent_features: f32[B, N, U], Qatten keys u_i (required for "qatten"; ignored otherwise);
      ``stop_gradient`` is applied when ``stop_gradient_features`` (docs/algorithm.md §2.5).
    * alive: bool[B, N] | None: dead agents' logits → −1e9 (the Qatten authors' mask_dead; no
      learner passes it).
    * q_tot: "none" → qs unchanged (f32[B, N] or f32[B, N, K]: independent learners);
      "vdn"/"qmix"/"qatten" → f32[B] or f32[B, K].
    * aux (always): "attend_reg" f32[B] = Σ_h mean_i logit_{h,i}² on the UNSCALED logits (0 for
      non-Qatten mixers; the learner multiplies by ``attend_reg_coef`` and averages over valid
      items). Linear mixers (none, vdn, qatten) also give "weights" k_i(s) f32[B, N] and "bias"
      c(s) f32[B], so Q_tot = c + Σ_i k_i q_i (and θ_tot,k = c + Σ_i k_i θ_i,k for quantiles).
      Qatten adds "logits" f32[B, H, N], "lambdas" f32[B, H, N], "head_weights" w_h f32[B, H]
      and "entropy" f32[B, H] (per-head entropy of λ, ≤ log N).
``mix_linear(weights f32[B, N], bias f32[B], qs f32[B, N] | f32[B, N, K]) -> f32[B] | f32[B, K]``

Qatten (exact math, docs/algorithm.md §3.2; linear in the q_i, the only form, as IGM requires):
    e = e_s(s); query_h = W2_h ReLU(W1 e + b) (no bias on W2); key_{h,i} = W_k,h u_i (no bias);
    logit_{h,i} = <query_h, key_{h,i}>; λ_{h,i} = softmax_i(logit_{h,i}/√d);
    w_h = |MLP_{64}(e)| (or 1); c(s) = MLP_{32}(e) (or 0); Q_tot = c + Σ_h w_h Σ_i λ_{h,i} q_i.
    ``head_init="sum"`` starts the last bias of the w_h MLP at N/H (instead of 0), so that
    Σ_i k_i ≈ N and Q_tot ≈ c + Σ_i q_i at init, as in VDN. With the zero bias ("plain") w_h
    starts at the scale of the state embedding: about 0.02 for the grid world's CNN-embedded
    state maps, where the agents then barely enter Q_tot and c(s) fits the TD targets instead.
QMIX (PyMARL2 nmix): w1 = |MLP_64(e) → N·32|, b1 = Dense_32(e), hidden = ELU(qᵀ w1 + b1),
    w2 = |MLP_64(e) → 32|, b2 = MLP_32(e) → 1, Q_tot = hidden·w2 + b2. Quantiles are rejected.
    Hypernetwork kernels start uniform in ±1/√fan_in (``QMIX_KERNEL_INIT``).
"""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from qrainbow_jax.networks import StateEncoder

MIXER_KINDS = ("none", "vdn", "qmix", "qatten")
_LINEAR_KINDS = ("none", "vdn", "qatten")


def mix_linear(weights: jax.Array, bias: jax.Array, qs: jax.Array) -> jax.Array:
    """c + Σ_i k_i q_i, per quantile index when qs is f32[B, N, K]."""
    if qs.ndim == 3:
        return bias[:, None] + jnp.einsum("bn,bnk->bk", weights, qs)
    return bias + jnp.einsum("bn,bn->b", weights, qs)


def _mlp(
    x: jax.Array,
    hidden: int,
    out: int,
    name: str,
    out_bias: float = 0.0,
    kernel_init: nn.initializers.Initializer = nn.linear.default_kernel_init,
) -> jax.Array:
    """Dense(hidden) → ReLU → Dense(out), the last bias initialised to ``out_bias`` (called
    inside a compact method)."""
    h = nn.relu(nn.Dense(hidden, kernel_init=kernel_init, name=f"{name}_0")(x))
    init = nn.initializers.constant(out_bias)
    return nn.Dense(out, kernel_init=kernel_init, bias_init=init, name=f"{name}_1")(h)


_HEAD_INIT = nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,))
# QMIX's hypernetwork kernels: U(±1/√fan_in), PyTorch's nn.Linear default that PyMARL2's QMIX
# trains with; a third of lecun_normal's variance per layer, so about a ninth of the gain
# Σ_i ∂Q_tot/∂q_i through the two two-layer hypernetworks (docs/architecture.md §4)
QMIX_KERNEL_INIT = nn.initializers.variance_scaling(1 / 3, "fan_in", "uniform")


class Mixer(nn.Module):
    """One module for every mixer kind (see module docstring)."""

    kind: str
    n_agents: int
    state_encoder: nn.Module | None = None
    embed_dim: int = 32
    hypernet_dim: int = 64
    bias_dim: int = 32
    n_heads: int = 4
    weighted_head: bool = True
    state_bias: bool = True
    stop_gradient_features: bool = True
    head_init: str = "plain"

    @nn.compact
    def __call__(self, qs, state, agent_features=None, alive=None):
        """(qs [B, N(, K)], state [B, ...], features [B, N, U]) -> (q_tot, aux)."""
        if self.kind not in MIXER_KINDS:
            raise ValueError(f"mixer kind {self.kind!r} not in {MIXER_KINDS}")
        if self.head_init not in ("sum", "plain"):
            raise ValueError(f"mixer head_init {self.head_init!r} not in ('sum', 'plain')")
        if qs.ndim not in (2, 3) or qs.shape[1] != self.n_agents:
            raise ValueError(f"mixer qs must be [B, {self.n_agents}(, K)], got {qs.shape}")
        b = qs.shape[0]
        aux = {"attend_reg": jnp.zeros((b,), jnp.float32)}
        if self.kind == "none":
            aux.update(weights=jnp.ones((b, self.n_agents)), bias=jnp.zeros((b,)))
            return qs, aux
        if self.kind == "vdn":
            aux.update(weights=jnp.ones((b, self.n_agents)), bias=jnp.zeros((b,)))
            return mix_linear(aux["weights"], aux["bias"], qs), aux
        e = state if self.state_encoder is None else self.state_encoder(state)
        e = e.reshape(b, -1)
        if self.kind == "qmix":
            return self._qmix(qs, e), aux
        if agent_features is None:
            raise ValueError("the qatten mixer needs agent_features f32[B, N, U]")
        aux.update(self._qatten_weights(e, agent_features, alive))
        return mix_linear(aux["weights"], aux["bias"], qs), aux

    def _qmix(self, qs: jax.Array, e: jax.Array) -> jax.Array:
        """Monotonic QMIX on expected values: f32[B, N] -> f32[B]."""
        if qs.ndim == 3:
            raise ValueError(
                "qmix is nonlinear in Q_i and cannot mix quantiles; use distributional='qr' with"
                " mixer 'vdn' or 'qatten'"
            )
        n, m, init = self.n_agents, self.embed_dim, QMIX_KERNEL_INIT
        w1 = jnp.abs(_mlp(e, self.hypernet_dim, n * m, "hyper_w1", kernel_init=init))
        b1 = nn.Dense(m, kernel_init=init, name="hyper_b1")(e)
        hidden = nn.elu(jnp.einsum("bn,bnm->bm", qs, w1.reshape(-1, n, m)) + b1)
        w2 = jnp.abs(_mlp(e, self.hypernet_dim, m, "hyper_w2", kernel_init=init))
        b2 = _mlp(e, self.bias_dim, 1, "hyper_b2", kernel_init=init)[:, 0]
        return jnp.sum(hidden * w2, axis=-1) + b2

    def _qatten_weights(self, e, feats, alive):
        """Qatten's k_i(s), c(s) and attention diagnostics (docs/algorithm.md §3.2)."""
        h, d = self.n_heads, self.embed_dim
        if self.stop_gradient_features:
            feats = jax.lax.stop_gradient(feats)
        qh = nn.relu(nn.Dense(h * self.hypernet_dim, name="query_0")(e))
        qh = qh.reshape(-1, h, self.hypernet_dim)
        w_q = self.param("query_1", _HEAD_INIT, (h, self.hypernet_dim, d))
        w_k = self.param("key", _HEAD_INIT, (h, feats.shape[-1], d))
        # logit_{h,i} = <query_h, key_{h,i}> = u_i · (W_k,h W_q,hᵀ h_h): one [B, H·E] x
        # [H·E, H·U] matmul (block-diagonal over heads) instead of three head-batched einsums
        # through a [B, H, N, d] key tensor, which XLA:CPU runs through large transposes
        # (the same value up to float rounding; measured on 3200 SMAX states: forward 39 -> 11 ms,
        # gradient 113 -> 45 ms)
        w_qk = jax.scipy.linalg.block_diag(*jnp.einsum("hed,hud->heu", w_q, w_k))
        qk = (qh.reshape(qh.shape[0], -1) @ w_qk).reshape(-1, h, feats.shape[-1])
        logits = jnp.sum(qk[:, :, None, :] * feats[:, None, :, :], axis=-1)  # unscaled
        scaled = logits / math.sqrt(d)
        if alive is not None:
            scaled = jnp.where(alive[:, None, :], scaled, -1e9)
        lam = jax.nn.softmax(scaled, axis=-1)
        if self.weighted_head:
            start = self.n_agents / h if self.head_init == "sum" else 0.0
            w_h = jnp.abs(_mlp(e, self.hypernet_dim, h, "head_w", start))
        else:
            w_h = jnp.ones((e.shape[0], h), jnp.float32)
        c = _mlp(e, self.bias_dim, 1, "state_bias")[:, 0] if self.state_bias else 0.0
        c = c * jnp.ones((e.shape[0],), jnp.float32)
        entropy = -jnp.sum(lam * jnp.log(jnp.clip(lam, 1e-30)), axis=-1)
        return dict(
            weights=jnp.einsum("bh,bhn->bn", w_h, lam),
            bias=c,
            logits=logits,
            lambdas=lam,
            head_weights=w_h,
            entropy=entropy,
            attend_reg=jnp.sum(jnp.mean(logits**2, axis=-1), axis=-1),
        )


def make_mixer(
    kind: str,
    *,
    n_agents: int,
    state_kind: str = "vector",
    state_embed_dim: int | None = None,
    **dims,
) -> Mixer:
    """Build a ``Mixer`` with its own state encoder (see module docstring)."""
    if kind not in MIXER_KINDS:
        raise ValueError(f"mixer kind {kind!r} not in {MIXER_KINDS}")
    if state_kind not in ("vector", "map"):
        raise ValueError(f"state_kind {state_kind!r} not in ('vector', 'map')")
    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    encoder = None
    if state_kind == "map":
        encoder = StateEncoder("map", state_embed_dim or 64)
    elif state_embed_dim is not None:
        encoder = StateEncoder("vector", state_embed_dim)
    return Mixer(kind, n_agents, encoder, **dims)
