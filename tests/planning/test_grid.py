from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.atomic import atomic_save_npz
from perception.render import render_bev, write_png
from planning.grid import (
    UnknownPolicy,
    downsample_occupied,
    load_class_grid,
    obstacle_grid,
    scale_to_factor,
)

ROAD, TERRAIN, CAR, BUILDING, VEGETATION = 9, 17, 1, 13, 15


def test_obstacle_grid_classes_and_unknown_policy() -> None:
    classes = np.array([[0, ROAD, CAR], [BUILDING, TERRAIN, VEGETATION]], np.uint8)
    free = obstacle_grid(classes, UnknownPolicy.FREE)
    assert free.dtype == bool
    assert free.tolist() == [[False, False, True], [True, False, True]]
    occ = obstacle_grid(classes, "occupied")
    assert occ.tolist() == [[True, False, True], [True, False, True]]


def test_obstacle_grid_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="outside 0..19"):
        obstacle_grid(np.array([[0, 25]], np.uint8))
    with pytest.raises(ValueError, match="2-D"):
        obstacle_grid(np.zeros(4, np.uint8))
    with pytest.raises(ValueError):
        obstacle_grid(np.zeros((2, 2), np.uint8), "maybe")


def test_scale_to_factor() -> None:
    assert scale_to_factor(0.25) == 4
    assert scale_to_factor(0.5) == 2
    assert scale_to_factor(1) == 1
    assert scale_to_factor(4) == 4
    for bad in (0.3, 0, -1, 2.5, float("nan")):
        with pytest.raises(ValueError):
            scale_to_factor(bad)


def test_downsample_pads_remainder_with_free() -> None:
    occ = np.zeros((5, 7), bool)
    occ[4, 6] = True  # lies in the partial last block
    occ[0, 1] = True
    coarse = downsample_occupied(occ, 2)
    assert coarse.shape == (3, 4)
    assert coarse[2, 3] and coarse[0, 0]
    assert coarse.sum() == 2


@settings(max_examples=60, deadline=None)
@given(
    rows=st.integers(1, 13),
    cols=st.integers(1, 13),
    factor=st.integers(1, 5),
    seed=st.integers(0, 2**31 - 1),
)
def test_downsample_any_cell_rule(rows: int, cols: int, factor: int, seed: int) -> None:
    occ = np.random.default_rng(seed).random((rows, cols)) < 0.15
    coarse = downsample_occupied(occ, factor)
    assert coarse.shape == (-(-rows // factor), -(-cols // factor))
    for r in range(coarse.shape[0]):
        for c in range(coarse.shape[1]):
            block = occ[r * factor : (r + 1) * factor, c * factor : (c + 1) * factor]
            assert coarse[r, c] == block.any()


def _classes() -> tuple[np.ndarray, np.ndarray]:
    classes = np.full((6, 8), ROAD, np.uint8)
    classes[1:3, 2:5] = BUILDING
    classes[4, :] = 0
    mask = np.zeros_like(classes, bool)
    mask[4, 2:6] = True
    return classes, mask


def test_load_png_npz_npy(tmp_path) -> None:
    classes, mask = _classes()
    write_png(tmp_path / "m.png", render_bev(classes, mask))
    got, got_mask = load_class_grid(tmp_path / "m.png")
    assert np.array_equal(got, classes) and np.array_equal(got_mask, mask)

    other = np.where(classes == BUILDING, VEGETATION, classes).astype(np.uint8)
    atomic_save_npz(tmp_path / "pair.npz", input=other, target=classes, mask=mask)
    got, got_mask = load_class_grid(tmp_path / "pair.npz")  # a bare pair reads as its target
    assert np.array_equal(got, classes) and np.array_equal(got_mask, mask)
    got, _ = load_class_grid(f"{tmp_path / 'pair.npz'}:input")
    assert np.array_equal(got, other)
    got, _ = load_class_grid(tmp_path / "pair.npz", key="input")
    assert np.array_equal(got, other)
    atomic_save_npz(tmp_path / "c.npz", classes=other, target=classes)
    assert np.array_equal(load_class_grid(tmp_path / "c.npz")[0], other)

    np.save(tmp_path / "g.npy", classes.astype(np.int64))
    got, got_mask = load_class_grid(tmp_path / "g.npy")
    assert got.dtype == np.uint8 and np.array_equal(got, classes) and not got_mask.any()


def test_load_errors(tmp_path) -> None:
    classes, mask = _classes()
    with pytest.raises(FileNotFoundError):
        load_class_grid(tmp_path / "missing.png")
    (tmp_path / "m.txt").write_text("x")
    with pytest.raises(ValueError, match="unsupported"):
        load_class_grid(tmp_path / "m.txt")
    atomic_save_npz(tmp_path / "x.npz", foo=classes)
    with pytest.raises(ValueError, match="none of the keys"):
        load_class_grid(tmp_path / "x.npz")
    with pytest.raises(ValueError, match="no array 'bar'"):
        load_class_grid(f"{tmp_path / 'x.npz'}:bar")
    atomic_save_npz(tmp_path / "bad.npz", classes=classes, mask=mask[:3])
    with pytest.raises(ValueError, match="mask shape"):
        load_class_grid(tmp_path / "bad.npz")
    np.save(tmp_path / "f.npy", np.full((3, 3), 0.5))
    with pytest.raises(ValueError, match="train-id"):
        load_class_grid(tmp_path / "f.npy")
    np.save(tmp_path / "big.npy", np.full((3, 3), 40, np.uint8))
    with pytest.raises(ValueError, match="train-id"):
        load_class_grid(tmp_path / "big.npy")
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="not a readable image"):
        load_class_grid(tmp_path / "broken.png")
