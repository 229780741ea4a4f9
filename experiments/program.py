"""The compiled program of a run: K settings × S seeds of one trainer under ``jit(vmap(vmap))``.

A *backend* is a module with ``TrainConfig``, ``ALGOS``, ``SWEEPABLE`` (sweep name -> config
key), ``make_env(scenario, env_overrides) -> (env, env_params)``,
``build_trainer(env, env_params, learner_cfg, train_cfg) -> Trainer``,
``hyperparams(learner_cfg, train_cfg) -> pytree`` (one setting) and
``greedy_policy(trainer, member_runner) -> policy(key, obs, state, env)``, optionally
``validate(learner_cfg, train_cfg, options)``. The real one is :mod:`experiments.backend`; the
tests use ``tests/fake_trainer.py``. The trainer's functions act on ONE member:
``init(key, hparams) -> runner``, ``run_chunk(runner, n) -> (runner, metrics[T])``,
``evaluate(runner, key, n_episodes) -> metrics[E]``, ``halt(runner, stop: bool[]) -> runner``
(where ``stop``, the run ends now and stands still in later chunks); this module adds the
[K, S] axes.

Keys: member (k, s) is initialised with ``jax.random.key(seed_s)`` (the same for every setting:
common random numbers across settings); evaluation e of chunk c uses
``fold_in(fold_in(key(seed_s), EVAL_SALT), c)``, so a resumed run evaluates exactly as an
uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import settings as st
from experiments.logging_utils import metrics_as_dict

EVAL_SALT = 0x5EED
# the name of the vmap over the K·S members: a trainer may use it in collectives (e.g. to keep
# a while loop's predicate unbatched by waiting for every member, lax.pmax)
MEMBER_AXIS = "members"
FINAL_EVAL = 1 << 30
BASELINE_EVAL = FINAL_EVAL + 1  # eval-key index of the baseline policies' episodes


class Program:
    """Build once from a resolved config; call :meth:`compile` then the chunk/eval methods."""

    def __init__(self, resolved: Mapping[str, Any], backend: Any):
        self.resolved = resolved
        self.backend = backend
        configs = st.configs_of(resolved, backend)
        self.learner_cfg, self.train_cfg = configs[0]
        self.env, self.env_params = backend.make_env(resolved["scenario"], dict(resolved["env"]))
        self.trainer = backend.build_trainer(
            self.env, self.env_params, self.learner_cfg, self.train_cfg
        )
        hps = [backend.hyperparams(lc, tc) for lc, tc in configs]
        self.hparams = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *hps)
        self.seeds = list(resolved["seed_values"])
        self.n_settings, self.n_seeds = len(configs), len(self.seeds)
        self.keys = jnp.stack([jax.random.key(s) for s in self.seeds])
        self._init = jax.jit(self._over_members(self.trainer.init))
        self._chunks: dict[int, Any] = {}
        self._evals: dict[int, Any] = {}
        self._halt = jax.jit(self._over_members(self.trainer.halt), donate_argnums=0)

    # ---------------------------------------------------------------- batching
    def _over_members(self, fn):
        """Run the single-member ``fn`` over [K, S] leading axes with ONE vmap of K·S members.

        Equal to ``vmap(vmap(fn))``, but tracing a second vmap level around the trainer's
        scan and while loops took 5x longer (29-40 s against 6 s for the chunk program of
        4L-SmallEmpty: every batching level re-traces the nested loop bodies).
        """
        k, s = self.n_settings, self.n_seeds

        def flat(x):
            return x.reshape((k * s, *x.shape[2:]))

        def unflat(x):
            return x.reshape((k, s, *x.shape[1:]))

        def wrapped(*args):
            out = jax.vmap(fn, axis_name=MEMBER_AXIS)(*jax.tree.map(flat, args))
            return jax.tree.map(unflat, out)

        return wrapped

    # ---------------------------------------------------------------- state
    def _init_args(self) -> tuple[jax.Array, Any]:
        """Keys and hyperparameters broadcast to [K, S] (member (k, s): seed s, setting k)."""
        k, s = self.n_settings, self.n_seeds
        keys = jnp.broadcast_to(self.keys[None], (k, s))
        hps = jax.tree.map(
            lambda x: jnp.broadcast_to(x[:, None], (k, s, *x.shape[1:])), self.hparams
        )
        return keys, hps

    def init(self) -> Any:
        return self._init(*self._init_args())

    def template(self) -> Any:
        """Abstract runner (shapes/dtypes/treedef) for restoring checkpoints."""
        return jax.eval_shape(self._init, *self._init_args())

    # ---------------------------------------------------------------- compiled calls
    def _chunk_fn(self, n: int):
        if n not in self._chunks:
            fn = self._over_members(lambda r: self.trainer.run_chunk(r, n))
            self._chunks[n] = jax.jit(fn, donate_argnums=0)
        return self._chunks[n]

    def _eval_fn(self, n: int):
        if n not in self._evals:
            fn = self._over_members(lambda r, k: self.trainer.evaluate(r, k, n))
            self._evals[n] = jax.jit(fn)
        return self._evals[n]

    def compile(self, runner: Any, n_iterations: int, eval_episodes: int) -> None:
        """Compile the chunk and evaluation programs ahead of the loop (no state changes)."""
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), runner)
        self._chunks[n_iterations] = self._chunk_fn(n_iterations).lower(abstract).compile()
        keys = self.eval_keys(0)
        self._evals[eval_episodes] = self._eval_fn(eval_episodes).lower(abstract, keys).compile()

    def run_chunk(self, runner: Any, n_iterations: int) -> tuple[Any, dict[str, np.ndarray]]:
        runner, metrics = self._chunk_fn(n_iterations)(runner)
        metrics = jax.tree.map(np.asarray, metrics_as_dict(metrics))
        return runner, metrics

    def eval_keys(self, chunk: int) -> jax.Array:
        base = jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, EVAL_SALT), chunk))
        keys = base(self.keys)
        return jnp.broadcast_to(keys, (self.n_settings, self.n_seeds))

    def evaluate(self, runner: Any, chunk: int, n_episodes: int) -> Any:
        out = self._eval_fn(n_episodes)(runner, self.eval_keys(chunk))
        return jax.tree.map(np.asarray, out)

    def halt(self, runner: Any, stop: np.ndarray) -> Any:
        """End the members where ``stop`` (bool[K, S]) now; the input runner is donated."""
        return self._halt(runner, jnp.asarray(stop, bool))

    def member(self, runner: Any, k: int, s: int) -> Any:
        return jax.tree.map(lambda x: x[k, s], runner)


def nonfinite_members(metrics: Mapping[str, np.ndarray]) -> list[tuple[int, int, int]]:
    """(k, s, first bad iteration in the chunk) of members whose loss went NaN/inf."""
    if "nonfinite" in metrics:  # the trainer's own flag (loss, gradients, parameters)
        bad = np.asarray(metrics["nonfinite"], bool)
    else:
        bad = ~np.isfinite(np.asarray(metrics["loss"], np.float64))
    out = []
    for k, s in zip(*np.nonzero(bad.any(-1)), strict=True):
        out.append((int(k), int(s), int(np.argmax(bad[k, s]))))
    return out
