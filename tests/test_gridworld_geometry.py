"""Rasterised layouts against docs/simulation.md §2: room size, openings, receptacle, at 24 and 48
cells per metre, within a cell."""

import numpy as np
import pytest

from gridworld import layouts
from gridworld import tables as T


def _runs(mask_1d: np.ndarray) -> list[int]:
    """Lengths of the runs of True."""
    out, n = [], 0
    for v in list(mask_1d) + [False]:
        if v:
            n += 1
        elif n:
            out.append(n)
            n = 0
    return out


def _variants(name, res):
    return T.layout_variants(name, res, radius=0.0596)


@pytest.mark.parametrize("res", [24, 48])
@pytest.mark.parametrize("name", layouts.LAYOUTS)
def test_room_size_and_receptacle(name, res):
    v = _variants(name, res)[0]
    width = 0.5 if name.startswith("Small") else 1.0
    assert v.obstacle.shape == (round(width * res), res)
    # delivery test: x > 0.372 and y > W/2 - 0.128 -> a 0.128 x 0.128 m corner
    rows, cols = np.nonzero(v.deliver)
    assert rows.min() == 0 and cols.max() == res - 1
    assert abs((rows.max() + 1) - 0.128 * res) <= 1 and abs((res - cols.min()) - 0.128 * res) <= 1
    # drawn receptacle square: 0.15 m
    rr, cc = np.nonzero(v.receptacle)
    assert abs(rr.max() + 1 - 0.15 * res) <= 1 and abs(res - cc.min() - 0.15 * res) <= 1


@pytest.mark.parametrize("res", [24, 48])
def test_small_divider_openings(res):
    for v in _variants("SmallDivider", res):
        cols = np.nonzero(v.obstacle[v.obstacle.shape[0] // 2])[0]
        col = cols[(cols > 0) & (cols < res - 1)][0]
        gaps = _runs(~v.obstacle[:, col])
        assert len(gaps) == 2 and all(abs(g - 0.16 * res) <= 1 for g in gaps)


@pytest.mark.parametrize("res", [24, 48])
@pytest.mark.parametrize("name", ["LargeDoors", "LargeTunnels"])
def test_doors_and_tunnels(name, res):
    thickness = 0.05 if name == "LargeDoors" else 0.25
    for v in _variants(name, res):
        full = np.nonzero(v.obstacle[:, res // 2])[0]  # middle piece crosses the centre column
        row = full[len(full) // 2]
        doors = _runs(~v.obstacle[row])
        assert len(doors) == 2 and all(abs(d - 0.18 * res) <= 1 for d in doors)
        assert abs(len(_runs_mid(v.obstacle[:, res // 2])) - thickness * res) <= 1


def _runs_mid(column: np.ndarray) -> np.ndarray:
    """The divider's rows in a column (the obstacle run away from the walls)."""
    rows = np.nonzero(column)[0]
    return rows[(rows > 1) & (rows < len(column) - 2)]


@pytest.mark.parametrize("res", [24, 48])
def test_large_rooms_openings(res):
    for v in _variants("LargeRooms", res):
        horizontal_row = int(np.argmax(v.obstacle[:, res // 4 : 3 * res // 4].all(axis=1)))
        gaps = _runs(~v.obstacle[horizontal_row])
        assert len(gaps) == 2 and all(abs(g - 0.18 * res) <= 1 for g in gaps)
        col = int(np.argmax(v.obstacle[res // 4 : 3 * res // 4].all(axis=0)))
        gaps = _runs(~v.obstacle[:, col])
        assert len(gaps) == 2 and all(abs(g - 0.18 * res) <= 1 for g in gaps)


def test_variant_counts():
    counts = {name: len(layouts.offset_choices(name)) for name in layouts.LAYOUTS}
    assert counts == {
        "SmallEmpty": 1, "SmallDivider": 5, "LargeEmpty": 1, "LargeDoors": 15,
        "LargeTunnels": 9, "LargeRooms": 9,
    }  # fmt: skip


def test_receptacle_field_against_hand_computed_shortest_paths():
    """8-connected paths (0.1 m straight, 0.1·99/70 m diagonal at 10 cells/m) to R on a drawn
    map; the walled-off right column is unreachable and gets the field's maximum."""
    rows = ["....#.", ".##.#.", "..R.#.", "....#."]
    obstacle = np.array([[c == "#" for c in r] for r in rows])
    free = ~obstacle
    field = T.receptacle_field(T.all_pairs(free), T.nearest_free(free), free, (2, 2), res=10)
    field = field.reshape(4, 6)
    s, d = 0.1, 0.1 * 99 / 70  # one straight and one diagonal step
    by_hand = {
        (2, 2): 0.0,
        (2, 0): 2 * s,  # two cells left
        (0, 3): s + d,  # down to (1, 3), then diagonally to R
        (0, 2): 2 * d,  # round the wall's right end: (1, 3), then R
        (0, 0): s + d + s,  # down, diagonally past the wall's left end, right
        (0, 1): s + 2 * d,  # the farthest reachable cell: right, then two diagonals
        (3, 0): d + s,
    }
    for cell, metres in by_hand.items():
        assert field[cell] == pytest.approx(metres, abs=1e-5), cell
    np.testing.assert_allclose(field[:, 5], by_hand[(0, 1)], atol=1e-5)
