import numpy as np
import pytest

from perception.inpainting.baselines import (
    FREE_FILL_CLASS,
    free_fill,
    majority_fill,
    nearest_fill,
)


def _grid():
    c = np.array(
        [
            [9, 0, 0, 0, 13],
            [9, 0, 0, 0, 13],
            [0, 0, 0, 0, 0],
        ],
        np.uint8,
    )
    m = np.ones_like(c, bool)
    m[2, :] = False  # bottom row outside the hull
    return c, m


def test_nearest_fill():
    c, m = _grid()
    out = nearest_fill(c, m)
    assert out[:2].tolist() == [[9, 9, 9, 13, 13], [9, 9, 9, 13, 13]] or out[:2].tolist() == [
        [9, 9, 13, 13, 13],
        [9, 9, 13, 13, 13],
    ]
    assert out[0, 1] == 9 and out[0, 3] == 13
    assert (out[2] == 0).all()


def test_majority_fill_and_ties():
    c, m = _grid()
    c[0, 0] = 0  # 13 now has two cells, 9 one
    m[0, 0] = True
    out = majority_fill(c, m)
    assert (out[:2][c[:2] == 0] == 13).all()
    assert (out[2] == 0).all()
    c2 = np.array([[9, 13, 0]], np.uint8)
    assert majority_fill(c2, np.ones_like(c2, bool))[0, 2] == 9  # tie -> lowest id


def test_free_fill():
    c, m = _grid()
    out = free_fill(c, m)
    assert (out[:2][c[:2] == 0] == FREE_FILL_CLASS).all()
    assert np.array_equal(out[c > 0], c[c > 0])
    assert (out[2] == 0).all()


def test_empty_and_bad_input():
    z = np.zeros((3, 3), np.uint8)
    m = np.ones((3, 3), bool)
    assert (nearest_fill(z, m) == 0).all() and (majority_fill(z, m) == 0).all()
    with pytest.raises(ValueError):
        nearest_fill(z, np.ones((2, 3), bool))
