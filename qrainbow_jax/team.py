"""Heterogeneous teams: one network and parameter set per robot TYPE (docs/algorithm.md §2.4).

Public API
----------
``TeamNetworks(agent_types: tuple[int, ...], modules: tuple[nn.Module, ...])``
    ``agent_types[i]`` = type index of agent i; ``modules[t]`` = the network of type t (QMapNet,
    MLPAgent or GRUAgent; all recurrent or none; equal feature sizes F and hidden sizes).
    ``init(key, obs: [N, ...], hidden: f32[N, H] | None = None) -> params``
        tuple with one flax param dict per type, shared by that type's agents.
    ``apply(params, obs: [N, ...], *, hidden=None, reset: bool[N] | None = None, key=None,
            deterministic=True) -> TeamOutput``
        q f32[N, A_max] (or f32[N, A_max, K]); actions a type does not have are filled with
        ``PAD_Q`` (−1e9) so no argmax picks them; action_mask bool[N, A_max] marks the real ones;
        features f32[N, F]; hidden f32[N, H] (new state) or None for feed-forward modules.
        ``key`` (needed iff ``deterministic=False``) is split into one noise key per agent, so
        agents sharing parameters still get different noise.
    ``initial_hidden(batch_shape=()) -> f32[*batch_shape, N, H]`` (recurrent modules only).
    ``n_actions(params, obs_shape) -> tuple[int, ...]`` action count per type.

Single-example functions: ``jax.vmap(team.apply, in_axes=(None, 0, ...))`` adds a batch axis;
everything is jittable (type grouping uses static indices only).
"""

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from qrainbow_jax.noisy import NOISE_RNG

PAD_Q = -1e9


class TeamOutput(NamedTuple):
    """Outputs of ``TeamNetworks.apply`` for one team (shapes in the module docstring)."""

    q: jax.Array
    features: jax.Array
    action_mask: jax.Array
    hidden: jax.Array | None


def _pad_actions(q: jax.Array, a_max: int) -> jax.Array:
    """Pad axis 1 of q f32[n, A(, K)] to a_max with PAD_Q."""
    pad = [(0, 0)] * q.ndim
    pad[1] = (0, a_max - q.shape[1])
    return jnp.pad(q, pad, constant_values=PAD_Q)


@dataclasses.dataclass(frozen=True)
class TeamNetworks:
    """Per-type agent networks for a (possibly heterogeneous) team (see module docstring)."""

    agent_types: tuple[int, ...]
    modules: tuple[nn.Module, ...]

    def __post_init__(self):
        types = set(self.agent_types)
        if types != set(range(len(self.modules))):
            raise ValueError(
                f"agent_types {self.agent_types} must use every type 0..{len(self.modules) - 1}"
            )
        rec = {self._recurrent(m) for m in self.modules}
        if len(rec) != 1:
            raise ValueError("TeamNetworks: modules must be all recurrent or all feed-forward")

    def with_conv_impl(self, impl: str) -> "TeamNetworks":
        """The same networks (same parameters) with ``conv_impl=impl`` where a module has it."""
        modules = tuple(
            m.clone(conv_impl=impl) if hasattr(m, "conv_impl") else m for m in self.modules
        )
        return dataclasses.replace(self, modules=modules)

    @staticmethod
    def _recurrent(module: nn.Module) -> bool:
        return bool(getattr(module, "recurrent", False))

    @property
    def recurrent(self) -> bool:
        """Whether the agent modules carry a hidden state."""
        return self._recurrent(self.modules[0])

    @property
    def n_agents(self) -> int:
        return len(self.agent_types)

    def indices(self, t: int) -> np.ndarray:
        """Static indices of the agents of type t, i32[n_t]."""
        return np.array([i for i, ty in enumerate(self.agent_types) if ty == t], np.int32)

    def initial_hidden(self, batch_shape=()) -> jax.Array:
        """Zero hidden state f32[*batch_shape, N, H]."""
        return self.modules[0].initial_hidden((*batch_shape, self.n_agents))

    def _call(self, t, params, obs, hidden, reset, deterministic, key):
        """Apply type t's module to ONE agent; returns (hidden', q, features)."""
        module, rngs = self.modules[t], None
        if not deterministic:
            rngs = {NOISE_RNG: key}
        if self.recurrent:
            h, (q, f) = module.apply(params, hidden, obs, reset, deterministic, rngs=rngs)
            return h, q, f
        q, f = module.apply(params, obs, deterministic, rngs=rngs)
        return None, q, f

    def init(self, key: jax.Array, obs: jax.Array, hidden: jax.Array | None = None):
        """One parameter set per type, from agent obs [N, ...]. Returns a tuple of param dicts."""
        keys = jax.random.split(key, len(self.modules))
        params = []
        for t, module in enumerate(self.modules):
            i = int(self.indices(t)[0])
            if self.recurrent:
                h = module.initial_hidden(()) if hidden is None else hidden[i]
                params.append(module.init(keys[t], h, obs[i]))
            else:
                params.append(module.init(keys[t], obs[i]))
        return tuple(params)

    def n_actions(self, params, obs_shape) -> tuple[int, ...]:
        """Action count of each type, for per-agent obs of shape ``obs_shape`` (no N axis)."""
        obs = jax.ShapeDtypeStruct(tuple(obs_shape), jnp.float32)
        hid = self.modules[0].initial_hidden(()) if self.recurrent else None
        return tuple(
            jax.eval_shape(
                lambda p, o, t=t: self._call(t, p, o, hid, None, True, None)[1], params[t], obs
            ).shape[0]
            for t in range(len(self.modules))
        )

    def apply(
        self,
        params,
        obs: jax.Array,
        *,
        hidden: jax.Array | None = None,
        reset: jax.Array | None = None,
        key: jax.Array | None = None,
        deterministic: bool = True,
    ) -> TeamOutput:
        """Q values of all N agents of one team (see module docstring)."""
        if not deterministic and key is None:
            raise ValueError("TeamNetworks.apply: deterministic=False needs a noise key")
        if self.recurrent and hidden is None:
            raise ValueError("TeamNetworks.apply: recurrent modules need `hidden`")
        n = self.n_agents
        keys = jax.random.split(key, n) if key is not None else jnp.zeros((n,), jnp.uint32)
        hid = hidden if hidden is not None else jnp.zeros((n,), jnp.float32)
        rst = reset if reset is not None else jnp.zeros((n,), bool)
        blocks = []
        for t in range(len(self.modules)):
            idx = self.indices(t)
            fn = lambda o, h, r, k, t=t: self._call(  # noqa: E731
                t, params[t], o, h, r, deterministic, k
            )
            if not deterministic:  # one noise draw per agent
                fn = jax.vmap(fn)
            # deterministic: the modules broadcast over the leading agent axis themselves
            blocks.append(fn(obs[idx], hid[idx], rst[idx], keys[idx]))
        return self._assemble(blocks)

    def _assemble(self, blocks) -> TeamOutput:
        """Pad per-type outputs to A_max and put agents back in their original order."""
        a_max = max(q.shape[1] for _, q, _ in blocks)
        feat_sizes = {f.shape[-1] for _, _, f in blocks}
        if len(feat_sizes) != 1:
            raise ValueError(f"TeamNetworks: all types need one feature size, got {feat_sizes}")
        order = np.concatenate([self.indices(t) for t in range(len(self.modules))])
        inv = np.argsort(order)
        q = jnp.concatenate([_pad_actions(q, a_max) for _, q, _ in blocks])[inv]
        mask = np.concatenate(
            [
                np.broadcast_to(np.arange(a_max) < q.shape[1], (q.shape[0], a_max))
                for _, q, _ in blocks
            ]
        )[inv]
        feats = jnp.concatenate([f for _, _, f in blocks])[inv]
        hidden = None
        if self.recurrent:
            hidden = jnp.concatenate([h for h, _, _ in blocks])[inv]
        return TeamOutput(q, feats, jnp.asarray(mask), hidden)
