"""Host-side (numpy/scipy) precomputation of every lookup table the jitted env uses.

Everything is computed once per layout variant when an env is made: configuration spaces,
all-pairs shortest-path distances, nearest-free-cell indices, the distance-to-receptacle field,
line-of-sight bits for the camera, spawn masks, and the egocentric crop tables. The results
are plain numpy arrays; ``env.py`` turns them into ``EnvParams`` leaves.

Grids are (rows, cols) = (H, W), row 0 at the top (largest y); flat cell index = row * W + col.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from gridworld import constants, layouts


@dataclass(frozen=True)
class VariantGrids:
    """Rasterised geometry of one layout variant (all bool[H, W])."""

    obstacle: np.ndarray
    receptacle: np.ndarray  # drawn receptacle square (map code 3)
    deliver: np.ndarray  # cells whose centre passes the delivery test
    robot_region: np.ndarray  # robot spawn region, already shrunk by the robot radius
    cube_region: np.ndarray  # cube spawn region, already shrunk by half a cube
    receptacle_cell: tuple[int, int] | None  # cell of the receptacle centre (None: rescue)


def layout_variants(
    name: str, cells_per_metre: int, radius: float, rescue: bool = False
) -> list[VariantGrids]:
    """Every snapped-offset variant of layout ``name`` (see ``layouts.offset_choices``)."""
    out = []
    for x0, y0 in layouts.offset_choices(name):
        geo = layouts.layout_geometry(name, x0, y0, with_receptacle=not rescue)
        x, y = layouts.cell_centres(geo, cells_per_metre)
        obstacle = geo.is_obstacle(x, y)
        deliver = geo.is_delivered(x, y)
        rec = geo.receptacle
        receptacle = rec.contains(x, y) if rec is not None else np.zeros_like(obstacle)
        rec_cell = None
        if rec is not None:
            r, c = layouts.world_to_cell(
                (rec.x_min + rec.x_max) / 2, (rec.y_min + rec.y_max) / 2, geo, cells_per_metre
            )
            rec_cell = (int(r), int(c))
        out.append(
            VariantGrids(
                obstacle=obstacle,
                receptacle=receptacle,
                deliver=deliver,
                robot_region=geo.robot_region.shrunk(radius).contains(x, y) & ~obstacle,
                cube_region=geo.cube_region.shrunk(constants.CUBE_SIZE / 2).contains(x, y)
                & ~obstacle
                & ~deliver,
                receptacle_cell=rec_cell,
            )
        )
    return out


def grid_variant(rows: list[str]) -> VariantGrids:
    """A variant from an ASCII drawing: '#' obstacle, '.' floor, 'R' receptacle (delivers).

    Robots may spawn on any floor cell and cubes on any floor cell outside the receptacle.
    """
    arr = np.array([list(r) for r in rows])
    if arr.ndim != 2 or not np.isin(arr, ["#", ".", "R"]).all():
        raise ValueError("grid rows must have equal length and use only '#', '.', 'R'")
    obstacle, rec = arr == "#", arr == "R"
    rec_cell = None
    if rec.any():
        rr, cc = np.nonzero(rec)
        rec_cell = (int(np.round(rr.mean())), int(np.round(cc.mean())))
    return VariantGrids(obstacle, rec, rec, ~obstacle, ~obstacle & ~rec, rec_cell)


def configuration_space(obstacle: np.ndarray, radius_cells: int) -> np.ndarray:
    """bool[H, W]: free when in the room and no obstacle (or outside) within the disc."""
    if radius_cells <= 0:
        return ~obstacle
    k = radius_cells
    padded = np.pad(obstacle, k, constant_values=True)
    yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
    disc = yy**2 + xx**2 <= k * k
    return ~ndimage.binary_dilation(padded, structure=disc)[k:-k, k:-k]


def all_pairs(free: np.ndarray) -> np.ndarray:
    """u16[n, n] 8-connected shortest-path costs (70 straight, 99 diagonal) between free cells.

    Rows of non-free cells and unreachable pairs hold ``UNREACHABLE``.
    """
    h, w = free.shape
    n = h * w
    idx = np.arange(n).reshape(h, w)
    src, dst, cost = [], [], []
    for (dr, dc), c in zip(
        constants.HEADING_DELTAS[:4], constants.HEADING_STEP_COST[:4], strict=True
    ):
        a = free[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)]
        b = free[max(0, dr) : h + min(0, dr), max(0, dc) : w + min(0, dc)]
        ia = idx[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)]
        ib = idx[max(0, dr) : h + min(0, dr), max(0, dc) : w + min(0, dc)]
        ok = a & b
        src.append(ia[ok])
        dst.append(ib[ok])
        cost.append(np.full(ok.sum(), c, dtype=np.float64))
    graph = sparse.csr_matrix(
        (np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)
    )
    out = np.full((n, n), constants.UNREACHABLE, dtype=np.uint16)
    rows = np.flatnonzero(free.ravel())
    if rows.size:
        d = csgraph.dijkstra(graph, directed=False, indices=rows)
        d[~np.isfinite(d)] = constants.UNREACHABLE
        if d.max() > constants.UNREACHABLE:
            raise ValueError("grid too large for u16 path costs")
        out[rows] = np.rint(d).astype(np.uint16)
    return out


def nearest_free(free: np.ndarray) -> np.ndarray:
    """i32[n]: flat index of the nearest free cell of every cell (itself when free)."""
    h, w = free.shape
    if not free.any():
        return np.arange(h * w, dtype=np.int32)
    _, (ri, ci) = ndimage.distance_transform_edt(~free, return_indices=True)
    return (ri * w + ci).astype(np.int32).ravel()


def receptacle_field(
    dist: np.ndarray, nearest: np.ndarray, free: np.ndarray, cell: tuple[int, int] | None, res: int
) -> np.ndarray:
    """f32[n] shortest-path metres to the receptacle centre; off-C-space cells use their
    nearest free cell plus the straight distance to it; unreachable cells get the maximum."""
    h, w = free.shape
    n = h * w
    if cell is None:
        return np.zeros(n, dtype=np.float32)
    src = nearest[cell[0] * w + cell[1]]
    row = dist[src].astype(np.float64)
    ok = row < constants.UNREACHABLE
    metres = row / (constants.COST_STRAIGHT * res)
    rr, cc = np.divmod(np.arange(n), w)
    nr, nc = np.divmod(nearest, w)
    extra = np.hypot(rr - nr, cc - nc) / res
    out = metres[nearest] + extra
    reach = ok[nearest]
    top = out[reach].max() if reach.any() else 0.0
    return np.where(reach, out, top).astype(np.float32)


def line_of_sight(obstacle: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """u8[n, ceil(n/8)] packed bits: target visible from source centre (walls occlude).

    A target is visible when the straight segment between cell centres crosses no obstacle
    cell other than the target itself. Only rows in ``sources`` (bool[n]) are computed.
    """
    h, w = obstacle.shape
    n = h * w
    rr, cc = np.divmod(np.arange(n), w)
    n_samples = int(2 * max(h, w)) + 2
    t = (np.arange(1, n_samples) / n_samples)[:, None]
    obst = obstacle.ravel()
    out = np.zeros((n, (n + 7) // 8), dtype=np.uint8)
    for s in np.flatnonzero(sources):
        sr, sc = rr[s], cc[s]
        pr = np.floor(sr + 0.5 + t * (rr - sr)).astype(np.int64)
        pc = np.floor(sc + 0.5 + t * (cc - sc)).astype(np.int64)
        p = pr * w + pc
        hit = obst[p] & (p != np.arange(n)[None, :]) & (p != s)
        out[s] = np.packbits(~hit.any(axis=0), bitorder="little")
    return out


def camera_stencil(h: int, w: int, res: int) -> np.ndarray:
    """bool[8, 2H-1, 2W-1]: floor cells inside the camera trapezoid, by relative offset.

    Entry [k, H-1+dr, W-1+dc] is the cell (dr, dc) away from a robot with heading k.
    """
    dr, dc = np.mgrid[-(h - 1) : h, -(w - 1) : w]
    dx, dy = dc / res, -dr / res
    out = np.zeros((8, 2 * h - 1, 2 * w - 1), dtype=bool)
    for k in range(8):
        th = k * np.pi / 4
        fwd = dx * np.cos(th) + dy * np.sin(th) - constants.CAMERA_AHEAD
        lat = -dx * np.sin(th) + dy * np.cos(th)
        half = constants.VIEW_HALF_WIDTH0 + constants.VIEW_HALF_WIDTH_SLOPE * fwd
        out[k] = (fwd >= constants.VIEW_NEAR) & (fwd <= constants.VIEW_FAR) & (np.abs(lat) <= half)
    return out


def crop_offsets(s: int) -> np.ndarray:
    """i32[8, S, S, 2]: (drow, dcol) of the world cell under pixel (i, j) for each heading.

    Pixel (i, j) is the robot-frame point right = j - S/2, forward = S/2 - i (cells), so the
    robot sits at pixel (S/2, S/2) facing up. Nearest-neighbour rotation.
    """
    i, j = np.mgrid[0:s, 0:s]
    right, fwd = j - s // 2, s // 2 - i
    out = np.zeros((8, s, s, 2), dtype=np.int32)
    for k in range(8):
        th = k * np.pi / 4
        dx = right * np.sin(th) + fwd * np.cos(th)
        dy = -right * np.cos(th) + fwd * np.sin(th)
        out[k, ..., 0] = np.floor(-dy + 0.5 + 1e-9)
        out[k, ..., 1] = np.floor(dx + 0.5 + 1e-9)
    return out


def inverse_crop(offsets: np.ndarray) -> np.ndarray:
    """i32[8, 2S+1, 2S+1]: pixel index i*S + j whose cell is nearest to each (dr, dc) offset."""
    s = offsets.shape[1]
    dr, dc = np.mgrid[-s : s + 1, -s : s + 1]
    out = np.zeros((8, 2 * s + 1, 2 * s + 1), dtype=np.int32)
    for k in range(8):
        th = k * np.pi / 4
        dx, dy = dc, -dr
        right = dx * np.sin(th) - dy * np.cos(th)
        fwd = dx * np.cos(th) + dy * np.sin(th)
        i0 = np.floor(s // 2 - fwd + 0.5).astype(int)
        j0 = np.floor(right + s // 2 + 0.5).astype(int)
        best = np.full(dr.shape, np.inf)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                i = np.clip(i0 + di, 0, s - 1)
                j = np.clip(j0 + dj, 0, s - 1)
                off = offsets[k, i, j]
                err = (off[..., 0] - dr) ** 2 + (off[..., 1] - dc) ** 2
                err = err + 1e-3 * ((i - i0) ** 2 + (j - j0) ** 2)
                better = err < best
                best = np.where(better, err, best)
                out[k] = np.where(better, i * s + j, out[k])
    return out
