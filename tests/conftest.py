"""Shared pytest set-up: faster XLA compiles and jax's persistent compilation cache.

Most of a cold test run is XLA:CPU compiling small programs that then run for milliseconds, so
the tests compile with LLVM's optimisation level 0 (about 2.4x faster compiles for a training
loop here; the programs' results are checked by the tests, not their speed). Set XLA_FLAGS
with your own ``--xla_backend_optimization_level`` to override; benchmarks and training are not
affected (they do not load this file).
"""

import os
from pathlib import Path

_FLAGS = os.environ.get("XLA_FLAGS", "")
if "--xla_backend_optimization_level" not in _FLAGS:
    os.environ["XLA_FLAGS"] = f"{_FLAGS} --xla_backend_optimization_level=0".strip()

import jax  # noqa: E402  (after XLA_FLAGS: the flags are read when the backend starts)

_CACHE = Path(
    os.environ.get("JAX_COMPILATION_CACHE_DIR", Path(__file__).parents[1] / ".cache" / "jax")
)
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_collection_modifyitems(config, items):
    """Run the modules marked ``compile_heavy`` first (each module's order kept).

    ``make test`` hands whole files to two workers in collection order; a long file that starts
    last leaves the other worker idle at the end, so the long ones go first and the short ones
    fill in behind them.
    """
    heavy = [i for i in items if i.module is not None and _is_heavy(i.module)]
    chosen = set(heavy)
    items[:] = heavy + [i for i in items if i not in chosen]


def _is_heavy(module) -> bool:
    marks = getattr(module, "pytestmark", [])
    marks = marks if isinstance(marks, list) else [marks]
    return any(m.name == "compile_heavy" for m in marks)
