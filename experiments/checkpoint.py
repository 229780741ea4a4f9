"""Orbax checkpoints of the whole runner state, with a sha256 manifest written after each save.

Layout of ``RUN_DIR/checkpoints/``::

    chunk_000012/
        state/          orbax PyTree checkpoint of every array leaf of the runner state
        host.json       host-side counters (chunk, iterations, metrics file offsets, ...) and
                        the leaf layout (shape, dtype, PRNG key implementation) of the state
        MANIFEST.json   written last: sha256 and size of every other file of the step

A step is written under ``.tmp-chunk_000012`` and renamed once its manifest is on disk, so a
killed save leaves no ``chunk_*`` directory. Orbax has no checksums (flipped bytes restore
silently with wrong values) and takes an empty step directory as the latest step, so
:func:`restore_latest` checks every step against its manifest, newest first, reports each
damaged one and falls back to the previous good one.

The state is saved as its flattened leaves (``jax.tree.flatten``), restored into the treedef of
a template (``jax.eval_shape`` of the trainer's ``init``): static fields never touch the disk.
Typed PRNG keys are stored as their key data and re-wrapped; zero-size leaves (which orbax
refuses) live in ``host.json`` only.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np

FORMAT = 1
MANIFEST = "MANIFEST.json"
HOST = "host.json"
STATE = "state"
_STEP_RE = re.compile(r"^chunk_(\d{6,})$")


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used (damaged, partial, or of another configuration)."""


def step_name(chunk: int) -> str:
    return f"chunk_{chunk:06d}"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.name != MANIFEST)


def _is_key(x: Any) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _key_impl_name(leaf: Any) -> str:
    """Name of a typed key's implementation ("threefry2x32"), for arrays and abstract leaves."""
    return str(leaf.dtype._impl.name)  # noqa: SLF001 - jax.random.key_impl needs a concrete array


def _leaf_info(leaf: Any) -> dict[str, Any]:
    """Shape/dtype as stored on disk (key data for typed PRNG keys) and the key implementation."""
    if _is_key(leaf):
        data = jax.eval_shape(jax.random.key_data, leaf)
        return {
            "shape": list(data.shape),
            "dtype": str(data.dtype),
            "key_impl": _key_impl_name(leaf),
        }
    dtype = leaf.dtype if hasattr(leaf, "dtype") else np.asarray(leaf).dtype
    return {"shape": list(np.shape(leaf)), "dtype": str(np.dtype(dtype)), "key_impl": None}


def _to_numpy(leaf: Any) -> np.ndarray:
    return np.asarray(jax.random.key_data(leaf) if _is_key(leaf) else leaf)


def write_manifest(step_dir: Path) -> dict[str, Any]:
    """sha256 + size of every file under ``step_dir``, written atomically as MANIFEST.json."""
    files = {
        str(p.relative_to(step_dir)): {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        for p in _files(step_dir)
    }
    manifest = {"format": FORMAT, "files": files}
    tmp = step_dir / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    tmp.replace(step_dir / MANIFEST)
    return manifest


def verify(step_dir: Path) -> str | None:
    """None if ``step_dir`` is a complete checkpoint matching its manifest, else the reason."""
    if not any(step_dir.iterdir()):
        return "empty step directory"
    mpath = step_dir / MANIFEST
    if not mpath.is_file():
        return f"no {MANIFEST} (the save did not complete)"
    try:
        manifest = json.loads(mpath.read_text())
        files = manifest["files"]
    except (ValueError, KeyError, TypeError) as e:
        return f"unreadable {MANIFEST} ({e})"
    if HOST not in files or not any(k.startswith(STATE + "/") for k in files):
        return f"{MANIFEST} lists no {HOST} or no {STATE}/ files"
    for rel, meta in sorted(files.items()):
        p = step_dir / rel
        if not p.is_file():
            return f"missing file {rel}"
        if p.stat().st_size != meta["bytes"]:
            return f"size mismatch in {rel} ({p.stat().st_size} bytes, manifest {meta['bytes']})"
        if sha256_file(p) != meta["sha256"]:
            return f"checksum mismatch in {rel}"
    return None


def _checkpointer():
    import orbax.checkpoint as ocp

    return ocp.PyTreeCheckpointer()


def save(ckpt_root: Path, chunk: int, runner: Any, host: dict[str, Any]) -> Path:
    """Save ``runner`` (any pytree of arrays) and the ``host`` dict as step ``chunk``."""
    ckpt_root.mkdir(parents=True, exist_ok=True)
    final = ckpt_root / step_name(chunk)
    if final.exists():
        raise CheckpointError(f"checkpoint {final} already exists")
    tmp = ckpt_root / (".tmp-" + step_name(chunk))
    if tmp.exists():
        shutil.rmtree(tmp)
    leaves = jax.tree.leaves(runner)
    infos = [_leaf_info(x) for x in leaves]
    arrays = {
        f"{i:05d}": _to_numpy(x) for i, (x, info) in enumerate(zip(leaves, infos, strict=True))
    }
    arrays = {k: v for k, v in arrays.items() if v.size > 0}
    tmp.mkdir()
    if not arrays:  # orbax needs at least one array; keep the layout uniform
        arrays = {"_empty": np.zeros((1,), np.int8)}
    _checkpointer().save(str((tmp / STATE).absolute()), arrays)
    body = {"format": FORMAT, "chunk": chunk, "host": host, "leaves": infos}
    (tmp / HOST).write_text(json.dumps(body, indent=1, sort_keys=True))
    write_manifest(tmp)
    tmp.rename(final)
    return final


def list_steps(ckpt_root: Path) -> list[tuple[int, Path]]:
    """(chunk, path) of every ``chunk_*`` directory, newest first."""
    if not ckpt_root.is_dir():
        return []
    out = []
    for p in ckpt_root.iterdir():
        m = _STEP_RE.match(p.name)
        if m and p.is_dir():
            out.append((int(m.group(1)), p))
    return sorted(out, reverse=True)


def _check_layout(step_dir: Path, template_leaves: list[Any], saved: list[dict[str, Any]]) -> None:
    want = [_leaf_info(x) for x in template_leaves]
    if len(want) != len(saved):
        raise CheckpointError(
            f"{step_dir.name} holds {len(saved)} state leaves, this configuration has {len(want)}"
        )
    for i, (w, s) in enumerate(zip(want, saved, strict=True)):
        if (w["shape"], w["dtype"], w["key_impl"]) != (s["shape"], s["dtype"], s["key_impl"]):
            raise CheckpointError(
                f"{step_dir.name}: leaf {i} is {s['dtype']}{s['shape']} on disk, "
                f"{w['dtype']}{w['shape']} in this configuration"
            )


def load(step_dir: Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """Restore step ``step_dir`` into the structure of ``template`` (abstract or concrete)."""
    import orbax.checkpoint as ocp

    body = json.loads((step_dir / HOST).read_text())
    leaves, treedef = jax.tree.flatten(template)
    _check_layout(step_dir, leaves, body["leaves"])
    item = {
        f"{i:05d}": jax.ShapeDtypeStruct(tuple(s["shape"]), np.dtype(s["dtype"]))
        for i, s in enumerate(body["leaves"])
        if int(np.prod(s["shape"], dtype=np.int64)) > 0
    }
    if not item:
        item = {"_empty": jax.ShapeDtypeStruct((1,), np.int8)}
    restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
    raw = _checkpointer().restore(
        str((step_dir / STATE).absolute()),
        args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args),
    )
    out = []
    for i, (tmpl, s) in enumerate(zip(leaves, body["leaves"], strict=True)):
        name = f"{i:05d}"
        value = raw[name] if name in raw else np.zeros(s["shape"], np.dtype(s["dtype"]))
        if _is_key(tmpl):
            value = jax.random.wrap_key_data(value, impl=s["key_impl"])
        else:
            value = jax.numpy.asarray(value)
        out.append(value)
    return jax.tree.unflatten(treedef, out), body["host"]


@dataclass
class Restored:
    """What :func:`restore_latest` found: the state (None if no good step), and its story."""

    chunk: int | None
    runner: Any
    host: dict[str, Any] | None
    path: Path | None
    problems: list[str] = field(default_factory=list)


def restore_latest(
    ckpt_root: Path, template: Any, report: Callable[[str], None] = print
) -> Restored:
    """Restore the newest checkpoint that verifies; report and skip every damaged newer one."""
    problems: list[str] = []
    for chunk, path in list_steps(ckpt_root):
        reason = verify(path)
        if reason is None:
            try:
                runner, host = load(path, template)
            except CheckpointError:
                raise
            except Exception as e:  # noqa: BLE001 - anything orbax raises means "damaged"
                reason = f"restore failed ({type(e).__name__}: {e})"
            else:
                if problems:
                    report(f"using the previous good checkpoint {path.name}")
                return Restored(chunk, runner, host, path, problems)
        msg = f"checkpoint {path} is damaged or partial: {reason}; skipping it"
        problems.append(msg)
        report(msg)
    return Restored(None, None, None, None, problems)


def prune(ckpt_root: Path, keep: int) -> list[Path]:
    """Delete every step older than the newest ``keep`` steps that have a manifest."""
    removed, good = [], 0
    for _, path in list_steps(ckpt_root):
        if good >= keep:
            shutil.rmtree(path)
            removed.append(path)
        elif (path / MANIFEST).is_file():
            good += 1
    for tmp in ckpt_root.glob(".tmp-chunk_*"):
        shutil.rmtree(tmp)
    return removed


def set_aside(ckpt_root: Path, after_chunk: int | None) -> list[Path]:
    """Rename every step newer than ``after_chunk`` (damaged ones) to ``damaged-chunk_*``.

    Called on resume, so the continued run can save those chunks again while the damaged
    files stay on disk for inspection.
    """
    moved = []
    for chunk, path in list_steps(ckpt_root):
        if after_chunk is None or chunk > after_chunk:
            target = ckpt_root / f"damaged-{path.name}"
            n = 1
            while target.exists():
                n += 1
                target = ckpt_root / f"damaged-{path.name}.{n}"
            path.rename(target)
            moved.append(target)
    return moved
