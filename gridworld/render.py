"""PNG pictures of the grid world (matplotlib, imported lazily; never imported by ``env.py``).

* :func:`render_observation`: every channel of one robot's egocentric observation beside the
  channels of the global state map.
* :func:`render_trajectories`: an episode's robot trajectories over the layout, with the robot
  collisions marked as red crosses (as in the paper's Fig. 5; lifting/rescue robots blue,
  pushing/throwing robots green as in its Fig. 7).

Both take numpy/jax arrays and a path, write the PNG and return the path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

LOCAL_CHANNELS = ("overhead (mist = 0)", "robots", "dist. to receptacle", "dist. from self")
LOCAL_CHANNELS_RESCUE = ("overhead (mist = 0)", "robots", "dist. from self")
INTENTION = "intention (others)"
TYPE_COLOURS = {"lifting": "tab:blue", "rescue": "tab:blue", "pushing": "tab:green"}
TYPE_COLOURS["throwing"] = "tab:olive"


# RGB per overhead map code: unknown, floor, obstacle, receptacle, cube.
CODE_COLOURS = np.array(
    [[0.75, 0.75, 0.75], [1.0, 1.0, 1.0], [0.25, 0.25, 0.25], [0.70, 0.90, 0.70], [1.0, 0.85, 0.1]],
    dtype=np.float32,
)


def code_image(codes: np.ndarray) -> np.ndarray:
    """f32[H, W, 3] RGB of a map of codes (an RGB input is returned unchanged)."""
    codes = np.asarray(codes)
    if codes.ndim == 3:
        return codes.astype(np.float32)
    idx = np.clip(np.rint(codes).astype(np.int64), 0, len(CODE_COLOURS) - 1)
    return CODE_COLOURS[idx]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def channel_names(n_channels: int, rescue: bool) -> list[str]:
    """Names of the C observation channels (rescue teams have no receptacle distance)."""
    base = list(LOCAL_CHANNELS_RESCUE if rescue else LOCAL_CHANNELS)
    names = base + [INTENTION] * max(0, n_channels - len(base))
    return names[:n_channels] + [f"channel {k}" for k in range(len(names), n_channels)]


def render_observation(
    obs: Any, path: str | Path, robot: int = 0, robot_types: tuple[str, ...] | None = None
) -> Path:
    """Write every channel of robot ``robot``'s local map beside the global state map.

    Args:
      obs: an ``Observation`` with ``local`` f32[N, S, S, C] and ``state`` f32[Hs, Ws, Cs]
        (a single environment, no batch axis).
      path: where to write the PNG.
      robot: which robot's local map.
      robot_types: the team (for titles; rescue teams have no receptacle-distance channel).
    """
    plt = _plt()
    local = np.asarray(obs.local)[robot]
    glob = np.asarray(obs.state)
    rescue = bool(robot_types) and all(t == "rescue" for t in robot_types)
    n_local, n_glob = local.shape[-1], glob.shape[-1]
    cols = max(n_local, n_glob)
    aspect = glob.shape[1] / glob.shape[0]
    fig, axes = plt.subplots(
        2,
        cols,
        figsize=(2.6 * cols, 2.6 + 2.6 / max(aspect, 1e-3) * min(aspect, 1.0) + 0.6),
        squeeze=False,
        constrained_layout=True,
    )
    kind = f" ({robot_types[robot]})" if robot_types else ""
    for row, (maps, names, label) in enumerate(
        (
            (local, channel_names(n_local, rescue), f"robot {robot}{kind}, egocentric"),
            (glob, channel_names(n_glob, rescue), "global state map"),
        )
    ):
        for k in range(cols):
            ax = axes[row, k]
            ax.set_xticks([])
            ax.set_yticks([])
            if k >= maps.shape[-1]:
                ax.axis("off")
                continue
            cmap = "viridis" if k == 0 else "magma"
            im = ax.imshow(maps[..., k], cmap=cmap, interpolation="nearest")
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
            ax.set_title(f"{label}\n{names[k]}" if k == 0 else names[k], fontsize=8)
    if local.shape[0] % 2 == 0:
        s = local.shape[0]
        axes[0, 0].plot([s / 2 - 0.5], [s / 2 - 0.5], marker="^", color="w", markersize=4)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_trajectories(
    background: np.ndarray,
    robot_rc: np.ndarray,
    collisions_rc: np.ndarray,
    path: str | Path,
    robot_types: tuple[str, ...] = (),
    title: str = "",
    segments_alive: np.ndarray | None = None,
    cubes_rc: np.ndarray | None = None,
) -> Path:
    """Write an episode's robot trajectories with robot collisions as red crosses.

    Args:
      background: [H, W] map codes (0 unknown, 1 floor, 2 obstacle, 3 receptacle; see
        ``constants``) or an RGB image f32[H, W, 3].
      robot_rc: f32[T, N, 2] (row, col) of every robot at each recorded step, in the
        background's cell coordinates.
      collisions_rc: f32[K, 2] (row, col) of every counted robot collision.
      path: where to write the PNG.
      robot_types: N type names, for colours and the legend.
      title: figure title.
      segments_alive: optional bool[T]; steps where it is False are not drawn.
      cubes_rc: optional f32[M, 2] cube cells to draw (e.g. at the start).
    """
    plt = _plt()
    robot_rc = np.asarray(robot_rc, dtype=np.float64)
    collisions_rc = np.asarray(collisions_rc, dtype=np.float64).reshape(-1, 2)
    if segments_alive is not None:
        robot_rc = robot_rc[np.asarray(segments_alive, dtype=bool)]
    rgb = code_image(background)
    h, w = rgb.shape[:2]
    fig, ax = plt.subplots(figsize=(6.0 * w / max(h, w) + 2.2, 6.0 * h / max(h, w) + 0.6))
    ax.imshow(rgb, interpolation="nearest")
    if cubes_rc is not None and np.size(cubes_rc):
        cubes = np.asarray(cubes_rc, dtype=np.float64).reshape(-1, 2)
        ax.plot(
            cubes[:, 1],
            cubes[:, 0],
            "s",
            color="gold",
            mec="k",
            mew=0.5,
            markersize=5,
            label="cubes at start",
        )
    seen: set[str] = set()
    for i in range(robot_rc.shape[1]):
        kind = robot_types[i] if i < len(robot_types) else "robot"
        colour = TYPE_COLOURS.get(kind, "tab:blue")
        label = None if kind in seen else f"{kind} trajectory"
        seen.add(kind)
        ax.plot(
            robot_rc[:, i, 1], robot_rc[:, i, 0], "-", color=colour, lw=1.0, alpha=0.7, label=label
        )
        ax.plot(robot_rc[0, i, 1], robot_rc[0, i, 0], "o", color=colour, markersize=4)
    if collisions_rc.size:
        ax.plot(
            collisions_rc[:, 1],
            collisions_rc[:, 0],
            "x",
            color="red",
            markersize=7,
            mew=2,
            label=f"robot collision ({collisions_rc.shape[0]})",
        )
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="upper left", fontsize=7, bbox_to_anchor=(1.0, 1.0))
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def collision_events(states: Any, decide: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """f32[K, 2] cells of the counted robot collisions of a recorded episode.

    A robot whose macro-action ended in a robot collision decides at the next step with its
    ``hit_robot`` flag still set (the flag is cleared when it starts its next macro-action), and
    it stands where the collision stopped it.
    """
    hit = np.asarray(states.hit_robot) & np.asarray(decide) & np.asarray(alive)[:, None]
    t, i = np.nonzero(hit)
    return np.asarray(states.pos)[t, i].astype(np.float64)


def render_episode(env: Any, record: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """Trajectory picture of a :func:`gridworld.evaluate.record_episode` recording.

    Only the first episode of the recording is drawn (steps where ``record["alive"]``).
    """
    states, alive = record["state"], np.asarray(record["alive"])
    valid = np.asarray(record.get("state_valid", alive))
    variant = int(np.asarray(states.variant)[0])
    codes = np.asarray(env.default_params.static_code)[variant]
    pos = np.asarray(states.pos)
    h = int(getattr(getattr(env, "static", None), "rows", codes.size // pos.shape[-1]))
    codes = codes.reshape(h, -1)
    hits = collision_events(states, record["decide"], valid)
    n_alive = int(alive.sum())
    info = record["info"]
    last = n_alive - 1
    summary = (
        f"{n_alive - 1} env steps, {float(info['clock_seconds'][last]):.1f} s simulated, "
        f"{int(info['cubes_delivered'][last])} cubes, "
        f"{int(info['robot_collisions'][last])} robot collisions"
    )
    return render_trajectories(
        codes,
        pos,
        hits,
        path,
        tuple(getattr(env, "robot_types", ())),
        f"{title}\n{summary}" if title else summary,
        segments_alive=valid,
        cubes_rc=np.asarray(states.cube_pos)[0],
    )
