"""The grid-world environment: construction (host tables), reset, step, auto-reset.

``GridWorld`` holds only static structure; every table lives in ``EnvParams`` (jnp leaves) and
is passed explicitly, so ``jax.jit(env.step)`` and ``jax.vmap`` work without baking tables in.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from gridworld import constants, dynamics, effectors, generator, observations, tables
from gridworld.types import EnvParams, EnvStatic, Observation, State


def _ks(length_m: float, res: int, lo: int = 1) -> np.ndarray:
    """i32[8] cells along each heading closest to ``length_m`` metres (at least ``lo``)."""
    return np.array(
        [max(lo, int(np.floor(length_m * res / ln + 0.5))) for ln in constants.HEADING_LENGTH],
        np.int32,
    )


def _pick_ks(ee: float, res: int) -> np.ndarray:
    """i32[8, 4] cells hit by the pick-up ray (-1 = unused slot): from the front cell (a cube
    there, reached by a final turn or a diagonal arrival, counts) to the ray's reach."""
    out = np.full((8, 4), -1, np.int32)
    front = _ks(ee, res)
    hi = (ee + constants.PICKUP_RAY + constants.CUBE_SIZE / 2) * res
    for h, ln in enumerate(constants.HEADING_LENGTH):
        ks = [k for k in range(int(front[h]), 4 * res) if k * ln <= hi][:4]
        if not ks:
            ks = [max(1, int(np.floor((ee + constants.STANDOFF_EXTRA) * res / ln + 0.5)))]
        out[h, : len(ks)] = ks
    return out


def make_static(
    robot_types: tuple[str, ...],
    shape: tuple[int, int],
    res: int,
    n_variants: int,
    n_cubes: int,
    rescue: bool,
    primitive_steps_per_cell: int,
) -> tuple[EnvStatic, list[int]]:
    """Static structure of a team; also returns the C-space radius (cells) of each class."""
    radii = sorted({int(math.floor(constants.RADIUS[t] * res)) for t in robot_types})
    groups = list(dict.fromkeys(robot_types))
    ee = [constants.END_EFFECTOR[t] for t in robot_types]
    st = EnvStatic(
        rows=shape[0],
        cols=shape[1],
        map_size=res,
        cells_per_metre=res,
        n_variants=n_variants,
        n_cubes=n_cubes,
        path_slots=int(3.2 * res) + 2,
        robot_types=tuple(robot_types),
        type_id=np.array([constants.ROBOT_TYPES.index(t) for t in robot_types], np.int32),
        group=np.array([groups.index(t) for t in robot_types], np.int32),
        cls=np.array(
            [radii.index(int(math.floor(constants.RADIUS[t] * res))) for t in robot_types]
        ),
        front_k=np.stack([_ks(e, res) for e in ee]),
        carry_k=np.stack([_ks(constants.CARRY_AHEAD, res) for _ in ee]),
        drop_k=np.stack([_ks(constants.DROP_AHEAD, res) for _ in ee]),
        pick_k=np.stack([_pick_ks(e, res) for e in ee]),
        standoff2=np.array(
            [float(np.floor((e + constants.STANDOFF_EXTRA) * res + 0.5)) ** 2 for e in ee],
            np.float32,
        ),
        collide2=float((constants.ROBOT_COLLISION_DISTANCE * res) ** 2),
        sim_per_primitive=constants.SIM_STEPS_PER_METRE / res / primitive_steps_per_cell,
        rescue=rescue,
    )
    return st, radii


def build_params(
    st: EnvStatic,
    radii: list[int],
    variants: list[tables.VariantGrids],
    gamma_primitive: float,
    robot_penalty: float = constants.ROBOT_PENALTY,
    obstacle_penalty: float = constants.OBSTACLE_PENALTY,
) -> EnvParams:
    """Host precomputation of every table (numpy/scipy), returned as jnp leaves."""
    h, w, res = st.rows, st.cols, st.cells_per_metre
    free = np.stack([[tables.configuration_space(v.obstacle, r) for v in variants] for r in radii])
    nearest = np.stack([[tables.nearest_free(f) for f in fk] for fk in free])
    dist = np.stack([[tables.all_pairs(f) for f in fk] for fk in free])
    recep = np.stack(
        [
            [
                tables.receptacle_field(
                    dist[k, i], nearest[k, i], free[k, i], v.receptacle_cell, res
                )
                for i, v in enumerate(variants)
            ]
            for k in range(len(radii))
        ]
    )
    any_free = free.any(axis=0)
    los = np.stack(
        [tables.line_of_sight(v.obstacle, any_free[i].ravel()) for i, v in enumerate(variants)]
    )
    code = np.stack(
        [
            np.where(
                v.obstacle,
                constants.OBSTACLE,
                np.where(v.receptacle, constants.RECEPTACLE, constants.FLOOR),
            )
            for v in variants
        ]
    ).astype(np.uint8)
    crop = tables.crop_offsets(st.map_size)
    flat = lambda a: jnp.asarray(a.reshape(a.shape[: a.ndim - 2] + (h * w,)))  # noqa: E731
    return EnvParams(
        static_code=flat(code),
        obstacle=flat(np.stack([v.obstacle for v in variants])),
        deliver=flat(np.stack([v.deliver for v in variants])),
        free=flat(free),
        dist=jnp.asarray(dist),
        nearest=jnp.asarray(nearest),
        recep_field=jnp.asarray(recep),
        los=jnp.asarray(los),
        robot_spawn=flat(free & np.stack([v.robot_region for v in variants])[None]),
        cube_spawn=flat(np.stack([v.cube_region for v in variants])),
        stencil=jnp.asarray(tables.camera_stencil(h, w, res)),
        crop=jnp.asarray(crop),
        inv_crop=jnp.asarray(tables.inverse_crop(crop)),
        gamma_primitive=jnp.float32(gamma_primitive),
        robot_penalty=jnp.float32(robot_penalty),
        obstacle_penalty=jnp.float32(obstacle_penalty),
    )


class GridWorld:
    """Multi-robot grid world (gymnax/JaxMARL style: pure ``reset`` / ``step``).

    Static attributes: ``n_robots``, ``robot_types``, ``map_size`` S, ``n_obs_channels`` C,
    ``n_action_channels``, ``n_actions`` A = 2*S*S, ``state_shape`` (H, W, C), ``static``.
    """

    def __init__(
        self,
        variants: list[tables.VariantGrids],
        team: tuple[str, ...],
        cells_per_metre: int,
        n_cubes: int,
        rescue: bool = False,
        gamma_primitive: float = 0.95,
        primitive_steps_per_cell: int = 1,
        name: str = "custom",
        robot_penalty: float = constants.ROBOT_PENALTY,
        obstacle_penalty: float = constants.OBSTACLE_PENALTY,
    ):
        shape = variants[0].obstacle.shape
        self.static, radii = make_static(
            tuple(team),
            shape,
            cells_per_metre,
            len(variants),
            n_cubes,
            rescue,
            primitive_steps_per_cell,
        )
        self.name = name
        self.default_params = build_params(
            self.static, radii, variants, gamma_primitive, robot_penalty, obstacle_penalty
        )
        self._inv_crop = np.asarray(self.default_params.inv_crop)
        self._observe_new_jit = jax.jit(self.observe_new)  # place(): one program, not eager ops
        self._reset_where = _make_reset_where(self)

    # ----- static structure -------------------------------------------------------------
    @property
    def n_robots(self) -> int:
        return self.static.n_robots

    @property
    def robot_types(self) -> tuple[str, ...]:
        return self.static.robot_types

    @property
    def map_size(self) -> int:
        return self.static.map_size

    @property
    def n_obs_channels(self) -> int:
        return 4 if self.static.rescue else 5

    @property
    def n_action_channels(self) -> tuple[int, ...]:
        return tuple(constants.N_ACTION_CHANNELS[t] for t in self.robot_types)

    @property
    def n_actions(self) -> int:
        return 2 * self.map_size * self.map_size

    @property
    def state_shape(self) -> tuple[int, int, int]:
        return (self.static.rows, self.static.cols, self.n_obs_channels)

    @property
    def cells_per_metre(self) -> int:
        return self.static.cells_per_metre

    @property
    def n_cubes(self) -> int:
        return self.static.n_cubes

    @property
    def sim_steps_per_primitive(self) -> float:
        return self.static.sim_per_primitive

    # ----- API ----------------------------------------------------------------------------
    def reset(self, key: jax.Array, params: EnvParams) -> tuple[Observation, State]:
        """Random episode: (obs, state); every robot decides."""
        state = generator.random_state(self.static, params, key)
        return self.observe_new(params, state)

    def observe_new(self, params: EnvParams, state: State) -> tuple[Observation, State]:
        """Write the robots' first camera views into memory and observe (after placing)."""
        state = observations.update_memory(self.static, params, state)
        return observations.observe(self.static, params, state), state

    def place(self, params: EnvParams, pos, head, cubes, variant: int = 0):
        """Hand-placed episode (tests, scripted set-ups): robots at pos [N, 2] with headings
        head [N], cubes at cells [k, 2] (k <= M; the rest absent). Returns (obs, state)."""
        m = self.static.n_cubes
        cubes = np.asarray(cubes, np.int32).reshape(-1, 2)
        cube_pos = np.zeros((m, 2), np.int32)
        cube_pos[: len(cubes)] = cubes
        status = np.where(np.arange(m) < len(cubes), constants.CUBE_FREE, constants.CUBE_DONE)
        state = generator.place_state(self.static, variant, pos, head, cube_pos, status)
        return self._observe_new_jit(params, state)

    def step(self, key: jax.Array, state: State, actions: jax.Array, params: EnvParams):
        """Store the deciding robots' actions, run primitive steps until a macro-action ends or
        the episode ends, observe, auto-reset. Returns (obs, state, reward f32[N],
        terminated bool[], truncated bool[], info).

        The reset is a ``lax.cond``: un-vmapped it is only built when the episode ends. Under
        ``vmap`` a custom batching rule (``_make_reset_where``) builds fresh episodes only for
        the envs that ended (same result as the ``lax.cond`` per env, without running the reset
        of every env at every step)."""
        k_plan, k_reset = jax.random.split(key)
        obs, state, reward, terminated, truncated, info = self.step_env(
            k_plan, state, actions, params
        )
        info["final_observation"] = obs
        obs, state = self._reset_where(terminated | truncated, k_reset, params, obs, state)
        return obs, state, reward, terminated, truncated, info

    def step_env(self, key: jax.Array, state: State, actions: jax.Array, params: EnvParams):
        """``step`` without the auto-reset (``key`` draws the throws): the returned state is the
        ended episode's when terminated | truncated; ``info`` has no ``final_observation``."""
        st = self.static
        state = dynamics.plan(st, params, state, actions, key)
        state, ended, team_r, team_rd, dur, delivered = _run_until_decision(st, params, state)
        terminated = jnp.all(state.cube_status == constants.CUBE_DONE)
        inactivity = jnp.where(delivered > 0, 0, state.inactivity)
        truncated = ~terminated & (inactivity >= constants.INACTIVITY_PER_ROBOT * st.n_robots)
        done = terminated | truncated
        ended = ended | done
        reward = jnp.where(ended, state.reward_acc, 0.0)
        state = state.replace(
            inactivity=inactivity,
            decide=ended,
            active=state.active & ~ended,
            reward_acc=jnp.where(ended, 0.0, state.reward_acc),
        )
        state = observations.update_memory(st, params, state)
        obs = observations.observe(st, params, state)
        info = self._info(state, team_r, team_rd, dur, ended)
        return obs, state, reward, terminated, truncated, info

    def step_batch(self, key, states, actions, params, n_reset=None):
        """``batched_step(self, key, states, actions, params, n_reset)``."""
        return batched_step(self, key, states, actions, params, n_reset)

    def _info(self, state: State, team_r, team_rd, dur, ended) -> dict[str, jax.Array]:
        q = jnp.float32(self.static.sim_per_primitive)
        clock_sim = state.clock_primitive_steps.astype(jnp.float32) * q
        return {
            "team_reward": team_r.astype(jnp.float32),
            "team_reward_discounted": team_rd.astype(jnp.float32),
            "duration": dur,
            "sim_steps": dur.astype(jnp.float32) * q,
            "macro_sim_steps": jnp.where(ended, state.macro_sim, 0.0),
            "clock_primitive_steps": state.clock_primitive_steps,
            "clock_sim_steps": clock_sim,
            "clock_seconds": clock_sim / constants.SIM_STEPS_PER_SECOND,
            "decisions": state.decisions,
            "cubes_delivered": state.cubes_delivered,
            "robot_collisions": state.robot_collisions,
            "obstacle_collisions": state.obstacle_collisions,
        }


_LOOP_FIELDS = (
    "pos", "head", "carrying", "cube_pos", "cube_status", "path_idx", "active", "budget",
    "macro_sim", "macro_elapsed", "hit_robot", "hit_obstacle", "reward_acc", "carry_ref",
    "clock_primitive_steps", "cubes_delivered", "robot_collisions", "obstacle_collisions",
)  # fmt: skip


def _run_until_decision(st: EnvStatic, params: EnvParams, state: State):
    """lax.while_loop of primitive steps until some macro-action ended or no cube is left.

    Only the fields that primitive steps change travel in the loop carry (the stored paths and
    the memories are loop constants). Under ``vmap`` the loop compacts the batch as envs finish
    (``_compacting_while``). Returns (state, ended bool[N], team reward f32[], discounted team
    reward f32[], duration i32[], cubes delivered i32[])."""
    cap = int(math.ceil(constants.MACRO_STEP_CAP / st.sim_per_primitive)) + 8

    def cond(c, params, state):
        s, ended, _, _, _, dur, _ = c
        left = jnp.any(s["cube_status"] != constants.CUBE_DONE)
        return ~ended.any() & left & (dur < cap)

    def body(c, params, state):
        s, _, tr, trd, g, dur, dl = c
        full, ended, r, d = effectors.primitive_step(st, params, state.replace(**s))
        s = {k: getattr(full, k) for k in _LOOP_FIELDS}
        return s, ended, tr + r, trd + g * r, g * params.gamma_primitive, dur + 1, dl + d

    f0 = jnp.float32(0.0)
    s0 = {k: getattr(state, k) for k in _LOOP_FIELDS}
    init = (
        s0,
        jnp.zeros((st.n_robots,), bool),
        f0,
        f0,
        jnp.float32(1.0),
        jnp.int32(0),
        jnp.int32(0),
    )
    s, ended, tr, trd, _, dur, dl = _compacting_while(cond, body, init, params, state)
    return state.replace(**s), ended, tr, trd, dur, dl


COMPACT_FACTOR = 8  # under vmap, the primitive loop shrinks its batch 8x at a time


def _compacting_while(cond, body, init, params, consts):
    """``lax.while_loop(lambda c: cond(c, params, consts), lambda c: body(c, params, consts),
    init)``, per env exactly.

    Batching rule (``jax.custom_batching.custom_vmap``): a plain ``vmap`` of a while_loop runs
    the body on the whole batch of B envs until the LAST env is done (macro-transitions are
    short on average and long in the tail, so most of that work is masked out). Instead, the
    batch runs while more than B/8 envs are still going; then those (at most B/8) are gathered
    into a batch of B/8 envs that runs while more than B/64 are going, and so on down to 8;
    the last level runs until every env is done. An env's carry changes only while its own
    ``cond`` holds, so each env's result is the per-env loop's."""

    def one(init, params, consts):
        return jax.lax.while_loop(
            lambda c: cond(c, params, consts), lambda c: body(c, params, consts), init
        )

    f = jax.custom_batching.custom_vmap(one)

    @f.def_vmap
    def rule(axis_size, in_batched, init, params, consts):
        args = (init, params, consts)
        if any(jax.tree.leaves(in_batched[1])):  # per-env tables: a plain vmap
            bc = [_bcast(a, b, axis_size) for a, b in zip(args, in_batched, strict=True)]
            out = jax.vmap(one)(*bc)
            return out, jax.tree.map(lambda _: True, out)
        init = _bcast(init, in_batched[0], axis_size)
        consts = _bcast(consts, in_batched[2], axis_size)
        v_cond = jax.vmap(cond, in_axes=(0, None, 0))
        v_body = jax.vmap(body, in_axes=(0, None, 0))

        def phase(carry, cst, valid, stop):
            """Step the running envs of the batch until at most ``stop`` of them run."""

            def running(c):
                return valid & v_cond(c, params, cst)

            def step(c):
                go = running(c)
                new = v_body(c, params, cst)
                return jax.tree.map(
                    lambda a, b: jnp.where(go.reshape(go.shape + (1,) * (a.ndim - 1)), a, b),
                    new,
                    c,
                )

            return jax.lax.while_loop(lambda c: running(c).sum() > stop, step, carry)

        sizes = [axis_size]
        while sizes[-1] // COMPACT_FACTOR >= COMPACT_FACTOR:
            sizes.append(sizes[-1] // COMPACT_FACTOR)
        carry = init
        for level, size in enumerate(sizes):
            stop = sizes[level + 1] if level + 1 < len(sizes) else 0
            if level == 0:
                carry = phase(carry, consts, jnp.ones((axis_size,), bool), stop)
                continue
            go = v_cond(carry, params, consts)
            idx = jnp.nonzero(go, size=size, fill_value=axis_size)[0]
            safe = jnp.minimum(idx, axis_size - 1)
            take = lambda t: jax.tree.map(lambda x: x[safe], t)  # noqa: E731,B023
            sub = phase(take(carry), take(consts), idx < axis_size, stop)
            carry = jax.tree.map(lambda a, r: a.at[idx].set(r, mode="drop"), carry, sub)  # noqa: B023
        return carry, jax.tree.map(lambda _: True, carry)

    return f(init, params, consts)


def _bcast(tree, flags, axis_size):
    """Broadcast the unbatched leaves of ``tree`` (per ``flags``) to a leading [axis_size]."""
    return jax.tree.map(
        lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))), tree, flags
    )


def _make_reset_where(env: GridWorld):
    """``reset_where(done bool[], key, params, obs, state) -> (obs, state)``: ``env.reset(key,
    params)`` when ``done``, else ``(obs, state)`` (a ``lax.cond``).

    Batching rule (``jax.custom_batching.custom_vmap``): under ``vmap`` over B envs, instead
    of the select both ``lax.cond`` branches turn into, the ended envs are reset in chunks of
    ``default_n_reset(B)`` (a ``while_loop`` that takes the first ended envs not yet reset,
    resets them with their own keys and scatters them back), so a step in which k envs end
    costs ceil(k / chunk) chunked resets instead of B resets. Each env's result is exactly
    the per-env ``lax.cond``'s."""

    def one(done, key, params, obs, state):
        return jax.lax.cond(done, lambda: env.reset(key, params), lambda: (obs, state))

    f = jax.custom_batching.custom_vmap(one)

    @f.def_vmap
    def rule(axis_size, in_batched, *args):
        def bcast(tree, flags):
            return jax.tree.map(
                lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))),
                tree,
                flags,
            )

        done, key, params, obs, state = args
        if any(jax.tree.leaves(in_batched[2])):  # per-env tables: plain vmap of the cond
            out = jax.vmap(one)(*[bcast(a, b) for a, b in zip(args, in_batched, strict=True)])
            return out, jax.tree.map(lambda _: True, out)
        done, key = bcast(done, in_batched[0]), bcast(key, in_batched[1])
        obs, state = bcast(obs, in_batched[3]), bcast(state, in_batched[4])
        chunk = min(axis_size, default_n_reset(axis_size))

        def body(carry):
            left, obs, state = carry
            idx = jnp.nonzero(left, size=chunk, fill_value=axis_size)[0]  # i32[chunk]
            safe = jnp.minimum(idx, axis_size - 1)
            obs_r, state_r = jax.vmap(env.reset, in_axes=(0, None))(key[safe], params)
            put = lambda a, r: a.at[idx].set(r, mode="drop")  # noqa: E731
            obs = jax.tree.map(put, obs, obs_r)
            state = jax.tree.map(put, state, state_r)
            return left.at[idx].set(False, mode="drop"), obs, state

        _, obs, state = jax.lax.while_loop(lambda c: c[0].any(), body, (done, obs, state))
        out = (obs, state)
        return out, jax.tree.map(lambda _: True, out)

    return f


def default_n_reset(n_envs: int) -> int:
    """Reset candidates per batched step: ceil(n_envs / 32), at least 1 (see ``batched_step``)."""
    return max(1, -(-n_envs // 32))


def batched_step(
    env: GridWorld,
    key: jax.Array,
    states: State,
    actions: jax.Array,
    params: EnvParams,
    n_reset: int | None = None,
):
    """Optimistic-reset step of a batch of B envs: ``vmap(env.step_env)`` plus only ``n_reset``
    fresh episodes (random state and first observation) per call, handed to the envs whose
    episode ended in order of their rank among the ended envs (rank r gets candidate
    r mod n_reset).

    ``key``: one key (split into the B step keys and the n_reset reset keys); ``states``: State
    with a leading [B] axis; ``actions`` i32[B, N]. Returns what ``vmap(env.step)`` returns
    (obs, states, reward f32[B, N], terminated bool[B], truncated bool[B], info with
    ``final_observation``, the pre-reset Observation [B, ...]). Each env's episode sequence is
    the same in distribution as with ``env.step``, except that when more than ``n_reset`` envs
    end in one call, some of them start the SAME fresh episode (identical initial state; they
    diverge from their first step since every env draws its own keys). With the default
    ``default_n_reset(B)`` = ceil(B/32) and episodes of hundreds of steps this is rare."""
    n_envs = actions.shape[0]
    n_reset = default_n_reset(n_envs) if n_reset is None else int(n_reset)
    k_step, k_reset = jax.random.split(key)
    step = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))
    obs, states, reward, term, trunc, info = step(
        jax.random.split(k_step, n_envs), states, actions, params
    )
    info["final_observation"] = obs
    obs_r, states_r = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(k_reset, n_reset), params
    )
    done = term | trunc
    slot = (jnp.cumsum(done.astype(jnp.int32)) - 1) % n_reset

    def assign(fresh, old):
        m = done.reshape(done.shape + (1,) * (old.ndim - 1))
        return jnp.where(m, fresh[slot], old)

    states = jax.tree.map(assign, states_r, states)
    obs = jax.tree.map(assign, obs_r, obs)
    return obs, states, reward, term, trunc, info


def cell_to_action(env: GridWorld, state: State, robot, cell_rc, channel) -> jax.Array:
    """Flat action c*S*S + i*S + j of robot ``robot`` whose pixel maps to world cell
    ``cell_rc`` (i32[..., 2]; the nearest pixel when the cell is outside the local map).
    Inverse of the egocentric action mapping; broadcasts over robot/cell/channel."""
    robot = jnp.asarray(robot)
    inv_crop = jnp.asarray(env._inv_crop)
    return observations.flat_action(
        env.map_size, inv_crop, state.pos[robot], state.head[robot], cell_rc, channel
    )
