"""The six Spatial Intention Maps layouts, defined once in metres.

World frame (as in the reference): origin at the room centre, x to the right along the room's
length L = 1.0 m, y up along its width W (0.5 m small, 1.0 m large). Everything here is plain
Python/numpy so that both the grid world (which rasterises it) and the pymunk reference
environment (which builds static shapes from it) use the same geometry.

Per-episode random offsets (x0, y0) are drawn from a finite set of snapped values (multiples of
``offset_step`` inside the reference's ranges) so that shortest-path tables can be precomputed
once per layout variant; see ``offset_choices``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

LAYOUTS = ("SmallEmpty", "SmallDivider", "LargeEmpty", "LargeDoors", "LargeTunnels", "LargeRooms")

ROOM_LENGTH = 1.0
WALL_HEIGHT = 0.10
CUBE_SIZE = 0.044
RECEPTACLE_SIZE = 0.15
# Delivery test on a cube centre: x > 0.425 - 0.053 and y > (W/2 - 0.075) - 0.053 (one-sided).
DELIVERY_MARGIN = (RECEPTACLE_SIZE - CUBE_SIZE) / 2
# Corner fillet in corner-relative coordinates (u along one wall, v along the other, both into
# the free space): the region between the two walls and this three-chord polyline.
FILLET_POLYLINE = ((0.0, 0.1007), (0.0191, 0.0545), (0.0545, 0.0191), (0.1007, 0.0))
# Default snap of the random divider offsets: one cell at the default 24 cells/m.
DEFAULT_OFFSET_STEP = 1.0 / 24.0

# Reference ranges of the per-episode offsets (uniform in the reference).
OFFSET_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "SmallEmpty": {},
    "SmallDivider": {"x0": (-0.10, 0.10)},
    "LargeEmpty": {},
    "LargeDoors": {"x0": (-0.05, 0.05), "y0": (-0.10, 0.10)},
    "LargeTunnels": {"x0": (-0.05, 0.05), "y0": (-0.05, 0.05)},
    "LargeRooms": {"x0": (-0.05, 0.05), "y0": (-0.05, 0.05)},
}


@dataclass(frozen=True)
class Box:
    """Axis-aligned rectangle [x_min, x_max] × [y_min, y_max] in metres."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x >= self.x_min) & (x <= self.x_max) & (y >= self.y_min) & (y <= self.y_max)

    def shrunk(self, margin: float) -> Box:
        return Box(
            self.x_min + margin, self.x_max - margin, self.y_min + margin, self.y_max - margin
        )


@dataclass(frozen=True)
class Fillet:
    """Rounded corner filler at ``corner``; ``su``, ``sv`` (±1) point into the free space."""

    corner: tuple[float, float]
    su: int
    sv: int

    def polygon(self) -> np.ndarray:
        """f32[5, 2] world vertices: the corner, then the polyline (counter-clockwise or not)."""
        cx, cy = self.corner
        pts = [(0.0, 0.0), *FILLET_POLYLINE]
        return np.array([(cx + self.su * u, cy + self.sv * v) for u, v in pts], dtype=np.float64)

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Inside the fillet region (between both walls and the polyline)."""
        u = (x - self.corner[0]) * self.su
        v = (y - self.corner[1]) * self.sv
        inside = (u >= 0) & (v >= 0)
        # A point is inside when it lies on the corner's side of every chord of the polyline
        # (the corner gives a negative cross product for chords walked from v-axis to u-axis).
        for (u0, v0), (u1, v1) in itertools.pairwise(FILLET_POLYLINE):
            cross = (u1 - u0) * (v - v0) - (v1 - v0) * (u - u0)
            inside &= cross <= 0
        return inside


@dataclass(frozen=True)
class LayoutGeometry:
    """Static geometry of one layout variant (one choice of offsets)."""

    name: str
    length: float  # room extent along x, metres
    width: float  # room extent along y, metres
    dividers: tuple[Box, ...]
    fillets: tuple[Fillet, ...]
    robot_region: Box  # where robots spawn (before shrinking by the robot radius)
    cube_region: Box  # where cubes spawn (before shrinking by half a cube)
    receptacle: Box | None  # None for rescue tasks (no receptacle, four corner fillets)
    n_cubes: int
    offsets: tuple[float, float]  # (x0, y0) of this variant

    @property
    def room(self) -> Box:
        return Box(-self.length / 2, self.length / 2, -self.width / 2, self.width / 2)

    def is_obstacle(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True outside the room, inside a divider or inside a fillet (metres, any shape)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        blocked = ~self.room.contains(x, y)
        for box in self.dividers:
            blocked |= box.contains(x, y)
        for fillet in self.fillets:
            blocked |= fillet.contains(x, y)
        return blocked

    def is_delivered(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The reference's one-sided receptacle test on a cube centre."""
        if self.receptacle is None:
            return np.zeros(np.broadcast(x, y).shape, dtype=bool)
        cx = (self.receptacle.x_min + self.receptacle.x_max) / 2
        cy = (self.receptacle.y_min + self.receptacle.y_max) / 2
        return (np.asarray(x) > cx - DELIVERY_MARGIN) & (np.asarray(y) > cy - DELIVERY_MARGIN)


def _check_layout(name: str) -> None:
    if name not in LAYOUTS:
        raise ValueError(f"unknown layout {name!r}; allowed: {', '.join(LAYOUTS)}")


def room_width(name: str) -> float:
    _check_layout(name)
    return 0.5 if name.startswith("Small") else 1.0


def offset_choices(name: str, step: float = DEFAULT_OFFSET_STEP) -> list[tuple[float, float]]:
    """All snapped (x0, y0) pairs of a layout: multiples of ``step`` inside the reference ranges."""
    _check_layout(name)
    if step <= 0:
        raise ValueError(f"offset step must be > 0 metres, got {step}")
    axes = []
    for key in ("x0", "y0"):
        lo, hi = OFFSET_RANGES[name].get(key, (0.0, 0.0))
        k_lo, k_hi = int(np.ceil(lo / step - 1e-9)), int(np.floor(hi / step + 1e-9))
        axes.append([k * step for k in range(k_lo, k_hi + 1)])
    return [(x0, y0) for x0 in axes[0] for y0 in axes[1]]


def _room_corner_fillets(length: float, width: float, with_receptacle: bool) -> list[Fillet]:
    fillets = []
    for sx, sy in ((-1, -1), (1, -1), (-1, 1), (1, 1)):
        if with_receptacle and (sx, sy) == (1, 1):
            continue  # the receptacle corner has no fillet
        fillets.append(Fillet((sx * length / 2, sy * width / 2), -sx, -sy))
    return fillets


def _door_dividers(x0: float, y0: float, half_thickness: float) -> list[Box]:
    """Three horizontal pieces leaving two 0.18 m openings centred at x = ±(0.1967 + x0)."""
    centre = (ROOM_LENGTH + 0.18) / 6 + x0
    y_lo, y_hi = y0 - half_thickness, y0 + half_thickness
    return [
        Box(-0.5, -(centre + 0.09), y_lo, y_hi),
        Box(-(centre - 0.09), centre - 0.09, y_lo, y_hi),
        Box(centre + 0.09, 0.5, y_lo, y_hi),
    ]


def layout_geometry(
    name: str, x0: float = 0.0, y0: float = 0.0, with_receptacle: bool = True
) -> LayoutGeometry:
    """Layout ``name`` at offsets (x0, y0); rescue tasks pass ``with_receptacle=False``."""
    _check_layout(name)
    length, width = ROOM_LENGTH, room_width(name)
    room = Box(-length / 2, length / 2, -width / 2, width / 2)
    fillets = _room_corner_fillets(length, width, with_receptacle)
    dividers: list[Box] = []
    robot_region, cube_region = room, room
    if name == "SmallDivider":
        dividers = [Box(x0 - 0.025, x0 + 0.025, -0.09, 0.09)]
        robot_region = Box(x0 + 0.025, room.x_max, room.y_min, room.y_max)
        cube_region = Box(room.x_min, x0 - 0.025, room.y_min, room.y_max)
    elif name in ("LargeDoors", "LargeTunnels"):
        half = 0.025 if name == "LargeDoors" else 0.125
        dividers = _door_dividers(x0, y0, half)
        for sx in (-1, 1):
            for sy in (-1, 1):
                fillets.append(Fillet((sx * 0.5, y0 + sy * half), -sx, sy))
        robot_region = Box(room.x_min, room.x_max, y0 + half, room.y_max)
        cube_region = Box(room.x_min, room.x_max, room.y_min, y0 - half)
    elif name == "LargeRooms":
        dividers = [
            Box(-0.32, 0.32, y0 - 0.025, y0 + 0.025),
            Box(x0 - 0.025, x0 + 0.025, y0 + 0.025, 0.32),
            Box(x0 - 0.025, x0 + 0.025, -0.32, y0 - 0.025),
        ]
        for sx in (-1, 1):
            for sy in (-1, 1):
                fillets.append(Fillet((x0 + sx * 0.025, y0 + sy * 0.025), sx, sy))
    receptacle = None
    if with_receptacle:
        receptacle = Box(
            length / 2 - RECEPTACLE_SIZE, length / 2, width / 2 - RECEPTACLE_SIZE, width / 2
        )
    return LayoutGeometry(
        name=name,
        length=length,
        width=width,
        dividers=tuple(dividers),
        fillets=tuple(fillets),
        robot_region=robot_region,
        cube_region=cube_region,
        receptacle=receptacle,
        n_cubes=10 if name.startswith("Small") else 20,
        offsets=(x0, y0),
    )


def grid_shape(geometry: LayoutGeometry, cells_per_metre: int) -> tuple[int, int]:
    """(rows, cols) of the room grid: rows along y (top row first), cols along x."""
    return round(geometry.width * cells_per_metre), round(geometry.length * cells_per_metre)


def cell_centres(geometry: LayoutGeometry, cells_per_metre: int) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of every cell centre, each f64[rows, cols]."""
    rows, cols = grid_shape(geometry, cells_per_metre)
    c = np.arange(cols)
    r = np.arange(rows)
    x = (c + 0.5 - cols / 2) / cells_per_metre
    y = (rows / 2 - r - 0.5) / cells_per_metre
    return np.meshgrid(x, y)


def world_to_cell(
    x: np.ndarray, y: np.ndarray, geometry: LayoutGeometry, cells_per_metre: int
) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the cell containing world point (x, y), clipped to the room grid."""
    rows, cols = grid_shape(geometry, cells_per_metre)
    row = np.floor(rows / 2 - cells_per_metre * np.asarray(y)).astype(np.int32)
    col = np.floor(cols / 2 + cells_per_metre * np.asarray(x)).astype(np.int32)
    return np.clip(row, 0, rows - 1), np.clip(col, 0, cols - 1)


def rasterise_obstacles(geometry: LayoutGeometry, cells_per_metre: int) -> np.ndarray:
    """bool[rows, cols]: a cell is an obstacle when its centre is in a divider or fillet."""
    x, y = cell_centres(geometry, cells_per_metre)
    return geometry.is_obstacle(x, y)


def rasterise_receptacle(geometry: LayoutGeometry, cells_per_metre: int) -> np.ndarray:
    """bool[rows, cols]: cells whose centre passes the delivery test (all False for rescue)."""
    x, y = cell_centres(geometry, cells_per_metre)
    return geometry.is_delivered(x, y)
