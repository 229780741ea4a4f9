"""How much the agents count in Qatten's Q_tot: the mixing weights k_i(s) on grid-world records.

``python -m scripts.mixer_scale [--scenario 4L-SmallEmpty] [--seeds 3]`` initialises the
``make train`` learner with each ``mixer.head_init`` ("sum", "plain") and prints, over the records
of 40 iterations of random play, the mean and std of k_i = Σ_h w_h λ_hi, of c(s) and of the
chosen per-agent Q_i. ``--run RUN_DIR`` instead loads a run's latest checkpoint and prints the
same figures on 512 records of its replay, plus the attention's entropy (log N = uniform) and
the logits' spread over agents.

Q_tot = c(s) + Σ_i k_i Q_i, so with k_i ≈ 0.02 a change of Q_i moves Q_tot fifty times less
than in VDN (k_i = 1), and the TD error is fitted by c(s) instead.

``--smax MAP[,MAP...]`` measures QMIX at initialisation on SMAX instead: over the states of 16
random-play episodes and 4 initialisations, the gain Σ_i ∂Q_tot/∂q_i (VDN: N) and |Q_tot| at
q = 0 (the state's bias; returns are at most 2).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from qrainbow_jax import episodes, rollout
from qrainbow_jax import learner as L


def mixer_figures(learner_state, batch) -> dict[str, float]:
    """Mean/std of k_i, c(s), chosen Q_i, λ entropy and logit spread on a decoded batch."""
    spec = learner_state.spec
    q, feats = L.agent_q(spec, learner_state.params["agents"], batch.obs, None)
    qa = np.take_along_axis(np.asarray(q), np.asarray(batch.act)[..., None], 2)[..., 0]
    _, aux = spec.mixer.apply(
        learner_state.params["mixer"], jnp.asarray(qa), batch.state, jax.lax.stop_gradient(feats)
    )
    k, c = np.asarray(aux["weights"]), np.asarray(aux["bias"])
    return {
        "k_mean": float(k.mean()),
        "k_std": float(k.std()),
        "c_mean": float(c.mean()),
        "c_std": float(c.std()),
        "q_mean": float(qa.mean()),
        "q_std": float(qa.std()),
        "entropy_mean": float(np.asarray(aux["entropy"]).mean()),
        "logit_spread": float(np.asarray(aux["logits"]).std(-1).mean()),
    }


def _line(label: str, f: dict[str, float]) -> str:
    return (
        f"{label}: k_i {f['k_mean']:.3f} ± {f['k_std']:.3f} | c(s) {f['c_mean']:+.3f} ± "
        f"{f['c_std']:.3f} | Q_i(chosen) {f['q_mean']:+.3f} ± {f['q_std']:.3f} | "
        f"λ entropy {f['entropy_mean']:.4f} | logit spread {f['logit_spread']:.5f}"
    )


def at_init(scenario: str, seeds: int) -> None:
    import gridworld
    from qrainbow_jax import train as T

    env = gridworld.make(scenario)
    print(
        f"{scenario}: λ entropy of uniform attention = log {env.n_robots} = "
        f"{np.log(env.n_robots):.4f}"
    )
    for init in ("sum", "plain"):
        cfg = T.make_train_config("qrainbow", total_decisions=24_000)
        mixer_cfg = dataclasses.replace(cfg.learner.mixer, head_init=init)
        cfg = dataclasses.replace(
            cfg, learner=dataclasses.replace(cfg.learner, mixer=mixer_cfg), learning_starts=10**8
        )
        team, mixer = T.build_networks(cfg.learner, env.robot_types, env.n_action_channels)
        tr = T.make_trainer(cfg, env, env.default_params, team, mixer)
        for seed in range(seeds):
            keys, hps = T.make_runs(jax.random.key(seed), [tr.default_hparams()], 1)
            runner, _ = tr.jit_run_chunk(tr.jit_init(keys, hps), 40)
            r = jax.tree.map(lambda x: x[0], runner)
            n = int(r.buffer.size)
            items = jax.tree.map(lambda x, n=n: x[:n], r.buffer.items)
            batch = rollout.decode_record(items, cfg.storage)
            print(
                _line(
                    f"head_init={init} seed {seed} ({n} records)", mixer_figures(r.learner, batch)
                )
            )


def trained(run: Path) -> None:
    from experiments import checkpoint as ckpt
    from experiments import run_dir as rdir
    from experiments.program import Program
    from experiments.train import load_backend

    rd = rdir.RunDir(run)
    program = Program(rd.read_config(), load_backend())
    found = ckpt.restore_latest(rd.checkpoints, program.template(), print)
    if found.runner is None:
        raise SystemExit(f"no complete checkpoint in {rd.checkpoints}")
    r = program.member(found.runner, 0, 0)
    n = int(r.buffer.size)
    idx = np.random.default_rng(0).choice(n, min(512, n), replace=False)
    items = jax.tree.map(lambda x: x[idx], r.buffer.items)
    batch = rollout.decode_record(items, program.train_cfg.storage)
    print(_line(f"{run} (512 of {n} records)", mixer_figures(r.learner, batch)))


def qmix_gain_at_init(map_name: str, inits: int = 4) -> dict[str, float]:
    """QMIX's Σ_i ∂Q_tot/∂q_i and |Q_tot(q = 0)| at initialisation on random-play states."""
    from qrainbow_jax import sequence
    from qrainbow_jax.config import preset
    from qrainbow_jax.smax import make_env

    env = make_env(map_name)
    settings = sequence.LoopSettings(n_envs=8, capacity=256)
    tr = sequence.build_trainer(preset("qmix", task="smac"), env, settings)
    params = sequence.init_params(tr, jax.random.key(1))
    ep = jax.jit(lambda k: episodes.collect(tr, params, k, 1.0, 16))(jax.random.key(2))
    filled = np.asarray(ep.filled).astype(bool)
    states = jnp.asarray(np.asarray(ep.state)[:, :-1][filled])
    feats = jnp.asarray(np.asarray(ep.features)[:, :-1][filled])
    q0 = jnp.zeros((states.shape[0], env.n_agents))
    gains, biases = [], []
    for seed in range(inits):
        mixer = sequence.init_params(tr, jax.random.key(100 + seed))["mixer"]

        def q_tot(q, p=mixer):
            return tr.mixer.apply(p, q, states, feats)[0]

        gains.append(np.asarray(jax.grad(lambda q: q_tot(q).sum())(q0).sum(axis=1)))
        biases.append(np.abs(np.asarray(q_tot(q0))))
    g, b = np.concatenate(gains), np.concatenate(biases)
    return {
        "n_agents": env.n_agents,
        "states": int(states.shape[0]),
        "gain_mean": float(g.mean()),
        "gain_p10": float(np.percentile(g, 10)),
        "gain_p90": float(np.percentile(g, 90)),
        "bias_abs_mean": float(b.mean()),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="4L-SmallEmpty")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--run", type=Path, default=None, help="a run directory to inspect instead")
    ap.add_argument("--smax", default=None, help="SMAX maps (comma-separated): QMIX at init")
    args = ap.parse_args(argv)
    if args.smax is not None:
        for map_name in args.smax.split(","):
            f = qmix_gain_at_init(map_name)
            print(
                f"{map_name} (N = {f['n_agents']}, {f['states']} states): QMIX gain "
                f"Σ∂Q_tot/∂q_i {f['gain_mean']:.2f} (p10 {f['gain_p10']:.2f}, p90 "
                f"{f['gain_p90']:.2f}; VDN {f['n_agents']}) | |Q_tot(0)| {f['bias_abs_mean']:.3f}"
            )
    elif args.run is not None:
        trained(args.run)
    else:
        at_init(args.scenario, args.seeds)


if __name__ == "__main__":
    main()
