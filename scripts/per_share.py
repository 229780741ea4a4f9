"""Which records does prioritised replay sample? Sampling mass against share of the buffer.

    python -m scripts.per_share [--scenario 4L-SmallEmpty] [--steps 20000] [--seeds 2]

Trains Qrainbow (the preset, make train's settings) for ``--steps`` robot decisions per seed,
then reads each seed's replay buffer: every stored record's team reward ``rc`` and its leaf
``p**alpha`` in the sum tree. Records are binned by ``rc`` (a robot collision costs 1, an
obstacle 0.25, a delivery pays 1, and lifting robots' progress toward the receptacle is paid 2
per metre, so a bin mixes events); per bin the script prints the share of the buffer, the share
of the sampling probability (leaf / total), and the mean |TD| the leaves encode
(``leaf ** (1 / alpha)``). Uniform replay samples every bin in proportion to its share of the
buffer, as the paper's baseline does.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

BINS = (-np.inf, -0.5, -0.05, 0.05, 0.5, np.inf)
LABELS = ("rc < -0.5", "-0.5 .. -0.05", "about 0", "0.05 .. 0.5", "rc > 0.5")


def train_buffers(scenario: str, steps: int, seeds: int, chunk: int = 200):
    """The runners after ``steps`` decisions per seed (one program of ``seeds`` runs)."""
    import gridworld
    from qrainbow_jax import train as T

    cfg = T.make_train_config("qrainbow", total_decisions=steps)
    env = gridworld.make(scenario)
    team, mixer = T.build_networks(cfg.learner, env.robot_types, env.n_action_channels)
    tr = T.make_trainer(cfg, env, env.default_params, team, mixer)
    keys, hps = T.make_runs(jax.random.key(0), [tr.default_hparams()], seeds)
    runner = tr.jit_init(keys, hps)
    while int(np.min(np.asarray(runner.decisions))) < steps:
        runner, _ = tr.jit_run_chunk(runner, chunk)
    return runner, cfg.learner.replay.alpha


def shares(rc: np.ndarray, leaf: np.ndarray, alpha: float) -> list[dict]:
    """Per rc bin: buffer share, sampling share and mean |TD| of the stored records."""
    total = leaf.sum()
    out = []
    for label, lo, hi in zip(LABELS, BINS[:-1], BINS[1:], strict=True):
        inside = (rc >= lo) & (rc < hi)
        td = leaf[inside] ** (1.0 / alpha)
        out.append(
            {
                "bin": label,
                "buffer_share": float(inside.mean()),
                "sampling_share": float(leaf[inside].sum() / total),
                "mean_abs_td": float(td.mean()) if inside.any() else None,
            }
        )
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m scripts.per_share", description=__doc__)
    p.add_argument("--scenario", default="4L-SmallEmpty")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--seeds", type=int, default=2)
    args = p.parse_args(argv)
    runner, alpha = train_buffers(args.scenario, args.steps, args.seeds)
    buf = runner.buffer
    size = np.asarray(buf.size)
    n_leaves = np.asarray(buf.tree).shape[-1] // 2
    result = {"scenario": args.scenario, "steps": args.steps, "alpha": alpha, "seeds": []}
    for s in range(args.seeds):
        n = int(size[s])
        rc = np.asarray(buf.items.rc[s, :n], np.float64)
        leaf = np.asarray(buf.tree[s, n_leaves : n_leaves + n], np.float64)
        result["seeds"].append({"records": n, "bins": shares(rc, leaf, alpha)})
    print(json.dumps(result, indent=1))
    print("| seed | rc bin | share of buffer | share of samples | mean abs TD |")
    print("|---|---|---|---|---|")
    for s, rec in enumerate(result["seeds"]):
        for b in rec["bins"]:
            td = "–" if b["mean_abs_td"] is None else f"{b['mean_abs_td']:.3f}"
            print(
                f"| {s} | {b['bin']} | {b['buffer_share']:.3f} | {b['sampling_share']:.3f} | {td} |"
            )


if __name__ == "__main__":
    main()
