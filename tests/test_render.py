"""PNG pictures: the observation panel and the trajectory plot are written and look sane."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from gridworld import render

matplotlib = pytest.importorskip("matplotlib")


def _png_size(path):
    from matplotlib import image

    return image.imread(path).shape


def test_render_observation_writes_png(tmp_path):
    rng = np.random.default_rng(0)
    obs = SimpleNamespace(
        local=rng.random((4, 24, 24, 5), dtype=np.float32),
        state=rng.random((12, 24, 5), dtype=np.float32),
    )
    path = render.render_observation(
        obs, tmp_path / "obs.png", robot=2, robot_types=("lifting",) * 4
    )
    h, w, _ = _png_size(path)
    assert path.exists() and w > 2 * h  # five panels wide, two rows


def test_render_trajectories_marks_collisions(tmp_path):
    t = np.linspace(0, 1, 50)
    rc = np.stack(
        [np.stack([2 + 8 * t, 3 + 18 * t], -1), np.stack([10 - 8 * t, 20 - 15 * t], -1)], 1
    )
    background = np.ones((12, 24), np.float32)
    background[:, 0] = 2.0
    path = render.render_trajectories(
        background, rc, np.array([[6.0, 12.0]]), tmp_path / "traj.png", ("lifting", "pushing"), "t"
    )
    img = _png_size(path)
    assert img[0] > 100 and img[1] > 100
    # Red crosses are drawn in pure-ish red.
    from matplotlib import image

    rgb = image.imread(path)[..., :3]
    red = (rgb[..., 0] > 0.8) & (rgb[..., 1] < 0.2) & (rgb[..., 2] < 0.2)
    assert red.sum() > 20


def test_channel_names():
    assert render.channel_names(5, rescue=False)[-1].startswith("intention")
    assert "dist. to receptacle" not in render.channel_names(4, rescue=True)


def test_env_module_does_not_import_matplotlib():
    code = "import sys, gridworld.env; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f"gridworld.env not importable yet: {out.stderr[-200:]}")
    assert out.stdout.strip() == "False"


def test_render_real_observation(tmp_path):
    import jax

    import gridworld

    env = gridworld.make("4L-SmallEmpty")
    obs, _ = jax.jit(env.reset)(jax.random.key(0), env.default_params)
    path = render.render_observation(obs, tmp_path / "o.png", 1, env.robot_types)
    assert path.stat().st_size > 10_000


@pytest.mark.slow
def test_render_recorded_episode(tmp_path):
    import jax

    import gridworld
    from gridworld import evaluate, policies

    env = gridworld.make("4L-SmallEmpty")
    rec = evaluate.record_episode(env, policies.scripted_policy, jax.random.key(0), None, 120)
    valid = rec["state_valid"]
    hits = render.collision_events(rec["state"], rec["decide"], valid)
    last = int(valid.sum()) - 1
    # Every counted robot collision is one cross (the step that ends the episode excepted).
    assert len(hits) == int(rec["info"]["robot_collisions"][last])
    path = render.render_episode(env, rec, tmp_path / "traj.png", title="4L-SmallEmpty")
    assert path.stat().st_size > 10_000
