"""Checkpoints, resume equality, damaged-checkpoint fallback and the non-finite-loss stop.

The CLI runs in-process against ``tests/fake_trainer.py`` (PRNG key, parameters, ring
buffer and counters in its runner state, so a resume that lost any of them would diverge).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import fake_trainer
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import checkpoint as ckpt
from experiments import train as cli

# 6 chunks of 4 iterations (≥ 2·4 decisions each: 6 chunks reach 48 ≤ decisions < 60·…)
BASE = ["--steps", "150", "--chunk", "4", "--seeds", "2", "--eval-every", "2",
        "--eval-episodes", "3", "--checkpoint-every", "2", "--keep-checkpoints", "5",
        "--set", "train.n_envs=3", "--no-progress"]  # fmt: skip
WALL = ("wall_s", "steps_per_s")


class Killed(KeyboardInterrupt):
    """Raised from the chunk hook: the process 'dies' there."""


def kill_at(chunk: int, stage: str):
    def hook(c: int, s: str) -> None:
        if (c, s) == (chunk, stage):
            raise Killed

    return hook


def deterministic(root: Path) -> dict[str, list[dict]]:
    out = {}
    for p in sorted((root / "metrics").glob("*.jsonl")):
        rows = [json.loads(x) for x in p.read_text().splitlines()]
        out[p.name] = [{k: v for k, v in r.items() if k not in WALL} for r in rows]
    final = json.loads((root / "final_eval.json").read_text())
    out["final"] = [final["members"], final["pooled"]]
    return out


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("full") / "run"
    assert cli.main([*BASE, "--out", str(root)], backend=fake_trainer) == 0
    return root


def test_resume_after_kill_equals_uninterrupted(uninterrupted, tmp_path, capsys):
    root = tmp_path / "run"
    # dies after chunk 5's metrics were written, before any chunk-5 checkpoint (every 2 chunks):
    # the resume must restart from chunk 4 and drop chunk 5's rows
    rc = cli.main([*BASE, "--out", str(root)], backend=fake_trainer, on_chunk=kill_at(5, "logged"))
    assert rc == 130
    assert json.loads((root / "status.json").read_text())["state"] == "interrupted"
    rows = (root / "metrics" / "seed0.jsonl").read_text().splitlines()
    assert json.loads(rows[-1])["chunk"] == 5
    assert not (root / "final_eval.json").exists()
    assert cli.main(["--resume", str(root), "--no-progress"], backend=fake_trainer) == 0
    assert "resuming from" in capsys.readouterr().err
    got, want = deterministic(root), deterministic(uninterrupted)
    assert got == want
    assert len(want["seed0.jsonl"]) >= 6


def _damage(step: Path, how: str) -> None:
    if how == "flip_bytes":
        data = max(
            (p for p in (step / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size
        )
        raw = bytearray(data.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        data.write_bytes(bytes(raw))
    elif how == "no_manifest":
        (step / ckpt.MANIFEST).unlink()
    elif how == "truncated":
        host = step / ckpt.HOST
        host.write_bytes(host.read_bytes()[:10])


@pytest.mark.parametrize("how", ["flip_bytes", "no_manifest", "truncated", "empty_dir"])
def test_damaged_latest_checkpoint_falls_back(uninterrupted, tmp_path, how):
    root = tmp_path / "run"
    shutil.copytree(uninterrupted, root)
    steps = ckpt.list_steps(root / "checkpoints")
    (latest_chunk, latest), (prev_chunk, _) = steps[0], steps[1]
    if how == "empty_dir":  # an empty newer step directory (orbax would take it as the latest)
        latest = root / "checkpoints" / ckpt.step_name(latest_chunk + 1)
        latest.mkdir()
        prev_chunk = latest_chunk
    else:
        _damage(latest, how)
    reason = ckpt.verify(latest)
    assert reason is not None
    from experiments import settings as st
    from experiments.program import Program

    program = Program(json.loads((root / "config.json").read_text()), fake_trainer)
    messages: list[str] = []
    found = ckpt.restore_latest(root / "checkpoints", program.template(), messages.append)
    assert found.chunk == prev_chunk
    assert str(latest) in messages[0] and "damaged or partial" in messages[0]
    expected = {"flip_bytes": "checksum mismatch", "no_manifest": "MANIFEST.json"}
    expected |= {"truncated": "size mismatch", "empty_dir": "empty step"}
    assert expected[how] in messages[0]
    assert "previous good checkpoint" in messages[-1]
    del st


def test_resume_from_damaged_checkpoint_still_matches(uninterrupted, tmp_path, capsys):
    root = tmp_path / "run"
    rc = cli.main([*BASE, "--out", str(root)], backend=fake_trainer, on_chunk=kill_at(4, "saved"))
    assert rc == 130
    _damage(ckpt.list_steps(root / "checkpoints")[0][1], "flip_bytes")  # chunk 4 -> use chunk 2
    assert cli.main(["--resume", str(root), "--no-progress"], backend=fake_trainer) == 0
    err = capsys.readouterr().err
    assert "checksum mismatch" in err and "chunk_000002" in err
    assert deterministic(root) == deterministic(uninterrupted)


@pytest.mark.parametrize(
    ("extra", "who", "bad_chunk", "kept"),
    [
        # 4 iterations per chunk: 0-based iteration 9 is the second of chunk 3; 1 and 2 were saved
        (
            ["--set", "train.nan_at_iteration=9"],
            "setting 0 (default) seed 0 at iteration 2",
            3,
            [2, 1],
        ),
        # lr=1e30 diverges inside the first chunk, before anything could be saved
        (["--sweep", "lr=0.01,1e30"], "setting 1 (lr=1e+30) seed 0", 1, []),
    ],
)
def test_nonfinite_loss_stops_with_last_good_checkpoint(
    tmp_path, capsys, extra, who, bad_chunk, kept
):
    root = tmp_path / "run"
    argv = [*BASE, "--checkpoint-every", "1", "--out", str(root), *extra]
    assert cli.main(argv, backend=fake_trainer) == cli.EXIT_NONFINITE
    err = capsys.readouterr().err
    assert "non-finite loss" in err and who in err, err
    status = json.loads((root / "status.json").read_text())
    assert status["state"] == "failed" and status["reason"] == "nonfinite"
    assert status["chunk"] == bad_chunk and f"in chunk {bad_chunk}" in err
    steps = ckpt.list_steps(root / "checkpoints")
    assert [s for s, _ in steps] == kept
    if kept:
        assert ckpt.verify(steps[0][1]) is None and f"last good checkpoint: {steps[0][1]}" in err
    else:
        assert "last good checkpoint: none (no checkpoint was saved yet)" in err


def test_save_load_roundtrip_keys_and_odd_leaves(tmp_path):
    tree = {
        "key": jax.random.split(jax.random.key(3), 4),
        "f": jnp.linspace(0, 1, 7, dtype=jnp.float32),
        "b": jnp.array([True, False]),
        "i": jnp.int32(5),
        "empty": jnp.zeros((0, 3)),
        "nested": (jnp.ones((2, 2), jnp.bfloat16), jnp.uint8(7)),
    }
    ckpt.save(tmp_path, 1, tree, {"x": 1})
    assert ckpt.verify(tmp_path / "chunk_000001") is None
    back, host = ckpt.load(tmp_path / "chunk_000001", jax.eval_shape(lambda: tree))
    assert host == {"x": 1}
    assert jax.random.key_impl(back["key"]) == jax.random.key_impl(tree["key"])
    np.testing.assert_array_equal(
        jax.random.key_data(back["key"]), jax.random.key_data(tree["key"])
    )
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(tree), strict=True):
        if not jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = {"f": jnp.zeros(8, jnp.float32)}
    with pytest.raises(ckpt.CheckpointError, match="leaves"):
        ckpt.load(tmp_path / "chunk_000001", other)
    with pytest.raises(ckpt.CheckpointError, match="already exists"):
        ckpt.save(tmp_path, 1, tree, {})


def test_prune_keeps_newest(tmp_path):
    for c in range(1, 5):
        ckpt.save(tmp_path, c, {"a": jnp.arange(3)}, {})
    ckpt.prune(tmp_path, 2)
    assert [c for c, _ in ckpt.list_steps(tmp_path)] == [4, 3]


REAL = ["--steps", "100", "--chunk", "8", "--seeds", "2", "--eval-every", "2",
        "--eval-episodes", "2", "--checkpoint-every", "1", "--no-progress",
        "--set", "train.n_envs=2", "--set", "learner.replay.capacity=64",
        "--set", "learner.replay.batch_size=8", "--set", "train.learning_starts=16",
        "--set", "train.eval_max_steps=40", "--set", "network.trunk_channels=8",
        "--set", "network.state_embed_dim=16"]  # fmt: skip


@pytest.mark.slow
def test_real_trainer_resume_equals_uninterrupted(tmp_path):
    """The same kill-and-resume check on the real trainer (qrainbow_jax.train, 4L-SmallEmpty)."""
    from experiments import backend

    full, cut = tmp_path / "full", tmp_path / "cut"
    assert cli.main([*REAL, "--out", str(full)], backend=backend) == 0
    rc = cli.main([*REAL, "--out", str(cut)], backend=backend, on_chunk=kill_at(3, "logged"))
    assert rc == 130
    assert cli.main(["--resume", str(cut), "--no-progress"], backend=backend) == 0
    assert deterministic(cut) == deterministic(full)


# ------------------------------------------------------------------ real kills (SIGKILL)

_KILL_DRIVER = """
import json, os, signal, sys
import fake_trainer
from experiments import checkpoint, train
argv, chunk, stage = json.loads(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
def die():
    os.kill(os.getpid(), signal.SIGKILL)
hook = None
if stage == "writing":  # inside checkpoint.save: the arrays are written, the manifest is not
    write_manifest = checkpoint.write_manifest
    def manifest(step_dir):
        if step_dir.name.endswith(checkpoint.step_name(chunk)):
            die()
        return write_manifest(step_dir)
    checkpoint.write_manifest = manifest
else:
    def hook(c, s):
        if (c, s) == (chunk, stage):
            die()
train.main(argv, backend=fake_trainer, on_chunk=hook)
"""


def _killed_run(root: Path, chunk: int, stage: str) -> None:
    """``experiments.train`` (test double) in a subprocess that SIGKILLs itself at ``chunk``."""
    repo = Path(__file__).parents[1]
    argv = [*BASE, "--out", str(root)]
    cmd = [sys.executable, "-c", _KILL_DRIVER, json.dumps(argv), str(chunk), stage]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(repo), str(repo / "tests")]))
    proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == -signal.SIGKILL, proc.stderr


@pytest.mark.parametrize(("chunk", "stage"), [(3, "logged"), (4, "writing")])
def test_sigkilled_run_resumes_to_the_uninterrupted_metrics(
    uninterrupted, tmp_path, capsys, chunk, stage
):
    """Killed between chunks (chunk 3 logged, its checkpoint not due) or while chunk 4's
    checkpoint is being written: the resume starts from chunk 2's checkpoint, cuts the logs
    back to it, and ends with the metrics of a run that was never interrupted."""
    root = tmp_path / "run"
    _killed_run(root, chunk, stage)
    assert json.loads((root / "status.json").read_text())["state"] != "finished"
    assert cli.main(["--resume", str(root), "--no-progress"], backend=fake_trainer) == 0
    err = capsys.readouterr().err
    assert "resuming from" in err and "chunk_000002 (chunk 2)" in err, err
    assert deterministic(root) == deterministic(uninterrupted)
    assert not list((root / "checkpoints").glob(".tmp-*"))


def test_sigkilled_before_any_checkpoint_restarts_cleanly_and_says_so(
    uninterrupted, tmp_path, capsys
):
    root = tmp_path / "run"
    _killed_run(root, 2, "writing")  # the first checkpoint (chunk 2) never completes
    assert cli.main(["--resume", str(root), "--no-progress"], backend=fake_trainer) == 0
    assert "no complete checkpoint" in capsys.readouterr().err
    assert deterministic(root) == deterministic(uninterrupted)
