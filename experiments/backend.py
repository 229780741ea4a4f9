"""The real backend of the CLI: :mod:`qrainbow_jax.train` on a :mod:`gridworld` scenario.

The interface (shared with the test double ``tests/fake_trainer.py``; see
:mod:`experiments.program`): ``ALGOS``, ``SWEEPABLE``, ``CLI_OWNED``, ``TRAIN_FIELDS``,
``base_learner``, ``make_train``, ``make_env``, ``build_trainer``, ``hyperparams``,
``greedy_policy``, ``validate``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from qrainbow_jax import config as qc
from qrainbow_jax import train as qt

ALGOS = qc.PRESETS
# sweep name -> config key; each is a traced field of TrainHyperParams (vmappable)
SWEEPABLE = {
    "lr": "learner.lr",
    "gamma": "learner.gamma",
    "attend_reg_coef": "learner.mixer.attend_reg_coef",
    "target_period": "learner.target_period",
    "tau": "learner.tau",
    "grad_clip": "learner.grad_clip",
    "per_alpha": "learner.replay.alpha",
    "alpha": "learner.replay.alpha",
    "beta0": "learner.replay.beta0",
    "eps_decay_frac": "train.eps_decay_frac",
}
# TrainConfig fields the CLI sets from its own options
CLI_OWNED = {
    "total_decisions": "steps",
    "chunk_iterations": "chunk",
    "eval_episodes": "eval_episodes",
}
TrainConfig = qt.TrainConfig
TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(qt.TrainConfig) if f.name != "learner")


def base_learner(algo: str) -> qc.LearnerConfig:
    """The robot task's ``preset(algo)``: every value it runs with unless a run sets another."""
    return qc.preset(algo)


def make_train(learner: qc.LearnerConfig, fields: dict[str, Any]) -> qt.TrainConfig:
    return qt.TrainConfig(learner=learner, **fields)


def make_env(scenario: str, overrides: dict[str, Any]) -> tuple[Any, Any]:
    import gridworld

    env = gridworld.make(scenario, **overrides)
    return env, env.default_params


def build_trainer(env: Any, env_params: Any, learner: Any, train: qt.TrainConfig) -> Any:
    """The trainer of one member run (the program vmaps it over settings × seeds)."""
    team, mixer = qt.build_networks(learner, env.robot_types, env.n_action_channels)
    guide = None
    if train.guide_frac > 0:  # the scripted heuristic guides exploration (train.guide_frac)
        from gridworld import policies

        def guide(key, obs, state):
            return policies.scripted_policy(key, obs, state, env)

    return qt.make_trainer(train, env, env_params, team, mixer, guide)


def hyperparams(learner: Any, train: qt.TrainConfig) -> qt.TrainHyperParams:
    return qt.TrainHyperParams.from_config(train)


def validate(learner: Any, train: qt.TrainConfig, options: dict[str, Any]) -> None:
    """Cross-option checks the dataclasses cannot do (none yet)."""


def greedy_policy(program: Any, member: Any):
    """``policy(key, obs, state, env)`` of one trained run (ε = the trainer's eval ε).

    Each robot acts from its own local observation, as in :mod:`qrainbow_jax.evaluation`.
    """
    import jax.numpy as jnp

    from qrainbow_jax import acting

    team, _ = qt.build_networks(
        program.learner_cfg, program.env.robot_types, program.env.n_action_channels
    )
    agents = member.learner.params["agents"]
    eps = program.train_cfg.eval_eps

    def policy(key, obs, state, env):
        current = jnp.zeros(obs.decide.shape, jnp.int32)
        return acting.select_actions(
            team, agents, obs.local, obs.action_mask, obs.decide, current, eps, key
        )

    return policy


BASELINES = ("random", "scripted")


def baselines(program: Any, key: Any, n_episodes: int) -> dict[str, dict[str, float]]:
    """The random and scripted policies on the run's environment, for the final table.

    Returns {policy: {"<metric>_mean": ..., "<metric>_std": ..., "episodes": n}} with the
    evaluation's metric names (time_cost, robot_collisions, cubes_delivered, return).
    """
    import jax

    from gridworld import evaluate, policies

    fns = policies.BY_NAME
    out: dict[str, dict[str, float]] = {}
    for i, name in enumerate(BASELINES):
        res = evaluate.evaluate(
            program.env, fns[name], jax.random.fold_in(key, i), n_episodes, program.env_params
        )
        row: dict[str, float] = {"episodes": n_episodes}
        for field in ("time_cost", "robot_collisions", "cubes_delivered", "ret"):
            metric = "return" if field == "ret" else field
            row[f"{metric}_mean"], row[f"{metric}_std"] = res.mean_std(field)
        out[name] = row
    return out
