"""Shortest-path motion plans of the reference (docs/simulation.md §4.1), on a fine grid.

The physics reference plans the way pybullet's reference does, at its 96 px/m map resolution,
with full knowledge of the static layout (this environment checks dynamics, not partial
observation): configuration space = room shrunk by the 3 cm half-width, minus obstacle cells
dilated by floor(RADIUS·96) px; a straight-line shortcut when the Bresenham line is clear in the
thin C-space (interior obstacles dilated by 3 px); otherwise an 8-connected Dijkstra path
(edge costs 1 and √2) between the nearest free cells, pruned by line of sight; the last segment
shortened by the stand-off EE + half a cube.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from gridworld.layouts import CUBE_SIZE, LayoutGeometry, layout_geometry, rasterise_obstacles
from gridworld.physics.world import HALF_WIDTH, end_effector_x, robot_radius

PLAN_CELLS_PER_METRE = 96  # the reference's map resolution
THIN_DILATION_PX = math.ceil(HALF_WIDTH * PLAN_CELLS_PER_METRE)


@dataclass(frozen=True)
class Plan:
    """Waypoints (f64[k, 2], the first is the start) and their headings (f64[k])."""

    positions: np.ndarray
    headings: np.ndarray
    target: np.ndarray  # the end-effector target point T


@dataclass(frozen=True)
class PlanningGrid:
    """C-space and graph of one layout variant for one robot type, at 96 px/m."""

    free: np.ndarray  # bool[rows, cols] robot C-space
    thin_free: np.ndarray  # bool[rows, cols] free for the straight-line shortcut
    nearest: np.ndarray  # i64[2, rows, cols] index of the nearest free cell
    graph: object  # scipy sparse matrix of the 8-connected free cells
    receptacle_distance: np.ndarray  # f64[rows, cols] metres, unreachable set to the max
    res: int
    rows: int
    cols: int

    def cell(self, point: np.ndarray) -> tuple[int, int]:
        """(row, col) of a world point, clipped to the grid."""
        row = int(np.floor(self.rows / 2 - self.res * point[1]))
        col = int(np.floor(self.cols / 2 + self.res * point[0]))
        return min(max(row, 0), self.rows - 1), min(max(col, 0), self.cols - 1)

    def centre(self, row: int, col: int) -> np.ndarray:
        return np.array(
            [(col + 0.5 - self.cols / 2) / self.res, (self.rows / 2 - row - 0.5) / self.res]
        )

    def nearest_free(self, point: np.ndarray) -> tuple[int, int]:
        row, col = self.cell(point)
        return int(self.nearest[0, row, col]), int(self.nearest[1, row, col])

    def distance_to_receptacle(self, point: np.ndarray) -> float:
        """Shortest-path metres from ``point`` (snapped to C-space) to the receptacle."""
        return float(self.receptacle_distance[self.nearest_free(point)])


def _room_mask(rows: int, cols: int, geometry: LayoutGeometry, res: int) -> np.ndarray:
    """Centred rectangle of the room shrunk by the half-width (even-ceil sizes, as the ref.)."""
    h = 2 * math.ceil((geometry.width - 2 * HALF_WIDTH) * res / 2)
    w = 2 * math.ceil((geometry.length - 2 * HALF_WIDTH) * res / 2)
    mask = np.zeros((rows, cols), dtype=bool)
    r0, c0 = (rows - h) // 2, (cols - w) // 2
    mask[r0 : r0 + h, c0 : c0 + w] = True
    return mask


def _grid_graph(free: np.ndarray) -> coo_matrix:
    """Symmetric sparse graph of 8-connected free cells, edge costs 1 and √2 (in cells)."""
    rows, cols = free.shape
    r, c = np.nonzero(free)
    src, dst, cost = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r2, c2 = r + dr, c + dc
        ok = (r2 < rows) & (c2 >= 0) & (c2 < cols)
        ok[ok] = free[r2[ok], c2[ok]]
        a, b = r[ok] * cols + c[ok], r2[ok] * cols + c2[ok]
        src += [a, b]
        dst += [b, a]
        cost += [np.full(a.size, math.hypot(dr, dc))] * 2
    s, d, w = np.concatenate(src), np.concatenate(dst), np.concatenate(cost)
    return coo_matrix((w, (s, d)), shape=(rows * cols, rows * cols)).tocsr()


@cache
def planning_grid(
    name: str, offsets: tuple[float, float], robot_type: str, with_receptacle: bool
) -> PlanningGrid:
    """The cached planning grid of layout ``name`` at ``offsets`` for ``robot_type``."""
    geometry = layout_geometry(name, *offsets, with_receptacle=with_receptacle)
    res = PLAN_CELLS_PER_METRE
    occupied = rasterise_obstacles(geometry, res)
    rows, cols = occupied.shape
    room = _room_mask(rows, cols, geometry, res)
    clearance = ndimage.distance_transform_edt(~occupied)
    free = room & (clearance > math.floor(robot_radius(robot_type) * res))
    thin_free = ~(room & occupied) & (
        ndimage.distance_transform_edt(~(room & occupied)) > THIN_DILATION_PX
    )
    _, nearest = ndimage.distance_transform_edt(~free, return_indices=True)
    graph = _grid_graph(free)
    grid = PlanningGrid(free, thin_free, nearest, graph, np.zeros(0), res, rows, cols)
    return PlanningGrid(
        free, thin_free, nearest, graph, _receptacle_distance(grid, geometry), res, rows, cols
    )


def _receptacle_distance(grid: PlanningGrid, geometry: LayoutGeometry) -> np.ndarray:
    if geometry.receptacle is None:
        return np.zeros((grid.rows, grid.cols))
    box = geometry.receptacle
    centre = np.array([(box.x_min + box.x_max) / 2, (box.y_min + box.y_max) / 2])
    row, col = grid.nearest_free(centre)
    dist = dijkstra(grid.graph, indices=row * grid.cols + col).reshape(grid.rows, grid.cols)
    finite = np.isfinite(dist)
    dist[~finite] = dist[finite].max()
    return dist / grid.res


def _bresenham_clear(mask: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    n = max(abs(b[0] - a[0]), abs(b[1] - a[1])) + 1
    rr = np.rint(np.linspace(a[0], b[0], n)).astype(int)
    cc = np.rint(np.linspace(a[1], b[1], n)).astype(int)
    return bool(mask[rr, cc].all())


def _cell_path(grid: PlanningGrid, start: tuple[int, int], goal: tuple[int, int]) -> list:
    s, g = start[0] * grid.cols + start[1], goal[0] * grid.cols + goal[1]
    _, pred = dijkstra(grid.graph, indices=s, return_predecessors=True)
    if s != g and pred[g] < 0:
        return [start]  # unreachable: stay (the reference plans on its snapped cells too)
    path = [g]
    while path[-1] != s:
        path.append(int(pred[path[-1]]))
    return [divmod(k, grid.cols) for k in reversed(path)]


def _prune(grid: PlanningGrid, cells: list) -> list:
    """Greedy line-of-sight pruning of a cell path in the robot's C-space."""
    kept, i = [cells[0]], 0
    while i < len(cells) - 1:
        j = len(cells) - 1
        while j > i + 1 and not _bresenham_clear(grid.free, cells[i], cells[j]):
            j -= 1
        kept.append(cells[j])
        i = j
    return kept


def waypoints(grid: PlanningGrid, start: np.ndarray, target: np.ndarray) -> list[np.ndarray]:
    """Waypoint positions from ``start`` to the end-effector target, before the stand-off."""
    a, b = grid.cell(start), grid.cell(target)
    if _bresenham_clear(grid.thin_free, a, b):
        return [start.copy(), target.copy()]
    cells = _prune(grid, _cell_path(grid, grid.nearest_free(start), grid.nearest_free(target)))
    points = [grid.centre(*c) for c in cells]
    points[0], points[-1] = start.copy(), target.copy()
    if len(points) == 1:
        points.append(target.copy())
    return points


def plan(
    grid: PlanningGrid, robot_type: str, start: np.ndarray, heading: float, target: np.ndarray
) -> Plan:
    """Waypoints and headings that bring the robot's front half a cube short of ``target``."""
    pts = waypoints(grid, np.asarray(start, float), np.asarray(target, float))
    heads = [heading]
    for p, q in zip(pts[:-1], pts[1:], strict=True):
        heads.append(math.atan2(q[1] - p[1], q[0] - p[0]))
    standoff = end_effector_x(robot_type) + CUBE_SIZE / 2
    signed = float(np.linalg.norm(pts[-1] - pts[-2])) - standoff
    h = heads[-1]
    pts[-1] = pts[-2] + signed * np.array([math.cos(h), math.sin(h)])
    if len(pts) > 2 and signed < 0:  # avoid backing up to reach the last waypoint
        pts[-2] = pts[-1]
        d = pts[-2] - pts[-3]
        heads[-2] = math.atan2(d[1], d[0])
    return Plan(np.array(pts), np.array(heads), np.asarray(target, float).copy())
