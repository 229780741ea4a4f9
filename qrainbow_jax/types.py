"""The Mac-JERT record (docs/architecture.md §2, docs/algorithm.md §7.1): one per decision point.

Shapes are per record; replay adds a leading batch axis ``B`` and, for n-step targets, a window
axis ``[B, n, ...]`` (record j and the n−1 records after it, in time order).
"""

from __future__ import annotations

import jax
from flax import struct


@struct.dataclass
class MacTransition:
    """One joint macro-transition j covering primitive steps [t_j, t_{j+1}).

    Attributes:
      obs: [N, *obs_shape] held macro-observations of all agents at t_j.
      state: [*state_shape] global state s_j (only the mixer sees it).
      act: i32[N] macro-action m_j[i] each agent executes during transition j.
      decide: bool[N] agent i re-planned at t_j.
      rc: f32[] Σ_{k<dur} γ^k r_{t_j+k} (the plain sum in ``per_decision`` mode).
      dur: i32[] primitive steps t_{j+1} − t_j ≥ 1.
      terminal: bool[] no bootstrap (termination, or any episode end when
        ``bootstrap_on_truncation=False``).
      done_next: bool[N] agent i's macro-action ended at t_{j+1} (all True at an episode end).
      avail_next: bool[N, A] available actions at t_{j+1} (only read for ``done_next`` agents).
      next_obs: [N, *obs_shape] observations at t_{j+1} (held for undone agents).
      next_state: [*state_shape] s_{j+1}.
      mask: f32[] or bool[] 1 for a real record, 0 for padding (contributes nothing).
      next_act: optional i32[N] the macro-action each agent still runs at t_{j+1}, in the frame
        of ``next_obs`` (only read for undone agents); ``None`` means ``act``.
      rc_agents: optional f32[N] per-agent accumulated rewards (IQL with ``iql_reward="agent"``).
      agent_features: optional [N, U] mixer key features at t_j (SMAC: own-unit state slices);
        ``None`` means the agent network's stop-gradient features are used.
      next_agent_features: optional [N, U] the same at t_{j+1}.
    """

    obs: jax.Array
    state: jax.Array
    act: jax.Array
    decide: jax.Array
    rc: jax.Array
    dur: jax.Array
    terminal: jax.Array
    done_next: jax.Array
    avail_next: jax.Array
    next_obs: jax.Array
    next_state: jax.Array
    mask: jax.Array | None = None
    next_act: jax.Array | None = None
    rc_agents: jax.Array | None = None
    agent_features: jax.Array | None = None
    next_agent_features: jax.Array | None = None
