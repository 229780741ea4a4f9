"""Initial states: key -> State (random spawn, docs/simulation.md §2.3), or hand-placed (tests)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gridworld import constants
from gridworld.types import EnvParams, EnvStatic, State

SPAWN_SEPARATION = 0.10  # metres between robot origins at reset (one robot length)


def place_state(
    st: EnvStatic,
    variant: jax.Array,
    pos: jax.Array,
    head: jax.Array,
    cube_pos: jax.Array,
    cube_status: jax.Array,
) -> State:
    """A fresh State with robots at pos i32[N, 2] / head i32[N] and cubes at cube_pos i32[M, 2]
    (status i32[M]; 2 = absent). Memory is empty and every robot decides."""
    n, m, ell = st.n_robots, st.n_cubes, st.path_slots
    zf = jnp.zeros((n,), jnp.float32)
    zi = jnp.zeros((n,), jnp.int32)
    zb = jnp.zeros((n,), bool)
    pos = jnp.asarray(pos, jnp.int32).reshape(n, 2)
    return State(
        variant=jnp.asarray(variant, jnp.int32),
        pos=pos,
        head=jnp.asarray(head, jnp.int32).reshape(n),
        carrying=jnp.full((n,), -1, jnp.int32),
        cube_pos=jnp.asarray(cube_pos, jnp.int32).reshape(m, 2),
        cube_status=jnp.asarray(cube_status, jnp.int32).reshape(m),
        path=jnp.broadcast_to(pos[:, None, :], (n, ell, 2)),
        path_cost=jnp.zeros((n, ell), jnp.int32),
        path_len=zi,
        path_idx=zi,
        path_stop=zi,
        target=pos,
        channel=zi,
        armed=zb,
        active=zb,
        budget=zf,
        macro_sim=zf,
        macro_elapsed=zf,
        hit_robot=zb,
        hit_obstacle=zb,
        reward_acc=zf,
        carry_ref=zf,
        throw_draw=jnp.zeros((n, 2), jnp.float32),
        memory=jnp.zeros((n, st.n_cells), jnp.uint8),
        decide=jnp.ones((n,), bool),
        clock_primitive_steps=jnp.int32(0),
        decisions=jnp.int32(0),
        inactivity=jnp.int32(0),
        cubes_delivered=jnp.int32(0),
        robot_collisions=jnp.int32(0),
        obstacle_collisions=jnp.int32(0),
    )


def _kth_true(mask: jax.Array, u: jax.Array) -> jax.Array:
    """i32[]: a uniformly chosen True index of mask bool[n] (u ~ U[0, 1))."""
    count = jnp.cumsum(mask.astype(jnp.int32))
    k = jnp.floor(u * count[-1]).astype(jnp.int32)
    return jnp.argmax(count > k).astype(jnp.int32)


def random_state(st: EnvStatic, params: EnvParams, key: jax.Array) -> State:
    """Random variant, robots (uniform in the spawn region, apart) and cubes (distinct cells)."""
    k_var, k_head, k_cube, *k_rob = jax.random.split(key, 4)
    variant = jax.random.randint(k_var, (), 0, st.n_variants)
    rr, cc = jnp.divmod(jnp.arange(st.n_cells), st.cols)
    sep2 = (SPAWN_SEPARATION * st.cells_per_metre) ** 2
    u = jax.random.uniform(k_rob[0], (st.n_robots,))
    cls = jnp.asarray(st.cls)
    reach2 = (1 + int(st.front_k.max())) ** 2

    def place_robot(i, c):
        taken, near_robot, pos = c
        idx = _kth_true(params.robot_spawn[cls[i], variant] & ~taken, u[i])
        r, c = idx // st.cols, idx % st.cols
        d2 = (rr - r) ** 2 + (cc - c) ** 2
        return taken | (d2 < sep2), near_robot | (d2 <= reach2), pos.at[i].set(jnp.stack([r, c]))

    z = jnp.zeros((st.n_cells,), bool)
    init = (z, z, jnp.zeros((st.n_robots, 2), jnp.int32))
    _, near_robot, pos = jax.lax.fori_loop(0, st.n_robots, place_robot, init)
    head = jax.random.randint(k_head, (st.n_robots,), 0, 8)
    ok = params.cube_spawn[variant] & ~near_robot
    score = jax.random.uniform(k_cube, (st.n_cells,)) + jnp.where(ok, 1.0, -jnp.inf)
    top, idx = jax.lax.top_k(score, st.n_cubes)
    cube_pos = jnp.stack([idx // st.cols, idx % st.cols], axis=-1)
    status = jnp.where(jnp.isfinite(top), constants.CUBE_FREE, constants.CUBE_DONE)
    return place_state(st, variant, pos, head, cube_pos, status)
