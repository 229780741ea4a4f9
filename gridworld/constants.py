"""Constants of the grid world: robot types, body geometry, timing, rewards, map codes.

All lengths in metres, all times in reference sim steps (1/240 s), as in the reference
(the Spatial Intention Maps environment). Nothing here depends on the resolution.
"""

from __future__ import annotations

import numpy as np

ROBOT_TYPES = ("lifting", "pushing", "throwing", "rescue")
LIFTING, PUSHING, THROWING, RESCUE = range(4)

# docs/simulation.md §3.1: RADIUS (C-space dilation), EE (front of the robot ahead of its origin).
RADIUS = {"lifting": 0.0596, "pushing": 0.0640, "throwing": 0.0649, "rescue": 0.0596}
END_EFFECTOR = {"lifting": 0.0515, "pushing": 0.0565, "throwing": 0.0575, "rescue": 0.0515}
N_ACTION_CHANNELS = {"lifting": 2, "pushing": 1, "throwing": 2, "rescue": 2}

CUBE_SIZE = 0.044
STANDOFF_EXTRA = 0.022  # the macro-action stops with the front half a cube short of the target
PICKUP_RAY = 0.044  # pick-up ray length from the planned front point
CARRY_AHEAD = 0.0665  # centre of a lifted cube ahead of the origin
DROP_AHEAD = 0.0815  # a dropped cube lands this far ahead of the origin
THROW_BACK_MEAN, THROW_BACK_STD = 0.227, 0.040  # measured landing distance behind the thrower
THROW_LATERAL_STD = 0.06
ROBOT_COLLISION_DISTANCE = 0.07  # two robot origins closer than this collide
CAMERA_AHEAD = 0.0455  # forward camera, ahead of the origin
VIEW_NEAR, VIEW_FAR = 0.04, 1.11  # floor trapezoid seen by the camera, ahead of the camera
VIEW_HALF_WIDTH0, VIEW_HALF_WIDTH_SLOPE = 0.036, 0.889

# Timing (docs/simulation.md §4.2, §4.5): 1 mm per sim step, 3 degrees per sim step beyond 15
# degrees, settle.
SIM_STEPS_PER_METRE = 1000.0
SIM_STEPS_PER_SECOND = 240.0
TURN_FREE_DEGREES = 15.0
TURN_DEGREES_PER_STEP = 3.0
SETTLE_STEPS = 3.0
DROP_STEPS = 30.0
THROW_STEPS = 100.0
MACRO_STEP_CAP = 3200.0

# Rewards (docs/simulation.md §8).
SUCCESS_REWARD = 1.0
PARTIAL_SCALE = 2.0
OBSTACLE_PENALTY = 0.25
ROBOT_PENALTY = 1.0
POINTLESS_DROP_PENALTY = 0.25
INACTIVITY_PER_ROBOT = 100

# Overhead map codes (value = code / 8).
UNKNOWN, FLOOR, OBSTACLE, RECEPTACLE, CUBE, ROBOT0 = 0, 1, 2, 3, 4, 5

# Cube status.
CUBE_FREE, CUBE_CARRIED, CUBE_DONE = 0, 1, 2

# Path costs: straight 70, diagonal 99 (99/70 = 1.4143), so equal-length paths tie exactly.
COST_STRAIGHT, COST_DIAGONAL = 70, 99
UNREACHABLE = 65535

# Eight headings, 45 degrees apart, counter-clockwise from +x (east). (drow, dcol) per heading:
# rows grow downwards (towards -y), so north is drow = -1.
HEADING_DELTAS = np.array(
    [(0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1)], dtype=np.int32
)
HEADING_STEP_COST = np.array(
    [COST_STRAIGHT if (dr == 0 or dc == 0) else COST_DIAGONAL for dr, dc in HEADING_DELTAS],
    dtype=np.int32,
)
HEADING_LENGTH = np.sqrt((HEADING_DELTAS**2).sum(axis=1)).astype(np.float64)  # 1 or sqrt(2)


def heading_of_delta(drow: int, dcol: int) -> int:
    """Heading index (0..7) of a unit (drow, dcol) move."""
    for h, (dr, dc) in enumerate(HEADING_DELTAS):
        if (dr, dc) == (drow, dcol):
            return h
    raise ValueError(f"not a unit move: {(drow, dcol)}")


def turn_sim_steps(delta_heading: int) -> float:
    """Sim steps to turn by ``delta_heading`` 45-degree steps (any sign), settling included."""
    k = min(abs(int(delta_heading)) % 8, 8 - abs(int(delta_heading)) % 8)
    if k == 0:
        return 0.0
    return max(0.0, 45.0 * k - TURN_FREE_DEGREES) / TURN_DEGREES_PER_STEP + SETTLE_STEPS


# TURN_COST[h0, h1]: sim steps to turn from heading h0 to h1.
TURN_COST = np.array(
    [[turn_sim_steps(h1 - h0) for h1 in range(8)] for h0 in range(8)], dtype=np.float32
)
# ANGLE_STEPS[h0, h1]: number of 45-degree steps between two headings (0..4).
ANGLE_STEPS = np.array(
    [[min((h1 - h0) % 8, (h0 - h1) % 8) for h1 in range(8)] for h0 in range(8)], dtype=np.int32
)
