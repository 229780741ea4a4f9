"""A test double: a tiny trainer with the backend API of :mod:`experiments.backend`.

Per member (one seed, one hyperparameter setting) it keeps a PRNG key, a parameter vector, a
ring "replay buffer" and counters, and each iteration draws a noisy regression batch, takes one
SGD step with the traced learning rate and writes the batch to the buffer: enough state for
resume-equality tests to catch a lost key, buffer or counter. An absurd learning rate
(``learner.lr=1e30``) makes the loss overflow to inf/NaN; ``train.nan_at_iteration`` forces a
NaN loss at a given iteration (test hook).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from qrainbow_jax import config as qc

ALGOS = qc.PRESETS
SWEEPABLE = {"lr": "learner.lr", "gamma": "learner.gamma", "seed_noise": "train.seed_noise"}
CLI_OWNED = {"total_decisions": "steps", "chunk_iterations": "chunk"}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    n_envs: int = 4
    total_decisions: int = 1000
    chunk_iterations: int = 10
    buffer_size: int = 16
    dim: int = 3
    seed_noise: float = 0.1
    nan_at_iteration: int = -1

    def __post_init__(self) -> None:
        for name in ("n_envs", "buffer_size", "dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r} must be >= 1")


@struct.dataclass
class Runner:
    key: jax.Array
    params: jax.Array  # f32[D]
    buffer: jax.Array  # f32[capacity, D]
    ptr: jax.Array  # i32[]
    iteration: jax.Array  # i32[]
    decisions: jax.Array  # i32[]
    halted: jax.Array  # bool[]


def hyperparams(learner: Any, train: TrainConfig) -> dict[str, jax.Array]:
    return {
        "lr": jnp.float32(learner.lr),
        "gamma": jnp.float32(learner.gamma),
        "noise": jnp.float32(train.seed_noise),
    }


@dataclasses.dataclass(frozen=True)
class FakeTrainer:
    cfg: TrainConfig

    def init(self, key: jax.Array, hp: dict[str, jax.Array]) -> tuple[Runner, Any]:
        k_run, k_par = jax.random.split(key)
        d = self.cfg.dim
        runner = Runner(
            key=k_run,
            params=jax.random.normal(k_par, (d,)),
            buffer=jnp.zeros((self.cfg.buffer_size, d), jnp.float32),
            ptr=jnp.int32(0),
            iteration=jnp.int32(0),
            decisions=jnp.int32(0),
            halted=jnp.bool_(False),
        )
        return runner, hp

    def _iteration(self, carry, _, active=True):
        runner, hp = carry
        key, k_x, k_d, k_e = jax.random.split(runner.key, 4)
        n, d = self.cfg.n_envs, self.cfg.dim
        x = jax.random.normal(k_x, (n, d))
        y = x.sum(-1) + hp["noise"] * jax.random.normal(k_x, (n,))

        def loss_fn(p):
            return jnp.mean((x @ p - y) ** 2)

        loss, grad = jax.value_and_grad(loss_fn)(runner.params)
        poison = runner.iteration == self.cfg.nan_at_iteration
        loss = jnp.where(poison, jnp.nan, loss)
        params = runner.params - hp["lr"] * grad
        buffer = runner.buffer.at[runner.ptr % self.cfg.buffer_size].set(x[0])
        dec = jax.random.randint(k_d, (), n, 2 * n + 1)
        done = jax.random.bernoulli(k_e, 0.3, (n,))
        n_done = done.sum().astype(jnp.int32)
        tc = jnp.sum(done * (10.0 + jnp.abs(params).sum()))
        metrics = {
            "decisions": runner.decisions + dec,  # cumulative, as the real ChunkMetrics
            "n_updates": jnp.int32(1),
            "episodes": n_done,
            "time_cost": tc,
            "cubes": jnp.sum(done * 3.0),
            "collisions": jnp.sum(done * jnp.abs(params[0])),
            "return": jnp.sum(done * -loss),
            "won": jnp.sum(done * (x[:, 0] > 0)),
            "loss": loss,
            "nonfinite": ~jnp.isfinite(loss) | ~jnp.all(jnp.isfinite(params)),
        }
        moved = Runner(
            key=key,
            params=params,
            buffer=buffer,
            ptr=runner.ptr + 1,
            iteration=runner.iteration + 1,
            decisions=runner.decisions + dec,
            halted=runner.halted,
        )
        # A run with its budget spent stands still, as the real trainer's does.
        keep = lambda new, old: jnp.where(active, new, old)  # noqa: E731
        idle = {k: jnp.zeros_like(v) for k, v in metrics.items()}
        idle["decisions"] = runner.decisions
        metrics = jax.tree.map(keep, metrics, idle)
        return (jax.tree.map(keep, moved, runner), hp), metrics

    def run_chunk(self, state: tuple[Runner, Any], n_iterations: int):
        active = (state[0].decisions < self.cfg.total_decisions) & ~state[0].halted
        body = lambda carry, x: self._iteration(carry, x, active)  # noqa: E731
        return jax.lax.scan(body, state, None, length=n_iterations)

    @staticmethod
    def halt(state: tuple[Runner, Any], stop: jax.Array) -> tuple[Runner, Any]:
        runner, hp = state
        return runner.replace(halted=runner.halted | stop), hp

    def evaluate(self, state: tuple[Runner, Any], key: jax.Array, n_episodes: int):
        runner, _ = state
        noise = jax.random.uniform(key, (n_episodes,))
        base = jnp.abs(runner.params).sum()
        return {
            "time_cost": 10.0 + base + noise,
            "robot_collisions": jnp.floor(noise * 4.0),
            "cubes_delivered": jnp.full((n_episodes,), 3.0),
            "return": -base - noise,
            "won": noise > 0.5,
        }


def validate(learner: Any, train: TrainConfig, options: dict[str, Any]) -> None:
    """Cross-field checks (none needed here)."""


TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig))


def base_learner(algo: str) -> Any:
    return qc.preset(algo)


def make_train(learner: Any, fields: dict[str, Any]) -> TrainConfig:
    return TrainConfig(**fields)


def build_trainer(env: Any, env_params: Any, learner: Any, train: TrainConfig) -> FakeTrainer:
    return FakeTrainer(train)


def make_env(scenario: str, overrides: dict[str, Any]) -> tuple[Any, Any]:
    """No environment needed: the fake never steps one."""
    return None, None


def greedy_policy(program: Any, member_state: Any):
    """A policy for rendering: the fake has no env, so this is only a placeholder."""
    raise NotImplementedError("the fake trainer cannot render episodes")


def baselines(program: Any, key: jax.Array, n_episodes: int) -> dict[str, dict[str, float]]:
    """Fixed stand-in baseline figures (the real ones run gridworld policies)."""
    rows = {"random": (100.0, 40.0, 1.0), "scripted": (30.0, 10.0, 6.0)}
    out = {}
    for name, (tc, coll, cubes) in rows.items():
        out[name] = {"episodes": n_episodes, "time_cost_mean": tc, "time_cost_std": 1.0,
                     "robot_collisions_mean": coll, "robot_collisions_std": 2.0,
                     "cubes_delivered_mean": cubes, "cubes_delivered_std": 0.5}  # fmt: skip
    return out
