"""Can the Q-map network represent the value of an action that the shaped reward pays for?

    python -m scripts.qmap_probe [--scenario 1L-SmallEmpty] [--steps 6000] [--episodes 12]
                                    [--target progress|pick]

Collects local maps of robot 0 under the random policy, draws one random action (channel, row,
col) per map and regresses the network's Q at that action (the only output a TD update touches)
on the receptacle-distance progress of the target pixel: y = ch2[row, col] - ch2[centre], the
quantity the lifting robots' shaped reward (+2 per metre of progress) is a multiple of. Prints
the held-out correlation for the dueling and the plain head. A correlation near 1 means the
network's pixel outputs can follow the observation closely enough for the shaped reward; a
failure to learn delivery must then come from the data or the TD dynamics, not the architecture.

``--target pick`` asks for the sharper, pixel-precise part instead: channel-1 (lift) actions,
half of them aimed at a visible free-cube pixel, regressed on 1 at a cube pixel and 0 elsewhere.
The network works on a 4x coarser grid and rebuilds full resolution with a pixel-shuffle head,
so this checks that it can still single out the one pixel a lift must hit.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import optax

import gridworld
from gridworld import constants as C
from gridworld import policies
from qrainbow_jax.networks import QMapNet

OVERHEAD_CHANNEL = 0
RECEPTACLE_CHANNEL = 2


def collect_maps(env, key: jax.Array, episodes: int, steps: int) -> np.ndarray:
    """f32[episodes·steps, S, S, C]: robot 0's local map before each random macro-step."""
    params = env.default_params

    def run(k):
        obs, state = env.reset(k, params)

        def body(carry, kk):
            obs, state = carry
            k_act, k_env = jax.random.split(kk)
            act = policies.random_policy(k_act, obs, state, env)
            obs2, state2, *_ = env.step(k_env, state, act, params)
            return (obs2, state2), obs.local[0]

        return jax.lax.scan(body, (obs, state), jax.random.split(k, steps))[1]

    maps = jax.jit(jax.vmap(run))(jax.random.split(key, episodes))
    return np.asarray(maps).reshape(-1, *maps.shape[-3:])


TARGETS = ("progress", "pick")


def progress_targets(maps: np.ndarray, key: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """Uniform random actions and the receptacle-distance progress of their pixel."""
    n, size = maps.shape[0], maps.shape[1]
    actions = np.asarray(jax.random.randint(key, (n,), 0, 2 * size * size))
    row, col = (actions % (size * size)) // size, actions % size
    dist = maps[..., RECEPTACLE_CHANNEL]
    centre = size // 2
    return actions, dist[np.arange(n), row, col] - dist[:, centre, centre]


def pick_targets(maps: np.ndarray, key: jax.Array) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Channel-1 actions, half of them on a visible free-cube pixel, with target 1 there and 0
    elsewhere: the pixel-precise affordance a lifting robot must find. Returns (actions,
    targets) for the maps with a visible cube and bool[len(maps)] saying which those are."""
    size = maps.shape[1]
    cube = np.isclose(maps[..., OVERHEAD_CHANNEL], C.CUBE / 8.0).reshape(len(maps), -1)
    maps_kept = cube.any(axis=1)
    cube = cube[maps_kept]
    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**30)))
    on_cube = rng.random(len(cube)) < 0.5
    pixel = np.where(
        on_cube,
        [rng.choice(np.flatnonzero(c)) for c in cube],
        rng.integers(0, size * size, len(cube)),
    )
    targets = cube[np.arange(len(cube)), pixel].astype(np.float32)
    return size * size + pixel, targets, maps_kept


def fit(maps, actions, targets, train, dueling: bool, steps: int, key: jax.Array) -> float:
    """Held-out correlation of Q(map, action) with the target after ``steps`` Adam steps."""
    n_channels = 2
    net = QMapNet(n_channels, dueling=dueling)
    params = net.init(key, maps[:2])
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)

    def loss(p, o, a, y):
        q, _ = net.apply(p, o)
        return jnp.mean((q[jnp.arange(a.shape[0]), a] - y) ** 2)

    @jax.jit
    def step(p, s, o, a, y):
        grads = jax.grad(loss)(p, o, a, y)
        updates, s = opt.update(grads, s, p)
        return optax.apply_updates(p, updates), s

    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**30)))
    train_idx = np.flatnonzero(train)
    for _ in range(steps):
        b = rng.choice(train_idx, 64)
        params, opt_state = step(params, opt_state, maps[b], actions[b], targets[b])
    test = ~train
    q, _ = net.apply(params, maps[test])
    q_taken = np.asarray(q)[np.arange(test.sum()), actions[test]]
    return float(np.corrcoef(q_taken, targets[test])[0, 1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m scripts.qmap_probe", description=__doc__)
    ap.add_argument("--scenario", default="1L-SmallEmpty")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--steps-per-episode", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=6000, help="Adam steps (batch 64)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", choices=TARGETS, default="progress")
    args = ap.parse_args(argv)
    env = gridworld.make(args.scenario)
    k_data, k_act, k_net = jax.random.split(jax.random.key(args.seed), 3)
    maps = collect_maps(env, k_data, args.episodes, args.steps_per_episode)
    if args.target == "progress":
        actions, targets = progress_targets(maps, k_act)
    else:
        actions, targets, kept = pick_targets(maps, k_act)
        maps = maps[kept]
    n = maps.shape[0]
    train = np.arange(n) < int(0.8 * n)
    print(f"{args.scenario}: {n} maps, target std {targets.std():.4f}")
    for dueling in (True, False):
        corr = fit(maps, actions, targets, train, dueling, args.steps, k_net)
        print(f"dueling={dueling}: held-out correlation {corr:.3f} after {args.steps} steps")


if __name__ == "__main__":
    main()
