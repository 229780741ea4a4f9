"""Pytree helpers shared by the training loops."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def tree_where(pred: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``pred`` (``bool[]``), else ``old``, leaf by leaf (same structure)."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)
