from __future__ import annotations

import numpy as np

from planning.openings import find_openings, score_openings


def _hedge_with_gate() -> np.ndarray:
    """A hedge across the map (column 20) with a 4-cell gate at rows 10-13."""
    obst = np.zeros((30, 40), bool)
    obst[:, 20] = True
    obst[10:14, 20] = False
    return obst


def test_a_gate_in_a_hedge_is_an_opening() -> None:
    labels, n = find_openings(_hedge_with_gate(), radius=4)
    assert n == 1
    assert (labels[10:14, 20] == 1).all()
    assert not labels[:, :18].any() and not labels[:, 23:].any()
    # Open ground and a lone post have none; a gap wider than the closing is no opening.
    assert find_openings(np.zeros((20, 20), bool), 4)[1] == 0
    post = np.zeros((20, 20), bool)
    post[10, 10] = True
    assert find_openings(post, 4)[1] == 0
    wide = np.zeros((40, 40), bool)
    wide[:, 20] = True
    wide[5:35, 20] = False
    assert find_openings(wide, 4)[1] == 0


def test_score_counts_openings_a_fill_walls_off() -> None:
    labels, _ = find_openings(_hedge_with_gate(), radius=4)
    region = np.ones(labels.shape, bool)
    closed_fill = np.zeros(labels.shape, bool)
    closed_fill[:, 20] = True  # the fill grew the hedge through the gate
    s = score_openings(labels, closed_fill, region)
    assert (s.openings, s.closed, s.closed_share, s.cell_share) == (1, 1, 1.0, 1.0)
    open_fill = np.zeros(labels.shape, bool)
    s = score_openings(labels, open_fill, region)
    assert (s.closed, s.wall_cells) == (0, 0)
    # Outside the region nothing is scored.
    s = score_openings(labels, closed_fill, np.zeros(labels.shape, bool))
    assert s.openings == 0 and np.isnan(s.closed_share)
