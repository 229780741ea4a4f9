"""The paper's results (Zhang et al., RA-L 2023): robot tasks (Tables III, IV) and SMAC (Table II).

Each scenario maps to ``{"qrainbow": (mean, std), "baseline": (mean, std)}`` per metric over the
paper's 20 evaluation episodes; the baseline is independent DQN with spatial intention maps
(``iql_sim`` here). Every paper policy delivers every cube.
"""

from __future__ import annotations

TIME_COST_S: dict[str, dict[str, tuple[float, float]]] = {
    "4L-SmallEmpty": {"qrainbow": (12.10, 0.52), "baseline": (15.18, 0.84)},
    "4L-SmallDivider": {"qrainbow": (16.25, 0.35), "baseline": (18.11, 1.04)},
    "4L-LargeEmpty": {"qrainbow": (24.42, 0.51), "baseline": (26.55, 0.89)},
    "4L-LargeDoors": {"qrainbow": (39.98, 0.45), "baseline": (47.01, 2.96)},
    "4L-LargeTunnels": {"qrainbow": (47.46, 0.75), "baseline": (55.96, 2.57)},
    "4L-LargeRooms": {"qrainbow": (37.16, 0.99), "baseline": (42.16, 1.32)},
    "4P-SmallEmpty": {"qrainbow": (19.87, 0.45), "baseline": (24.72, 1.62)},
    "4P-SmallDivider": {"qrainbow": (32.91, 1.45), "baseline": (38.75, 2.98)},
    "4P-LargeEmpty": {"qrainbow": (46.43, 1.26), "baseline": (45.00, 1.71)},
    "4R-SmallEmpty": {"qrainbow": (2.79, 0.11), "baseline": (4.08, 0.34)},
    "4R-LargeEmpty": {"qrainbow": (5.86, 0.16), "baseline": (6.48, 0.47)},
    "2L2P-LargeEmpty": {"qrainbow": (33.68, 0.83), "baseline": (36.96, 0.90)},
    "2L2P-LargeDoors": {"qrainbow": (64.41, 1.22), "baseline": (70.27, 2.09)},
    "2L2P-LargeRooms": {"qrainbow": (45.48, 1.13), "baseline": (54.12, 1.87)},
    "2L2T-LargeEmpty": {"qrainbow": (28.58, 0.83), "baseline": (38.20, 0.92)},
    "2L2T-LargeDoors": {"qrainbow": (56.09, 1.13), "baseline": (63.75, 2.22)},
}

ROBOT_COLLISIONS: dict[str, dict[str, tuple[float, float]]] = {
    "4L-SmallEmpty": {"qrainbow": (12.10, 2.02), "baseline": (12.35, 1.79)},
    "4L-SmallDivider": {"qrainbow": (2.85, 0.55), "baseline": (9.45, 2.03)},
    "4L-LargeEmpty": {"qrainbow": (17.35, 1.67), "baseline": (26.10, 2.97)},
    "4L-LargeDoors": {"qrainbow": (28.70, 1.98), "baseline": (73.20, 7.39)},
    "4L-LargeTunnels": {"qrainbow": (23.30, 1.59), "baseline": (37.75, 4.13)},
    "4L-LargeRooms": {"qrainbow": (23.85, 2.93), "baseline": (42.60, 2.77)},
    "4P-SmallEmpty": {"qrainbow": (2.10, 0.36), "baseline": (5.95, 0.81)},
    "4P-SmallDivider": {"qrainbow": (8.40, 1.24), "baseline": (33.90, 4.39)},
    "4P-LargeEmpty": {"qrainbow": (5.30, 0.49), "baseline": (11.35, 1.06)},
    "4R-SmallEmpty": {"qrainbow": (0.90, 0.23), "baseline": (2.55, 0.77)},
    "4R-LargeEmpty": {"qrainbow": (1.70, 0.38), "baseline": (4.05, 1.60)},
    "2L2P-LargeEmpty": {"qrainbow": (12.50, 1.43), "baseline": (19.75, 3.51)},
    "2L2P-LargeDoors": {"qrainbow": (18.60, 1.75), "baseline": (33.15, 3.30)},
    "2L2P-LargeRooms": {"qrainbow": (25.95, 2.94), "baseline": (42.55, 6.89)},
    "2L2T-LargeEmpty": {"qrainbow": (11.35, 1.46), "baseline": (15.70, 1.93)},
    "2L2T-LargeDoors": {"qrainbow": (37.20, 3.06), "baseline": (45.00, 6.68)},
}

# the paper's two methods, and the presets that stand for them here
METHOD_NAMES = {"qrainbow": "Qrainbow", "baseline": "independent DQN (iql_sim)"}

# Table II: SMAC test win rates (%) of the paper's Qrainbow, Qatten and QMIX
SMAC_WIN_RATE: dict[str, dict[str, int]] = {
    "qrainbow": {"2s_vs_1sc": 100, "3s5z": 93, "3s_vs_5z": 93, "5m_vs_6m": 80},
    "qatten": {"2s_vs_1sc": 100, "3s5z": 88, "3s_vs_5z": 89, "5m_vs_6m": 61},
    "qmix": {"2s_vs_1sc": 100, "3s5z": 91, "3s_vs_5z": 64, "5m_vs_6m": 30},
}
SMAC_NAMES = {"qrainbow": "Qrainbow", "qatten": "Qatten", "qmix": "QMIX"}
# the SMAX map standing for each SMAC map of Table II: 2s_vs_1sc has a building (a spine
# crawler) that SMAX lacks; 3m is SMAC's other easy map that every method solves, the smallest
# SMAX map, and like 2s_vs_1sc has one unit type
SMAC_STAND_IN = {"3m": "2s_vs_1sc", "3s5z": "3s5z", "3s_vs_5z": "3s_vs_5z", "5m_vs_6m": "5m_vs_6m"}


def smac_win_rates(smax_map: str) -> list[tuple[str, str, int]]:
    """(method, SMAC map, win rate %) of Table II for the SMAC map ``smax_map`` stands for."""
    smac = SMAC_STAND_IN.get(smax_map)
    if smac is None:
        return []
    return [(SMAC_NAMES[m], smac, rates[smac]) for m, rates in SMAC_WIN_RATE.items()]
