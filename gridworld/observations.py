"""Observations: per-robot persistent memory (mist), egocentric local maps, global state map.

Everything is built once per env step with gathers from the precomputed tables; nothing here
runs inside the primitive-step loop. Shapes: N robots, n = H*W cells, S local map size.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gridworld import constants, dynamics
from gridworld.types import EnvParams, EnvStatic, Observation, State

DIST_SCALE = 0.25  # distance channels hold 0.25 * metres (docs/simulation.md §7)


def true_codes(st: EnvStatic, params: EnvParams, state: State) -> jax.Array:
    """u8[n] the layout's codes with free cubes drawn (what a camera would see)."""
    code = params.static_code[state.variant]
    idx = jnp.where(
        state.cube_status == constants.CUBE_FREE, dynamics.flat(st, state.cube_pos), st.n_cells
    )
    return code.at[idx].set(jnp.uint8(constants.CUBE), mode="drop")


def visible(st: EnvStatic, params: EnvParams, state: State) -> jax.Array:
    """bool[N, n] cells each robot's camera sees now (trapezoid and wall occlusion)."""

    def one(pos, head):
        win = jax.lax.dynamic_slice(
            params.stencil[head], (st.rows - 1 - pos[0], st.cols - 1 - pos[1]), (st.rows, st.cols)
        )
        bits = params.los[state.variant, dynamics.flat(st, pos)]
        los = ((bits[:, None] >> jnp.arange(8, dtype=jnp.uint8)) & 1).reshape(-1)
        return win.reshape(-1) & (los[: st.n_cells] > 0)

    return jax.vmap(one)(state.pos, state.head)


def update_memory(st: EnvStatic, params: EnvParams, state: State) -> State:
    """Every robot writes what its camera sees into its persistent memory."""
    seen = visible(st, params, state)
    code = true_codes(st, params, state)
    return state.replace(memory=jnp.where(seen, code[None, :], state.memory))


def _body_cells(st: EnvStatic, state: State) -> tuple[jax.Array, jax.Array]:
    """(cells i32[N, K+1, 2], valid bool[N, K+1]): origin and the cells ahead up to the front."""
    kmax = int(st.front_k.max())
    ks = jnp.arange(kmax + 1)
    front = jnp.asarray(st.front_k)[jnp.arange(st.n_robots), state.head]
    cells = state.pos[:, None, :] + ks[None, :, None] * dynamics.DELTAS[state.head][:, None, :]
    return cells, (ks[None, :] <= front[:, None]) & dynamics.in_room(st, cells)


def robot_layers(st: EnvStatic, state: State) -> tuple[jax.Array, jax.Array]:
    """(code u8[n] robot group codes, value f32[n] robot map) of all robots at true poses."""
    cells, ok = _body_cells(st, state)
    idx = jnp.where(ok, dynamics.flat(st, cells), st.n_cells)
    group = jnp.asarray(st.group, jnp.uint8) + jnp.uint8(constants.ROBOT0)
    code = (
        jnp.zeros((st.n_cells,), jnp.uint8)
        .at[idx]
        .set(jnp.broadcast_to(group[:, None], idx.shape), mode="drop")
    )
    empty_lifter = (jnp.asarray(st.type_id) == constants.LIFTING) & (state.carrying < 0)
    val = jnp.where(empty_lifter, 0.5, 1.0).astype(jnp.float32)
    value = (
        jnp.zeros((st.n_cells,), jnp.float32)
        .at[idx]
        .max(jnp.broadcast_to(val[:, None], idx.shape), mode="drop")
    )
    carried = state.cube_status == constants.CUBE_CARRIED
    cidx = jnp.where(carried, dynamics.flat(st, state.cube_pos), st.n_cells)
    value = value.at[cidx].max(1.0, mode="drop")
    return code, value


def intention_ramps(st: EnvStatic, state: State) -> jax.Array:
    """f32[N, n] each active robot's remaining path, clip(1 - s, 0, 1) with s metres along it."""
    k = jnp.arange(st.path_slots)[None, :]
    start = jnp.take_along_axis(state.path_cost, state.path_idx[:, None], axis=1)
    s = (state.path_cost - start) / (constants.COST_STRAIGHT * st.cells_per_metre)
    val = jnp.clip(1.0 - s, 0.0, 1.0)
    ok = state.active[:, None] & (k >= state.path_idx[:, None]) & (k <= state.path_len[:, None])
    idx = jnp.where(ok, dynamics.flat(st, state.path), st.n_cells)

    def one(i, v):
        return jnp.zeros((st.n_cells,), jnp.float32).at[i].max(v, mode="drop")

    return jax.vmap(one)(idx, val.astype(jnp.float32))


def _self_distance(st: EnvStatic, params: EnvParams, state: State) -> jax.Array:
    """f32[N, n] shortest-path metres from each robot (unreachable: each row's maximum)."""
    cls = jnp.asarray(st.cls)
    src = params.nearest[cls, state.variant, dynamics.flat(st, state.pos)]
    row = params.dist[cls, state.variant, src].astype(jnp.float32)
    ok = row < constants.UNREACHABLE
    metres = row / (constants.COST_STRAIGHT * st.cells_per_metre)
    top = jnp.max(jnp.where(ok, metres, 0.0), axis=1, keepdims=True)
    return jnp.where(ok, metres, top)


def _others_max(ramps: jax.Array) -> jax.Array:
    """f32[N, n] per robot the maximum of the OTHER robots' rows of ramps f32[N, n] (>= 0),
    as the larger of an exclusive prefix and suffix running maximum (no [N, N, n] array)."""
    zero = jnp.zeros_like(ramps[:1])
    pre = jnp.concatenate([zero, jax.lax.cummax(ramps, axis=0)[:-1]], axis=0)
    suf = jnp.concatenate([jax.lax.cummax(ramps, axis=0, reverse=True)[1:], zero], axis=0)
    return jnp.maximum(pre, suf)


def local_maps(st, params, state, robot_code, robot_value, self_dist, ramps) -> jax.Array:
    """f32[N, S, S, C] egocentric robot-up crops of every robot's channels.

    The channels are stacked per robot in world frame, channel-major ([N, C, n]; reductions
    over pixels are several times faster on contiguous rows on CPU), then cropped with one
    gather at the clipped cells; pixels outside the room get each channel's "outside" value."""
    n, s = st.n_robots, st.map_size
    code = jnp.where(robot_code[None] > 0, robot_code[None], state.memory)
    chans = [code.astype(jnp.float32) / 8.0, jnp.broadcast_to(robot_value, (n, st.n_cells))]
    outside = [constants.OBSTACLE / 8.0, 0.0]
    if not st.rescue:
        chans.append(params.recep_field[jnp.asarray(st.cls), state.variant])
        outside.append(-1.0)
    chans += [self_dist, _others_max(ramps)]
    outside += [-1.0, 0.0]
    world = jnp.stack(chans, axis=1)  # [N, C, n]
    cells = (state.pos[:, None, None, :] + params.crop[state.head]).reshape(n, s * s, 2)
    inside = dynamics.in_room(st, cells)[:, None, :]  # [N, 1, S*S]
    crop = jnp.take_along_axis(world, dynamics.flat(st, cells)[:, None, :], axis=2)  # [N, C, S*S]
    crop = jnp.where(inside, crop, jnp.array(outside, jnp.float32)[:, None])
    # Barriers: without them XLA:CPU fuses the gather into every consumer below (the two
    # reductions and the output), running it three times (2.5x the time of the whole crop).
    crop = jax.lax.optimization_barrier(crop)
    first, last = 2, len(chans) - 1
    dist = crop[:, first:last]
    top = jnp.max(dist, axis=2, keepdims=True)
    low = jnp.min(jnp.where(dist < 0, top, dist), axis=2, keepdims=True)
    top, low = jax.lax.optimization_barrier((top, low))
    dist = DIST_SCALE * (jnp.where(dist < 0, top, dist) - low)
    crop = jnp.concatenate([crop[:, :first], dist, crop[:, last:]], axis=1)
    return jnp.moveaxis(crop, 1, 2).reshape(n, s, s, len(chans))


def global_map(st, params, state, robot_code, robot_value, self_dist, ramps) -> jax.Array:
    """f32[H, W, C] the whole room, true content, same channel meanings (no mist)."""
    code = true_codes(st, params, state)
    over = jnp.where(robot_code > 0, robot_code, code).astype(jnp.float32) / 8.0
    chans = [over, robot_value]
    if not st.rescue:
        recep = params.recep_field[int(st.cls[0]), state.variant]
        chans.append(DIST_SCALE * (recep - recep.min()))
    sd = self_dist.min(axis=0)
    chans.append(DIST_SCALE * (sd - sd.min()))
    chans.append(ramps.max(axis=0))
    return jnp.stack(chans, axis=-1).reshape(st.rows, st.cols, len(chans))


def action_mask(st: EnvStatic) -> jax.Array:
    """bool[N, A] channel 1 is illegal for pushing robots."""
    s2 = st.map_size * st.map_size
    chans = jnp.asarray([constants.N_ACTION_CHANNELS[t] for t in st.robot_types])
    return jnp.arange(2 * s2)[None, :] < (chans[:, None] * s2)


def flat_action(s: int, inv_crop: jax.Array, pos, head, cell, channel) -> jax.Array:
    """i32[...] flat action ``channel*S*S + pixel`` whose pixel, for a robot at ``pos``
    (i32[..., 2]) facing ``head``, is nearest to world ``cell`` (i32[..., 2]; the nearest edge
    pixel when the cell lies outside the S x S local map). Broadcasts over leading axes."""
    rel = jnp.clip(jnp.asarray(cell) - pos, -s, s) + s
    pix = inv_crop[head, rel[..., 0], rel[..., 1]]
    return (jnp.asarray(channel) * s * s + pix).astype(jnp.int32)


def kept_actions(st: EnvStatic, params: EnvParams, state: State) -> jax.Array:
    """i32[N] each robot's running macro-action (target cell, end-effector channel) as a flat
    action of its current egocentric frame: a busy robot's action as if it were chosen now,
    which the learner bootstraps from with ``LearnerConfig.busy_obs="current"``."""
    return flat_action(
        st.map_size, params.inv_crop, state.pos, state.head, state.target, state.channel
    )


def observe(st: EnvStatic, params: EnvParams, state: State) -> Observation:
    """Observation of ``state`` (call after ``update_memory``)."""
    # computed once: without the barrier XLA:CPU fuses these gathers and scatters into each
    # of their consumers in both maps
    robot_code, robot_value, self_dist, ramps = jax.lax.optimization_barrier(
        (*robot_layers(st, state), _self_distance(st, params, state), intention_ramps(st, state))
    )
    args = (st, params, state, robot_code, robot_value, self_dist, ramps)
    return Observation(
        local=local_maps(*args),
        state=global_map(*args),
        action_mask=action_mask(st),
        decide=state.decide,
        kept_action=kept_actions(st, params, state),
    )
