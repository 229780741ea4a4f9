"""JaxMARL SMAX as plain arrays with the agents on a leading axis (the SMAC-like task, issue 6).

SMAX (``jaxmarl.environments.smax``) is JaxMARL's JAX re-implementation of SMAC: the same map
names and unit types, heuristic enemies, per-agent observations, a global world state and
available-action masks, episodes capped at 100 steps. This adapter turns its name-keyed dicts
into arrays and makes the step synchronous in Qrainbow's terms: every agent decides at every
step (``decide ≡ 1``) and every duration is 1.

Public API (N allies, A = n_enemies + 5 actions, O obs size, S world-state size, U = 10)
------------------------------------------------------------------------------------------
``MAPS``: the SMAX maps the benchmark accepts. ``make_env(map_name) -> SmaxEnv`` (static).
The grid world's signatures (``params`` is accepted and unused: SMAX has none, and
``default_params`` is None):
``SmaxEnv.reset(key, params) -> (SmaxObs, env_state)``;
``SmaxEnv.step(key, env_state, actions i32[N], params) -> (obs, env_state, reward f32[N],
terminated bool[], truncated bool[], info)`` with auto-reset (``info["final_observation"]``
is the observation the episode ended on); ``step_env`` is the same step without the reset
(the episode loop of ``sequence.py`` starts every episode from ``reset`` and masks the steps
after the end). ``info``: ``won`` bool[] (all enemies dead and an ally alive: SMAX's
won_battle rule), ``team_reward`` f32[] (the shared reward; ``reward`` is it per agent).
``SmaxObs``: obs f32[N, O], state f32[S], action_mask bool[N, A], alive bool[N], features
f32[N, U] (each ally's own rows of the world state: Qatten's keys u_i, docs/algorithm.md §2.5).

Bounded inputs. The agents' observations are SMAX's (relative positions / sight range and
movement in [-1, 1]; health, last attack and cooldown fractions, type bits in [0, 1]). The world
state is rebuilt in [0, 1] from SMAX's: per unit (allies first) health / max health, x / map width,
y / map height, weapon cooldown / that unit type's cooldown clipped to [0, 1], six type bits (all
zero for a dead unit); then each unit's team (0 ally, 1 enemy) and type id / 5. SMAX passes the
raw cooldown, which a unit that does not attack lowers by ``time_per_step`` every world tick
without bound (about -50 after 100 steps), and map-unit positions (0–32): both grow the mixer's
state terms and Qatten's logits far beyond the returns (SMAC's state is normalised too).
``terminated``: a side is wiped out; ``truncated``: the 100-step limit without a wipe-out.

Dead agents: SMAX lets a dead unit take only action 4 (stop); ``alive`` is False and its world
state rows are zero. Action layout: 0–3 move (N, E, S, W), 4 stop, 5.. attack enemy j.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

MAPS = (
    "3m",
    "2s3z",
    "25m",
    "3s5z",
    "8m",
    "5m_vs_6m",
    "10m_vs_11m",
    "27m_vs_30m",
    "3s5z_vs_3s6z",
    "3s_vs_5z",
    "6h_vs_8z",
)
UNIT_DIM = 10  # SMAX own features: health, x, y, cooldown + 6 unit-type bits


@struct.dataclass
class SmaxObs:
    """What the agents and the mixer see at one step (shapes in the module docstring)."""

    obs: jax.Array
    state: jax.Array
    action_mask: jax.Array
    alive: jax.Array
    features: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class SmaxEnv:
    """Static wrapper of one ``HeuristicEnemySMAX`` map (hashable by identity)."""

    map_name: str
    env: Any
    n_agents: int
    n_enemies: int
    n_actions: int
    obs_dim: int
    state_dim: int
    episode_limit: int
    unit_dim: int = UNIT_DIM

    @property
    def default_params(self) -> None:
        """SMAX has no environment parameters (the grid world's signatures take them)."""
        return None

    def reset(self, key: jax.Array, params: Any = None) -> tuple[SmaxObs, Any]:
        """key -> (SmaxObs at t = 0, env_state)."""
        obs, env_state = self.env.reset(key)
        return self._observe(obs, env_state), env_state

    def step_env(self, key: jax.Array, env_state: Any, actions: jax.Array, params: Any = None):
        """One synchronous step of every ally, without the auto-reset. actions i32[N] ->
        (obs', env_state', reward f32[N], terminated, truncated, info)."""
        acts = {a: actions[i] for i, a in enumerate(self.env.agents)}
        obs, env_state, rewards, _, _ = self.env.step_env(key, env_state, acts)
        reward, terminated, truncated, won = self._outcome(env_state, rewards)
        info = {"won": won, "team_reward": reward}
        n = jnp.full((self.n_agents,), reward)
        return self._observe(obs, env_state), env_state, n, terminated, truncated, info

    def step(self, key: jax.Array, env_state: Any, actions: jax.Array, params: Any = None):
        """``step_env``, then a fresh episode where this one ended (``key`` split for both)."""
        k_step, k_reset = jax.random.split(key)
        obs, env_state, reward, terminated, truncated, info = self.step_env(
            k_step, env_state, actions
        )
        info["final_observation"] = obs
        fresh_obs, fresh_state = self.reset(k_reset)
        done = terminated | truncated
        obs, env_state = jax.tree.map(
            lambda a, b: jnp.where(done, a, b), (fresh_obs, fresh_state), (obs, env_state)
        )
        return obs, env_state, reward, terminated, truncated, info

    def _observe(self, obs: dict, env_state: Any) -> SmaxObs:
        agents = self.env.agents
        o = jnp.stack([obs[a] for a in agents]).astype(jnp.float32)
        avail_d = self.env.get_avail_actions(env_state)
        action_mask = jnp.stack([avail_d[a] for a in agents]).astype(jnp.bool_)
        state = self._world_state(env_state.state)
        feats = state[: self.n_agents * self.unit_dim].reshape(self.n_agents, self.unit_dim)
        alive = env_state.state.unit_alive[: self.n_agents].astype(jnp.bool_)
        return SmaxObs(o, state, action_mask, alive, feats)

    def _world_state(self, inner: Any) -> jax.Array:
        """f32[S] SMAX's world state with every entry in [0, 1] (module docstring)."""
        env = self.env
        types = inner.unit_types
        cooldown = inner.unit_weapon_cooldowns / env.unit_type_weapon_cooldowns[types]
        units = jnp.concatenate(
            [
                (inner.unit_health / env.unit_type_health[types])[:, None],
                inner.unit_positions / jnp.array([env.map_width, env.map_height]),
                jnp.clip(cooldown, 0.0, 1.0)[:, None],
                jax.nn.one_hot(types, self.unit_dim - 4),
            ],
            axis=1,
        )
        units = jnp.where(inner.unit_alive[:, None], units, 0.0).astype(jnp.float32)
        n_types = env.unit_type_health.shape[0]
        tail = [inner.unit_teams.astype(jnp.float32), types.astype(jnp.float32) / (n_types - 1)]
        return jnp.concatenate([units.reshape(-1), *tail])

    def _outcome(self, env_state: Any, rewards: dict) -> tuple[jax.Array, ...]:
        """(team reward f32[], terminated, truncated, won) of the step that led to env_state."""
        alive = env_state.state.unit_alive
        allies_dead = jnp.all(~alive[: self.n_agents])
        enemies_dead = jnp.all(~alive[self.n_agents :])
        terminated = allies_dead | enemies_dead
        done = env_state.state.done.astype(jnp.bool_)
        truncated = done & ~terminated
        won = enemies_dead & ~allies_dead
        reward = rewards[self.env.agents[0]].astype(jnp.float32)
        return reward, terminated, truncated, won


def make_env(map_name: str, **env_kwargs: Any) -> SmaxEnv:
    """A ``SmaxEnv`` for ``map_name`` (one of ``MAPS``) with heuristic enemies.

    Raises:
      ValueError: naming the map and the allowed ones.
    """
    if map_name not in MAPS:
        raise ValueError(f"map_name={map_name!r} is not a SMAX map; allowed: {list(MAPS)}")
    HeuristicEnemySMAX, map_name_to_scenario = _import_smax()
    env = HeuristicEnemySMAX(scenario=map_name_to_scenario(map_name), **env_kwargs)
    n = env.num_agents
    return SmaxEnv(
        map_name=map_name,
        env=env,
        n_agents=n,
        n_enemies=env.num_enemies,
        n_actions=env.num_ally_actions,
        obs_dim=env.obs_size,
        state_dim=env.state_size,
        episode_limit=env.max_steps,
    )


def _import_smax() -> tuple[Any, Any]:
    """JaxMARL's SMAX classes, imported without losing the caller's ``sys.stdout``/``stderr``.

    Importing ``jaxmarl.environments`` imports its MuJoCo environments, which silence the
    import and then set ``sys.stdout``/``sys.stderr`` to ``sys.__stdout__``/``__stderr__``
    instead of what they were (a redirected or captured stream is dropped); this puts them back.
    """
    import sys

    out, err = sys.stdout, sys.stderr
    try:
        from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario
    finally:
        sys.stdout, sys.stderr = out, err
    return HeuristicEnemySMAX, map_name_to_scenario
