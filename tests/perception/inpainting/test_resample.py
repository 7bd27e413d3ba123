import numpy as np
import pytest

from perception.inpainting.resample import (
    block_any,
    majority_pool,
    pad_to_multiple,
    pool_map,
    upsample,
)


def test_majority_pool_ignores_unknown_and_breaks_ties_low():
    c = np.array(
        [
            [9, 9, 0, 0, 13, 15],
            [0, 13, 0, 0, 15, 13],
        ],
        np.uint8,
    )
    # blocks of 2x2: [9,9,0,13] -> 9; [0,0,0,0] -> 0; [13,15,15,13] tie -> 13 (lowest)
    out = majority_pool(c, 2)
    assert out.tolist() == [[9, 0, 13]]
    assert out.dtype == np.uint8


def test_majority_pool_single_observation_wins_over_unknown():
    c = np.zeros((4, 4), np.uint8)
    c[3, 3] = 1
    assert majority_pool(c, 4).tolist() == [[1]]


def test_majority_pool_matches_bruteforce():
    rng = np.random.default_rng(3)
    c = rng.integers(0, 20, (12, 18)).astype(np.uint8)
    c[rng.random(c.shape) < 0.5] = 0
    out = majority_pool(c, 3)
    for i in range(4):
        for j in range(6):
            block = c[3 * i : 3 * i + 3, 3 * j : 3 * j + 3].ravel()
            block = block[block > 0]
            if block.size == 0:
                assert out[i, j] == 0
            else:
                counts = np.bincount(block, minlength=20)
                assert out[i, j] == np.flatnonzero(counts == counts.max())[0]


def test_pool_map_mask_rules():
    c = np.zeros((4, 4), np.uint8)
    c[0, 0] = 9  # block (0,0) observed
    m = np.zeros((4, 4), bool)
    m[0, 1] = True  # under the observed block: observed wins
    m[0, 2] = True  # one of four cells of block (0,1)
    m[2:4, 0:2] = True  # block (1,0) fully masked
    m[2, 2:4] = True  # half of block (1,1)
    cc, cm = pool_map(c, m, 2)
    assert cc.tolist() == [[9, 0], [0, 0]]
    assert cm.tolist() == [[False, True], [True, True]]
    _, cm_major = pool_map(c, m, 2, rule="majority")
    assert cm_major.tolist() == [[False, False], [True, True]]
    with pytest.raises(ValueError, match="rule"):
        pool_map(c, m, 2, rule="median")


def test_pool_errors_and_helpers():
    with pytest.raises(ValueError, match="cannot be pooled"):
        majority_pool(np.zeros((5, 4), np.uint8), 2)
    assert block_any(np.eye(4, dtype=bool), 2).tolist() == [[True, False], [False, True]]
    up = upsample(np.array([[1, 2]]), 2)
    assert up.tolist() == [[1, 1, 2, 2], [1, 1, 2, 2]]
    assert upsample(np.ones((3, 1, 2)), 3).shape == (3, 3, 6)
    c, m = pad_to_multiple(np.ones((5, 6), np.uint8), np.ones((5, 6), bool), 4)
    assert c.shape == m.shape == (8, 8)
    assert c[5:].sum() == 0 and not m[:, 6:].any()


def test_obstacle_pooling_keeps_thin_fences_closed() -> None:
    from perception.inpainting.resample import class_pool, pool_map

    road, fence, sidewalk = 9, 14, 11
    fine = np.full((8, 8), road, np.uint8)
    fine[:, 3] = fence  # a fence one fine cell thick: half of each 2 x 2 block of column 1
    fine[1:4, 0] = 0  # unobserved
    fine[0:2, 6:8] = sidewalk
    major = class_pool(fine, 2, "majority")
    obst = class_pool(fine, 2, "obstacle")
    assert np.all(major[:, 1] == road)  # the majority rule (ties: lowest id) opens the fence
    assert np.all(obst[:, 1] == fence)  # the obstacle rule keeps it closed
    assert obst[0, 3] == sidewalk and np.all(obst[:, 0] == road)  # free blocks: majority
    unknown = np.zeros((4, 4), np.uint8)
    unknown[0, 0] = 11  # sidewalk; the rest unobserved
    assert class_pool(unknown, 2, "obstacle")[0, 0] == 11
    assert class_pool(unknown, 2, "obstacle")[1, 1] == 0
    c, m = pool_map(fine, np.zeros((8, 8), bool), 2, class_rule="obstacle")
    assert np.array_equal(c, obst) and not m.any()
    with pytest.raises(ValueError, match="pooling rule"):
        class_pool(fine, 2, "mode")
