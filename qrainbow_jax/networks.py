"""Agent networks (docs/algorithm.md §2) and the mixer's state encoder. Task-agnostic (no grid).

Public API (shapes: ``...`` = any leading batch axes; K = n_quantiles when set)
-----------------------------------------------------------------------------
``QMapNet(n_action_channels=1, width=32, block=4, dueling=True, noisy=False, sigma0=0.5,
          n_quantiles=None, pixel_hidden=0)``
    ``__call__(obs: f32[..., S, S, C], deterministic=True) -> (q, features)``
    q f32[..., A] (or f32[..., A, K]) with A = n_action_channels·S·S, row-major
    a = c·S·S + i·S + j; features f32[..., width] (pooled trunk, the Qatten keys).
    S must be divisible by ``block`` = 4 (24 by default; 48 works). ``pixel_hidden`` > 0 adds
    a ``PixelPath`` (full-resolution per-pixel term of A; ``network.pixel_hidden``).
``PixelPath(n_action_channels, hidden, k=1)``
    ``__call__(obs: f32[..., S, S, C], features: f32[..., F]) -> f32[..., C_a·S·S, k]``
``MLPAgent(n_actions, hidden_dim=64, dueling=True, noisy=False, sigma0=0.5, n_quantiles=None)``
    ``__call__(x: f32[..., I], deterministic=True) -> (q f32[..., A(, K)], features f32[..., 64])``
``GRUAgent(n_actions, hidden_dim=64, ...same options...)``   (``recurrent = True``)
    ``__call__(hidden: f32[..., 64], x: f32[..., I], reset: bool[...] | None = None,
               deterministic=True) -> (new_hidden, (q, features))``
    ``reset`` zeroes the incoming hidden state first (pre-step episode-start flag).
    ``initial_hidden(batch_shape) -> f32[*batch_shape, 64]`` (zeros).
``unroll_gru(module, params, hidden, xs: f32[T, ..., I], resets: bool[T, ...], *,
             deterministic=True, noise_key=None) -> (hidden_T, (q f32[T, ..., A(, K)],
             features f32[T, ..., 64]))``: lax.scan over the leading time axis; one noise draw
    (``noise_key``) shared by all steps.
``agent_inputs(obs f32[..., O], agent_id i32[...], n_agents, last_action i32[...] | None = None,
               n_actions=None) -> f32[..., O + n_agents (+ n_actions)]``: PyMARL input builder.
``StateEncoder(kind="map"|"vector", embed_dim=64, width=32, block=4)``
    map: f32[..., H, W, C] -> f32[..., embed_dim] (4×4 patch conv stride 4 → ReLU → 3×3 conv
    stride 2 → ReLU → flatten → Dense → ReLU; any H, W ≥ 8);
    vector: f32[..., D] -> f32[..., D] (pass-through, embed_dim=None) or MLP -> f32[..., embed_dim].

Noise (``noisy=True``): only the V/A head layers are noisy; ``deterministic=False`` draws noise
from the flax rng stream 'noise' (``apply(..., rngs={'noise': key})``), once per apply call.

Sizing of ``QMapNet`` (for training on 2 CPU cores): XLA's CPU convolutions are slow at full
resolution with few channels (one 3×3 conv 5→16 at 24×24 costs about twice the whole network
below, and a bilinear ``jax.image.resize`` alone costs ~4 ms for 128 maps), so all work happens
on a 4× coarser grid and the full-resolution map is produced by a pixel-shuffle head:
    patch embed: 4×4 conv, stride 4, C → 2·32 (half trunk input, half decoder skip)
    trunk: ReLU → 3×3 conv 32→32 → ReLU → 3×3 conv 32→32 → ReLU   (S/4 × S/4, receptive field
           20×20 px); features = global average pool (32)
    decoder: ReLU(Dense 32→32 (trunk) + skip) → A = 1×1 (noisy) conv 32 → 16·C_a·K, rearranged
           depth-to-space to C_a × S × S (sub-pixel convolution, as in ESPCN)
    dueling V: MLP 32 → 32 → K on the pooled features.
Every convolution is a ``MatmulConv`` (patches + one matrix product; the same parameters as
``nn.Conv``): inside the trainer's update loop XLA:CPU computes ``nn.Conv``'s kernel gradient
15x slower than alone (``python -m scripts.conv_in_loop``: 252 vs 12 ms for 128 maps), the
matrix product's at the same speed in and out of loops (16.5 ms).
26 881 parameters (C = 5 input channels, C_a = 2), ~0.9 M multiply-adds per 24×24 map (the
reference's ResNet-18 FCN on 96×96 maps, docs/simulation.md §10: ~300× more). Timing:
``pytest -m slow -s tests/test_networks.py -k timing`` (batch 32 × 4 agents × 24×24×5, jit,
2 shared CPU cores): best of 5 × 20 calls: forward 4.3 ms, forward+backward 14.6 ms at load ≈ 3
(other jobs running); 8.9 ms / 29.6 ms at load ≈ 14.
"""

import functools
from collections.abc import Sequence
from typing import ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from qrainbow_jax.heads import MapQHead, VectorQHead
from qrainbow_jax.noisy import NOISE_RNG


def _same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """XLA's "SAME" padding (low, high) of one spatial axis."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _lax_conv(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """ "VALID" ``lax.conv_general_dilated`` of f32[..., H, W, C] maps with f32[kh, kw, C, O]."""
    lead = x.shape[:-3]
    y = jax.lax.conv_general_dilated(
        x.reshape(-1, *x.shape[-3:]),
        kernel,
        (stride, stride),
        "VALID",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    return y.reshape(*lead, *y.shape[1:])


@functools.cache
def _kernelwise_conv(stride: int):
    """``_lax_conv`` whose ``vmap`` over kernels runs one plain convolution per kernel
    (``lax.map``) instead of the grouped convolution that ``vmap`` makes of it, which XLA:CPU
    runs several times slower (``python -m scripts.conv_in_loop``). A ``vmap`` over the maps
    alone only adds a leading axis. Forward only: ``custom_vmap`` has no reverse-mode rule, so
    ``impl="xla"`` serves the passes that take no gradient."""

    @custom_vmap
    def conv(x, kernel):
        return _lax_conv(x, kernel, stride)

    @conv.def_vmap
    def _rule(axis_size, in_batched, x, kernel):
        x_batched, kernel_batched = in_batched
        if not kernel_batched:
            return conv(x, kernel), True
        if not x_batched:
            x = jnp.broadcast_to(x, (axis_size, *x.shape))
        return jax.lax.map(lambda xk: conv(*xk), (x, kernel)), True

    return conv


class MatmulConv(nn.Module):
    """A 2-D convolution written as patch extraction + one matrix product.

    Same parameters (``kernel`` f32[kh, kw, C_in, C_out], ``bias``), initialisation and outputs
    as ``nn.Conv`` with the same settings, but XLA:CPU differentiates it far faster inside
    compiled loops: there the kernel gradient of ``lax.conv_general_dilated`` runs 15-40x slower
    than on its own (``python -m scripts.conv_in_loop``), while a dot's gradient does not.

    ``impl="xla"`` computes the same function with ``lax.conv_general_dilated`` instead: faster
    for a forward pass that is never differentiated (a target network, an argmax). Under a
    ``vmap`` over parameter sets (seeds) it runs one convolution per parameter set rather than
    the grouped convolution XLA:CPU is slow at (``_kernelwise_conv``); it cannot be
    differentiated.

    ``__call__(x: f32[..., H, W, C_in]) -> f32[..., H', W', C_out]``.
    """

    features: int
    kernel_size: tuple[int, int]
    strides: int = 1
    padding: str = "SAME"  # or "VALID"
    impl: str = "matmul"  # or "xla" (see above)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        (kh, kw), s = self.kernel_size, self.strides
        h, w, c = x.shape[-3:]
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (kh, kw, c, self.features), jnp.float32
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        if self.padding == "SAME":
            pads = [(0, 0)] * (x.ndim - 3) + [
                _same_padding(h, kh, s),
                _same_padding(w, kw, s),
                (0, 0),
            ]
            x = jnp.pad(x, pads)
        elif self.padding != "VALID":
            raise ValueError(f"MatmulConv.padding must be 'SAME' or 'VALID', got {self.padding!r}")
        if self.impl == "xla":
            return _kernelwise_conv(s)(x, kernel) + bias
        if self.impl != "matmul":
            raise ValueError(f"MatmulConv.impl must be 'matmul' or 'xla', got {self.impl!r}")
        hp, wp = x.shape[-3], x.shape[-2]
        oh, ow = (hp - kh) // s + 1, (wp - kw) // s + 1
        if (kh, kw) == (s, s) and (hp, wp) == (oh * s, ow * s):  # non-overlapping patches
            lead = x.shape[:-3]
            x = x.reshape(*lead, oh, s, ow, s, c)
            x = jnp.moveaxis(x, -4, -3).reshape(*lead, oh, ow, s * s * c)
            return x @ kernel.reshape(kh * kw * c, self.features) + bias
        cols = [
            x[..., di : di + (oh - 1) * s + 1 : s, dj : dj + (ow - 1) * s + 1 : s, :]
            for di in range(kh)
            for dj in range(kw)
        ]
        patches = jnp.concatenate(cols, axis=-1)  # [..., oh, ow, kh·kw·C] in kernel order
        return patches @ kernel.reshape(kh * kw * c, self.features) + bias


class QMapNet(nn.Module):
    """Fully convolutional per-robot-type Q-map network (see module docstring)."""

    n_action_channels: int = 1
    width: int = 32
    block: int = 4
    dueling: bool = True
    noisy: bool = False
    sigma0: float = 0.5
    n_quantiles: int | None = None
    conv_impl: str = "matmul"  # MatmulConv.impl: "xla" for passes that take no gradient
    pixel_hidden: int = 0  # > 0: add the full-resolution per-pixel path (module docstring)

    @nn.compact
    def __call__(self, obs: jax.Array, deterministic: bool = True):
        """obs: f32[..., S, S, C] -> (q f32[..., C_a·S·S(, K)], features f32[..., width])."""
        s1, s2, bl, w = obs.shape[-3], obs.shape[-2], self.block, self.width
        if s1 % bl or s2 % bl:
            raise ValueError(f"QMapNet needs map sides divisible by {bl}, got {(s1, s2)}")
        conv = functools.partial(MatmulConv, impl=self.conv_impl)
        patches = conv(2 * w, (bl, bl), strides=bl, padding="VALID", name="patch")(obs)
        x, skip = patches[..., :w], patches[..., w:]  # [..., S/bl, S/bl, w] each
        x = nn.relu(x)
        x = nn.relu(conv(w, (3, 3), name="conv1")(x))
        x = nn.relu(conv(w, (3, 3), name="conv2")(x))
        features = jnp.mean(x, axis=(-3, -2))
        u = nn.relu(nn.Dense(w, name="decode")(x) + skip)
        fine = None
        if self.pixel_hidden:
            k = 1 if self.n_quantiles is None else int(self.n_quantiles)
            pixel = PixelPath(self.n_action_channels, self.pixel_hidden, k, name="pixel")
            fine = pixel(obs, features)
        head = MapQHead(
            self.n_action_channels,
            self.dueling,
            self.noisy,
            self.sigma0,
            self.n_quantiles,
            block=bl,
            name="head",
        )
        return head(u, features, deterministic, fine), features


class PixelPath(nn.Module):
    """Full-resolution per-pixel term of ``QMapNet``'s advantage map (``pixel_hidden`` > 0).

    Hidden = ReLU(W_o · obs[i, j] + W_f · features): what lies on the chosen pixel itself (a
    cube, the receptacle distance there), gated by the map's pooled context (carrying or not).
    The pixel-shuffle head alone passes all 16 pixels of a 4 × 4 cell through ``width`` coarse
    features.
    """

    n_action_channels: int
    hidden: int
    k: int = 1

    @nn.compact
    def __call__(self, obs: jax.Array, features: jax.Array) -> jax.Array:
        """obs f32[..., S, S, C], features f32[..., F] -> f32[..., C_a·S·S, k] (row-major a)."""
        c, k = self.n_action_channels, self.k
        ctx = nn.Dense(self.hidden, name="context")(features)[..., None, None, :]
        hid = nn.relu(nn.Dense(self.hidden, use_bias=False, name="obs")(obs) + ctx)
        out = nn.Dense(c * k, name="out")(hid)  # [..., S, S, C_a·k]
        lead, s1, s2 = out.shape[:-3], out.shape[-3], out.shape[-2]
        out = jnp.moveaxis(out.reshape(*lead, s1, s2, c, k), -2, -4)  # [..., C_a, S, S, k]
        return out.reshape(*lead, c * s1 * s2, k)


def _vector_head(module) -> VectorQHead:
    """The V/A head shared by MLPAgent and GRUAgent."""
    return VectorQHead(
        module.n_actions,
        module.dueling,
        module.noisy,
        module.sigma0,
        module.n_quantiles,
        name="head",
    )


class _VectorAgent(nn.Module):
    """The fields of the vector agents: actions, width and the head's switches."""

    n_actions: int
    hidden_dim: int = 64
    dueling: bool = True
    noisy: bool = False
    sigma0: float = 0.5
    n_quantiles: int | None = None


class MLPAgent(_VectorAgent):
    """Feed-forward vector agent: Dense 64 → ReLU → Dense 64 → ReLU → (dueling) head."""

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True):
        """x: f32[..., I] -> (q f32[..., A(, K)], features f32[..., hidden_dim])."""
        h = nn.relu(nn.Dense(self.hidden_dim, name="fc1")(x))
        h = nn.relu(nn.Dense(self.hidden_dim, name="fc2")(h))
        return _vector_head(self)(h, deterministic), h


class GRUAgent(_VectorAgent):
    """PyMARL RNN agent: Dense 64 → ReLU → GRUCell 64 → (dueling) head."""

    recurrent: ClassVar[bool] = True

    @nn.compact
    def __call__(
        self,
        hidden: jax.Array,
        x: jax.Array,
        reset: jax.Array | None = None,
        deterministic: bool = True,
    ):
        """hidden f32[..., H], x f32[..., I], reset bool[...] -> (hidden', (q, features))."""
        if reset is not None:
            hidden = jnp.where(reset[..., None], jnp.zeros_like(hidden), hidden)
        e = nn.relu(nn.Dense(self.hidden_dim, name="fc1")(x))
        hidden, h = nn.GRUCell(self.hidden_dim, name="gru")(hidden, e)
        return hidden, (_vector_head(self)(h, deterministic), h)

    def initial_hidden(self, batch_shape: Sequence[int] = ()) -> jax.Array:
        """Zero hidden state f32[*batch_shape, hidden_dim]."""
        return jnp.zeros((*batch_shape, self.hidden_dim), jnp.float32)


def unroll_gru(
    module: GRUAgent,
    params,
    hidden: jax.Array,
    xs: jax.Array,
    resets: jax.Array,
    *,
    deterministic: bool = True,
    noise_key: jax.Array | None = None,
):
    """Run ``module`` over time with lax.scan (see module docstring for shapes)."""
    rngs = None if deterministic else {NOISE_RNG: noise_key}

    def step(h, inp):
        x, r = inp
        return module.apply(params, h, x, r, deterministic, rngs=rngs)

    return jax.lax.scan(step, hidden, (xs, resets))


def agent_inputs(
    obs: jax.Array,
    agent_id: jax.Array,
    n_agents: int,
    last_action: jax.Array | None = None,
    n_actions: int | None = None,
) -> jax.Array:
    """[obs, one_hot(agent_id), one_hot(last_action)] (PyMARL ``obs_agent_id``/``obs_last_action``).

    obs f32[..., O], agent_id i32[...], last_action i32[...] (any negative id = none yet, all
    zeros) -> f32[..., O + n_agents (+ n_actions)].
    """
    parts = [obs, jax.nn.one_hot(agent_id, n_agents, dtype=obs.dtype)]
    if last_action is not None:
        if n_actions is None:
            raise ValueError("agent_inputs: n_actions is required with last_action")
        parts.append(jax.nn.one_hot(last_action, n_actions, dtype=obs.dtype))
    return jnp.concatenate(parts, axis=-1)


class StateEncoder(nn.Module):
    """Global-state embedding e_s(s) for the mixer (see module docstring)."""

    kind: str = "map"
    embed_dim: int | None = 64
    width: int = 32
    block: int = 4

    @nn.compact
    def __call__(self, state: jax.Array) -> jax.Array:
        """map f32[..., H, W, C] | vector f32[..., D] -> f32[..., E]."""
        if self.kind == "vector":
            if self.embed_dim is None:
                return state
            return nn.relu(nn.Dense(self.embed_dim, name="fc")(state))
        if self.kind != "map":
            raise ValueError(f"StateEncoder.kind must be 'map' or 'vector', got {self.kind!r}")
        bl = self.block
        x = MatmulConv(self.width, (bl, bl), strides=bl, padding="VALID", name="patch")(state)
        x = nn.relu(MatmulConv(self.width, (3, 3), strides=2, name="conv")(nn.relu(x)))
        x = x.reshape(*state.shape[:-3], -1)
        return nn.relu(nn.Dense(self.embed_dim or 64, name="fc")(x))
