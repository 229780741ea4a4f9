"""Host tables against independent implementations: Dijkstra, dilation, nearest free cell,
egocentric crop tables and their inverse."""

import heapq

import numpy as np
import pytest

from gridworld import constants as C
from gridworld import tables as T


def _dijkstra(free: np.ndarray, src: tuple[int, int]) -> np.ndarray:
    """Plain 8-connected Dijkstra with costs 70 / 99 (test oracle)."""
    h, w = free.shape
    dist = np.full((h, w), np.inf)
    dist[src] = 0
    heap = [(0, src)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr or dc) and 0 <= rr < h and 0 <= cc < w and free[rr, cc]:
                    nd = d + (99 if dr and dc else 70)
                    if nd < dist[rr, cc]:
                        dist[rr, cc] = nd
                        heapq.heappush(heap, (nd, (rr, cc)))
    return dist


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_all_pairs_matches_dijkstra(seed):
    rng = np.random.default_rng(seed)
    free = rng.random((9, 13)) > 0.3
    table = T.all_pairs(free)
    for src in zip(*np.nonzero(free), strict=True):
        ref = _dijkstra(free, src).ravel()
        got = table[src[0] * 13 + src[1]].astype(float)
        got[got == C.UNREACHABLE] = np.inf
        np.testing.assert_array_equal(got, ref)


def test_configuration_space_is_disc_dilation():
    obstacle = np.zeros((11, 11), bool)
    obstacle[5, 5] = True
    for k in (1, 2, 3):
        free = T.configuration_space(obstacle, k)
        rr, cc = np.mgrid[0:11, 0:11]
        near = (rr - 5) ** 2 + (cc - 5) ** 2 <= k * k
        border = (rr < k) | (cc < k) | (rr > 10 - k) | (cc > 10 - k)
        np.testing.assert_array_equal(free, ~near & ~border)


def test_nearest_free_is_nearest():
    rng = np.random.default_rng(3)
    free = rng.random((8, 10)) > 0.6
    nf = T.nearest_free(free)
    fr, fc = np.nonzero(free)
    for cell in range(80):
        r, c = divmod(cell, 10)
        best = np.min((fr - r) ** 2 + (fc - c) ** 2)
        nr, nc = divmod(nf[cell], 10)
        assert free[nr, nc] and (nr - r) ** 2 + (nc - c) ** 2 == best


@pytest.mark.parametrize("s", [24, 48])
def test_crop_tables(s):
    crop = T.crop_offsets(s)
    # robot at the centre pixel, forward is up for every heading.
    assert (crop[:, s // 2, s // 2] == 0).all()
    for h, (dr, dc) in enumerate(C.HEADING_DELTAS):
        ahead = crop[h, s // 2 - 3, s // 2]
        assert np.allclose(ahead / 3, np.array([dr, dc]) / np.hypot(dr, dc), atol=0.25)
    # east-facing robot: its right-hand side is south (larger row).
    assert crop[0, s // 2, s // 2 + 2].tolist() == [2, 0]
    inv = T.inverse_crop(crop)
    for h in range(8):
        for i, j in [(0, 0), (3, s - 1), (s // 2, s // 2), (s - 1, 5)]:
            dr, dc = crop[h, i, j]
            pix = inv[h, dr + s, dc + s]
            assert (crop[h, pix // s, pix % s] == [dr, dc]).all()
