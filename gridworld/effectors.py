"""End of a macro-action (final turn, end effectors), deliveries, shaped rewards, and the
primitive step that composes them with the motion of ``dynamics``.

Rewards follow docs/simulation.md §8; every reward event is added to ``State.reward_acc`` of the
robot that earns it and to the primitive step's team reward. Shapes: N robots, M cubes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gridworld import constants, dynamics
from gridworld.types import EnvParams, EnvStatic, State


def _first_free(st, params, state, cells, slot_ok, ignore):
    """(found bool[N], cell i32[N, 2]): per robot, the first of cells i32[N, K, 2] that is in
    the room, no obstacle, and holds no free cube other than cube ``ignore`` i32[N]."""
    cubes = dynamics.free_cube_at(state, cells) & (jnp.arange(st.n_cubes) != ignore[:, None, None])
    ok = slot_ok & ~dynamics.blocked_cell(st, params, state.variant, cells) & ~cubes.any(axis=-1)
    first = jnp.argmax(ok, axis=1)
    return ok.any(axis=1), jnp.take_along_axis(cells, first[:, None, None], axis=1)[:, 0]


def _drop_cells(st, state):
    """(cells i32[N, K, 2], slot_ok bool[N, K]): from DROP_AHEAD back towards the robot."""
    kmax = int(st.drop_k.max())
    ks = jnp.arange(kmax, 0, -1)
    cells = state.pos[:, None, :] + ks[None, :, None] * dynamics.DELTAS[state.head][:, None, :]
    dk = jnp.asarray(st.drop_k)[jnp.arange(st.n_robots), state.head]
    return cells, ks[None, :] <= dk[:, None]


def _throw_cells(st, state):
    """(cells i32[N, K, 2], slot_ok bool[N, K]): the pre-drawn landing point behind each robot,
    then points walking back towards it."""
    th = state.head.astype(jnp.float32) * (jnp.pi / 4)
    back, lat = state.throw_draw[:, 0], state.throw_draw[:, 1]
    dx = -back * jnp.cos(th) - lat * jnp.sin(th)
    dy = -back * jnp.sin(th) + lat * jnp.cos(th)
    off = jnp.stack([-dy, dx], axis=-1) * st.cells_per_metre  # [N, 2] (rows, cols)
    k = max(2, int(round(0.45 * st.cells_per_metre)))
    t = jnp.linspace(1.0, 1.0 / k, k)
    cells = jnp.floor(state.pos[:, None, :] + 0.5 + t[None, :, None] * off[:, None, :])
    return cells.astype(jnp.int32), jnp.ones((st.n_robots, k), bool)


def _fields(st, params, state, rc):
    """f32[N] receptacle distance of cells rc i32[N, 2] in each robot's own C-space."""
    return params.recep_field[jnp.asarray(st.cls), state.variant, dynamics.flat(st, rc)]


def end_effectors(st, params, state, normal, drop_now, fire, pick):
    """Lift / carry credit / drop / throw / rescue for every robot at once (a cube wanted by
    two robots goes to the lower index). Returns (state, reward f32[N], delivered i32[])."""
    n, m = st.n_robots, st.n_cubes
    tid = jnp.asarray(st.type_id)
    earlier = jnp.tril(jnp.ones((n, n), bool), -1)
    fire = fire & ~jnp.any(earlier & fire[None, :] & (pick[None, :] == pick[:, None]), axis=1)
    carried = state.carrying
    carrying = carried >= 0
    held = jnp.maximum(carried, 0)
    now = _fields(st, params, state, state.cube_pos[held])
    credit = (tid == constants.LIFTING) & carrying & normal
    rew = jnp.where(credit, constants.PARTIAL_SCALE * (state.carry_ref - now), 0.0)
    ref = jnp.where(credit, now, state.carry_ref)
    types = set(st.type_id.tolist())  # static: skip the searches of absent robot types
    no_cell = (jnp.zeros((n,), bool), state.pos)
    found_d, drop_cell = no_cell
    if constants.LIFTING in types:
        found_d, drop_cell = _first_free(st, params, state, *_drop_cells(st, state), held)
    drop = (tid == constants.LIFTING) & carrying & drop_now & found_d
    lift = (tid == constants.LIFTING) & ~carrying & fire
    lift_cell = state.pos + dynamics.step_delta(
        st, jnp.asarray(st.carry_k)[jnp.arange(n), state.head], state.head
    )
    found_t, land = no_cell
    if constants.THROWING in types:
        found_t, land = _first_free(st, params, state, *_throw_cells(st, state), pick)
    throw = (tid == constants.THROWING) & fire & found_t
    rescue = (tid == constants.RESCUE) & fire
    cell = jnp.where(drop[:, None], drop_cell, jnp.where(lift[:, None], lift_cell, land))
    lands = params.deliver[state.variant, dynamics.flat(st, cell)]
    status = jnp.where(
        lift, constants.CUBE_CARRIED, jnp.where(lands, constants.CUBE_DONE, constants.CUBE_FREE)
    )
    status = jnp.where(rescue, constants.CUBE_DONE, status)
    target = jnp.where(drop, carried, jnp.where(lift | throw | rescue, pick, m))
    moves = drop | lift | throw
    cube_pos = state.cube_pos.at[jnp.where(moves, target, m)].set(cell, mode="drop")
    cube_status = state.cube_status.at[target].set(status, mode="drop")
    before = _fields(st, params, state, state.cube_pos[pick])
    rew = rew + jnp.where(
        drop, jnp.where(lands, constants.SUCCESS_REWARD, -constants.POINTLESS_DROP_PENALTY), 0
    )
    rew = rew + jnp.where(
        throw, constants.PARTIAL_SCALE * (before - _fields(st, params, state, land)), 0
    )
    rew = rew + jnp.where((throw & lands) | rescue, constants.SUCCESS_REWARD, 0.0)
    ref = jnp.where(lift, _fields(st, params, state, lift_cell), ref)
    delivered = ((drop | throw) & lands) | rescue
    state = state.replace(
        cube_pos=cube_pos,
        cube_status=cube_status,
        carrying=jnp.where(drop, -1, jnp.where(lift, pick, carried)),
        carry_ref=ref,
    )
    return state, rew.astype(jnp.float32), delivered.sum(dtype=jnp.int32)


def finish_robots(st, params, state, hit_rob, hit_obs, blocked):
    """Final turn towards the target, end effectors, step cap; returns (state, ended bool[N],
    reward increments f32[N], cubes delivered i32[])."""
    tid = jnp.asarray(st.type_id)
    act = state.active
    arrived = act & (state.path_idx >= state.path_stop) & ~hit_rob & ~hit_obs & ~blocked
    face = dynamics.heading_towards(state.pos, state.target, state.head)
    has, cube = dynamics.pickable(st, state, state.pos, face)
    lifter_full = (tid == constants.LIFTING) & (state.carrying >= 0)
    ch1 = state.channel == 1
    fire = arrived & ch1 & state.armed & has & (tid != constants.PUSHING) & ~lifter_full
    ee = jnp.where(lifter_full & ch1, constants.DROP_STEPS, 0.0)
    ee = ee + jnp.where((tid == constants.THROWING) & fire, constants.THROW_STEPS, 0.0)
    cost = dynamics.TURN_COST[state.head, face] + constants.SETTLE_STEPS + ee
    done = arrived & (state.budget >= cost)
    capped = act & ~done & ~hit_rob & ~hit_obs & ~blocked
    capped = capped & (state.macro_elapsed >= constants.MACRO_STEP_CAP)
    state = state.replace(
        head=jnp.where(done, face, state.head),
        budget=state.budget - jnp.where(done, cost, 0.0),
        macro_sim=state.macro_sim + jnp.where(done, cost, 0.0),
    )
    state = dynamics.sync_carried(st, state)
    normal = done | blocked | capped
    drop_now = (done | blocked) & ch1
    state, rew, delivered = end_effectors(st, params, state, normal, drop_now, fire & done, cube)
    return state, normal | hit_rob | hit_obs, rew, delivered


def _push_progress(st, params, before: State, after: State) -> jax.Array:
    """f32[N]: shaped progress of pushed cubes, credited to the nearest robot if it pushes."""
    if constants.PUSHING not in set(st.type_id.tolist()):  # static: nobody is credited
        return jnp.zeros((st.n_robots,), jnp.float32)
    tid = jnp.asarray(st.type_id)
    moved = jnp.any(after.cube_pos != before.cube_pos, axis=-1)
    moved = moved & (before.cube_status == constants.CUBE_FREE)
    d2 = jnp.sum((after.cube_pos[:, None] - after.pos[None]) ** 2, axis=-1)  # [M, N]
    near = jnp.argmin(d2, axis=1)
    cls = jnp.asarray(st.cls)[near]
    f_old = params.recep_field[cls, before.variant, dynamics.flat(st, before.cube_pos)]
    f_new = params.recep_field[cls, before.variant, dynamics.flat(st, after.cube_pos)]
    gain = jnp.where(
        moved & (tid[near] == constants.PUSHING), constants.PARTIAL_SCALE * (f_old - f_new), 0.0
    )
    return jax.ops.segment_sum(gain, near, num_segments=st.n_robots)


def _deliver_free(st, params, state: State):
    """Free cubes on receptacle cells are delivered; +1 to the nearest robot if it pushes.

    Returns (state, reward increments f32[N], cubes delivered i32[])."""
    tid = jnp.asarray(st.type_id)
    inrec = (state.cube_status == constants.CUBE_FREE) & params.deliver[
        state.variant, dynamics.flat(st, state.cube_pos)
    ]
    d2 = jnp.sum((state.cube_pos[:, None] - state.pos[None]) ** 2, axis=-1)
    near = jnp.argmin(d2, axis=1)
    gain = jnp.where(inrec & (tid[near] == constants.PUSHING), constants.SUCCESS_REWARD, 0.0)
    status = jnp.where(inrec, constants.CUBE_DONE, state.cube_status)
    rew = jax.ops.segment_sum(gain, near, num_segments=st.n_robots)
    return state.replace(cube_status=status), rew, inrec.sum(dtype=jnp.int32)


def primitive_step(st: EnvStatic, params: EnvParams, state: State):
    """One primitive step of every robot.

    Returns (state, ended bool[N] macro-actions that ended, team reward f32[], delivered i32[]).
    """
    state, moved, hit_rob, hit_obs, blocked = dynamics.move_robots(st, params, state)
    pushed = dynamics.push_cubes(st, params, state, moved)
    rew = _push_progress(st, params, state, pushed)
    state, ended, rew_ee, deliv_ee = finish_robots(st, params, pushed, hit_rob, hit_obs, blocked)
    state, rew_in, deliv_in = _deliver_free(st, params, state)
    rew = rew + rew_ee + rew_in
    rew = rew - params.robot_penalty * hit_rob - params.obstacle_penalty * hit_obs
    state = state.replace(
        reward_acc=state.reward_acc + rew,
        active=state.active & ~ended,
        hit_robot=state.hit_robot | hit_rob,
        hit_obstacle=state.hit_obstacle | hit_obs,
        clock_primitive_steps=state.clock_primitive_steps + 1,
        cubes_delivered=state.cubes_delivered + deliv_ee + deliv_in,
        robot_collisions=state.robot_collisions + hit_rob.sum(dtype=jnp.int32),
        obstacle_collisions=state.obstacle_collisions + hit_obs.sum(dtype=jnp.int32),
    )
    return state, ended, rew.sum(), deliv_ee + deliv_in
