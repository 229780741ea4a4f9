"""The SMAX backend of the CLI: the episode learner of :mod:`qrainbow_jax.sequence` on a map.

``python -m experiments.train --scenario smax:3m --algo qrainbow --seeds 5 --steps 200000``
trains through the same program, loop, run directory, checkpoints, resume, logs, curves and
evaluation tables as the grid world (:mod:`experiments.program` for the interface). What
differs is counted here:

* ``--steps`` counts environment steps per seed (every agent decides at every step, so a step
  is one joint decision); a run that has its budget at the start of a chunk stands still.
* One training iteration collects ``train.n_envs`` episodes ε-greedily, adds them to the
  episode replay and takes one learning step once a batch fits; ``learner.target_period``
  counts episodes (PyMARL2's 200).
* An evaluation plays greedy episodes: ``win_rate`` (SMAX's won flag) and ``return``.
* The learner is ``preset(algo, task="smac")``: GRU agents, Adam 1e-3, γ 0.99, TD(λ = 0.6).

Checkpoints hold the whole runner, the episode replay included, so a resumed run is the
uninterrupted one; on the large maps a checkpoint is the size of the buffer (``capacity``
episodes of ``episode_limit + 1`` observations).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from experiments.program import MEMBER_AXIS
from experiments.settings import SMAX_PREFIX
from qrainbow_jax import config as qc
from qrainbow_jax import episodes, sequence
from qrainbow_jax.learner import HyperParams

# iql_sim is the robot task's baseline (per-robot macro-action transitions)
ALGOS = tuple(a for a in qc.PRESETS if a != "iql_sim")
SWEEPABLE = {
    "lr": "learner.lr",
    "gamma": "learner.gamma",
    "attend_reg_coef": "learner.mixer.attend_reg_coef",
    "target_period": "learner.target_period",
    "grad_clip": "learner.grad_clip",
}
CLI_OWNED = {
    "total_decisions": "steps",
    "chunk_iterations": "chunk",
    "eval_episodes": "eval_episodes",
}
ENV_KEYS: tuple[str, ...] = ()
CURVES = ("return", "win_rate", "loss", "eval_return", "eval_win_rate")  # run_dir/curves/*.png
X_LABEL = "env steps (per seed)"
# the CLI options whose defaults differ from the grid world's (settings.OPTIONS): a chunk of
# 10 iterations is about 2.5k-5k env steps; no random or scripted baselines
OPTION_DEFAULTS = {"chunk": 10, "eval_every": 2, "eval_episodes": 32, "baseline_episodes": 0}
# episodes shorter than this are rare on every map: the buffer holds no more episodes than the
# budget can fill with episodes of this length (FIFO beyond that)
SHORTEST_EPISODE = 20


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Episode-loop settings of one SMAX run (the CLI's ``train.<field>``).

    total_decisions: env steps per seed (``--steps``). n_envs: episodes collected per
    iteration (PyMARL2: 8). capacity: replay size in episodes (PyMARL2: 5000), at most
    ``total_decisions // 20 + n_envs``. epsilon_anneal_steps: ε falls linearly from
    epsilon_start to epsilon_end over these env steps (PyMARL2: 100k; :func:`make_train`
    gives min(100k, half the budget) unless a run sets it).
    collect_chunk: collection steps per scan chunk. row_buckets: the row counts (B/k .. B)
    the learner packs each sampled batch of B episodes into (:mod:`qrainbow_jax.packing`).
    """

    learner: qc.LearnerConfig
    total_decisions: int = 200_000
    chunk_iterations: int = 10
    eval_episodes: int = 32
    n_envs: int = 8
    capacity: int = 5000
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_anneal_steps: int = 100_000
    collect_chunk: int = 10
    row_buckets: int = 4

    def __post_init__(self) -> None:
        counts = ("total_decisions", "chunk_iterations", "eval_episodes", "n_envs", "capacity")
        for f in (*counts, "collect_chunk", "row_buckets", "epsilon_anneal_steps"):
            _at_least(f, getattr(self, f), 1)
        for f in ("epsilon_start", "epsilon_end"):
            v = getattr(self, f)
            if not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
                raise ValueError(f"TrainConfig.{f}={v!r} must be a number in [0, 1]")

    @property
    def replay_capacity(self) -> int:
        """Episodes the buffer holds: ``capacity``, but no more than the budget can fill."""
        fill = self.total_decisions // SHORTEST_EPISODE + self.n_envs
        return max(self.n_envs, min(self.capacity, fill))

    def loop_settings(self, episode_limit: int) -> Any:
        """The :class:`qrainbow_jax.sequence.LoopSettings` of this run (β over its updates)."""
        per_iteration = self.n_envs * max(1, episode_limit // 2)  # env steps, about
        return sequence.LoopSettings(
            n_envs=self.n_envs,
            capacity=self.replay_capacity,
            epsilon_start=float(self.epsilon_start),
            epsilon_end=float(self.epsilon_end),
            epsilon_anneal_steps=self.epsilon_anneal_steps,
            total_updates=max(1, self.total_decisions // per_iteration),
            collect_chunk=self.collect_chunk,
            row_buckets=self.row_buckets,
        )


def _at_least(name: str, value: Any, low: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"TrainConfig.{name}={value!r} must be an integer >= {low}")


TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name != "learner")


def map_name(scenario: str) -> str:
    """``"smax:3m"`` -> ``"3m"``; a clear error for anything else."""
    from qrainbow_jax.smax import MAPS

    name = scenario.removeprefix(SMAX_PREFIX)
    if not scenario.startswith(SMAX_PREFIX) or name not in MAPS:
        allowed = ", ".join(SMAX_PREFIX + m for m in MAPS)
        raise ValueError(f"scenario {scenario!r} is not a SMAX map; allowed: {allowed}")
    return name


def check_scenario(scenario: str) -> None:
    map_name(scenario)


def base_learner(algo: str) -> qc.LearnerConfig:
    """``preset(algo, task="smac")``: every value the run uses unless it sets another."""
    if algo not in ALGOS:
        raise ValueError(f"--algo {algo!r} does not train on SMAX; allowed: {', '.join(ALGOS)}")
    return qc.preset(algo, task="smac")


def make_train(learner: qc.LearnerConfig, fields: dict[str, Any]) -> TrainConfig:
    """``TrainConfig`` of ``fields``; ε anneals over min(100k, half the budget) unless set."""
    fields = dict(fields)
    if "epsilon_anneal_steps" not in fields and "total_decisions" in fields:
        fields["epsilon_anneal_steps"] = max(1, min(100_000, fields["total_decisions"] // 2))
    return TrainConfig(learner=learner, **fields)


def make_env(scenario: str, overrides: dict[str, Any]) -> tuple[Any, Any]:
    from qrainbow_jax.smax import make_env as make_smax

    if overrides:
        raise ValueError(f"SMAX maps take no env overrides, got {sorted(overrides)}")
    return make_smax(map_name(scenario)), None


def hyperparams(learner: qc.LearnerConfig, train: TrainConfig) -> HyperParams:
    return HyperParams.from_config(learner)


def validate(learner: qc.LearnerConfig, train: TrainConfig, options: dict[str, Any]) -> None:
    """Learner switches the episode loop does not read are refused, not ignored."""
    if learner.replay.batch_size > train.replay_capacity:
        raise ValueError(
            f"learner.replay.batch_size={learner.replay.batch_size} must be <= the replay "
            f"capacity {train.replay_capacity} (train.capacity={train.capacity}, at most "
            f"--steps // {SHORTEST_EPISODE} + train.n_envs)"
        )
    if learner.tau != 1.0:
        raise ValueError(f"learner.tau={learner.tau!r}: the episode loop copies the target (1.0)")
    sequence.check_config(learner)


@struct.dataclass
class Runner:
    """One member's state: the episode loop's, its traced settings and the halted flag."""

    inner: Any  # sequence.RunnerState
    hparams: HyperParams
    halted: jax.Array  # bool[]


@dataclasses.dataclass(frozen=True, eq=False)
class SmaxTrainer:
    """The trainer protocol of :mod:`experiments.program` over ``sequence``'s episode loop."""

    seq: Any  # sequence.Trainer
    total_steps: int

    def init(self, key: jax.Array, hparams: HyperParams) -> Runner:
        inner = sequence.init_runner(self.seq, key)
        return Runner(inner, hparams, jnp.zeros((), jnp.bool_))

    def run_chunk(self, runner: Runner, n: int) -> tuple[Runner, dict[str, jax.Array]]:
        """``n`` iterations; metrics [n] in the logs' vocabulary (``logging_utils``)."""
        active = (runner.inner.env_steps < self.total_steps) & ~runner.halted
        n_envs = self.seq.settings.n_envs

        def body(inner, _):
            inner, m = sequence.train_iteration(
                self.seq, inner, runner.hparams, MEMBER_AXIS, active
            )
            episodes = jnp.where(active, n_envs, 0)
            learned = m["learned"] > 0
            return inner, {
                "decisions": inner.env_steps,
                "episodes": episodes,
                "return": m["train_return"] * episodes,
                "won": m["train_win"] * episodes,
                "loss": jnp.where(learned, m["loss"], jnp.nan),
                "n_updates": learned.astype(jnp.int32),
                "updates": inner.updates,
                "epsilon": m["epsilon"],
                "nonfinite": m["nonfinite"] > 0,
            }

        inner, metrics = jax.lax.scan(body, runner.inner, None, length=n)
        return runner.replace(inner=inner), metrics

    def evaluate(self, runner: Runner, key: jax.Array, n_episodes: int) -> dict[str, jax.Array]:
        """Greedy test episodes: per episode ``won``, ``return``, ``length`` f32[n_episodes]."""
        eps = episodes.collect(self.seq, runner.inner.params, key, 0.0, n_episodes, MEMBER_AXIS)
        return {
            "won": eps.won.astype(jnp.float32),
            "return": jnp.sum(eps.reward, axis=-1),
            "length": jnp.sum(eps.filled.astype(jnp.float32), axis=-1),
        }

    def halt(self, runner: Runner, stop: jax.Array) -> Runner:
        return runner.replace(halted=runner.halted | stop)


def build_trainer(env: Any, env_params: Any, learner: qc.LearnerConfig, train: TrainConfig):
    """The trainer of one member run (the program vmaps it over settings × seeds)."""
    settings = train.loop_settings(env.episode_limit)
    return SmaxTrainer(sequence.build_trainer(learner, env, settings), train.total_decisions)
