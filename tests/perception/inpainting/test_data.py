import numpy as np
import pytest

from perception.atomic import atomic_save_npz
from perception.inpainting.data import (
    EpochBatchSampler,
    PairDataset,
    find_pairs,
    load_pair,
    prepare_sample,
    random_blank,
    split_pairs,
)

from .conftest import write_pairs


def test_find_and_split(tiny_pairs):
    assert len(find_pairs(tiny_pairs)) == 6
    assert len(find_pairs(tiny_pairs, ["10"])) == 2
    train, val = split_pairs(tiny_pairs, ["10"])
    assert len(train) == 4 and all(p.parent.name == "00" for p in train)
    assert len(val) == 2
    with pytest.raises(FileNotFoundError):
        find_pairs(tiny_pairs / "missing")


def test_target_choice(tmp_path):
    write_pairs(tmp_path, {"00": 1}, size=16)
    path = find_pairs(tmp_path)[0]
    with np.load(path) as z:
        world, voxel = z["target_world"], z["target"]
    assert np.array_equal(load_pair(path, "auto")[2], world)
    assert np.array_equal(load_pair(path, "voxel")[2], voxel)
    write_pairs(tmp_path / "b", {"00": 1}, size=16, world=False)
    p2 = find_pairs(tmp_path / "b")[0]
    assert load_pair(p2, "auto")[2].shape == (16, 16)
    with pytest.raises(ValueError, match="target_world"):
        load_pair(p2, "world")
    atomic_save_npz(tmp_path / "c" / "00" / "000000.npz", input=np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="no 'mask'"):
        load_pair(tmp_path / "c" / "00" / "000000.npz")


def test_random_blank_deterministic_and_nonempty():
    a = random_blank((64, 64), np.random.default_rng([1, 2, 3]))
    b = random_blank((64, 64), np.random.default_rng([1, 2, 3]))
    assert np.array_equal(a, b)
    shares = [random_blank((64, 64), np.random.default_rng(i)).mean() for i in range(20)]
    assert 0 < np.mean(shares) < 0.6


def test_prepare_sample_blanks_only_observed_cells():
    rng = np.random.default_rng(0)
    classes = rng.integers(1, 20, (32, 32)).astype(np.uint8)
    classes[:, 16:] = 0
    mask = np.zeros((32, 32), bool)
    mask[:, 16:24] = True
    target = np.zeros((32, 32), np.uint8)  # no ground truth at all
    c0, m0, t0 = prepare_sample(classes, mask, target, 1)
    assert np.array_equal(c0, classes) and np.array_equal(m0, mask)
    assert np.array_equal(t0, classes)  # the observed class stands in for missing truth
    for seed in range(6):
        c, m, t = prepare_sample(classes, mask, target, 1, np.random.default_rng(seed))
        flipped = not np.array_equal(t, classes)
        ref_c = classes[::-1] if flipped else classes
        ref_m = mask[::-1] if flipped else mask
        blank = (ref_c > 0) & (c == 0)
        assert np.array_equal(c[~blank], ref_c[~blank])
        assert m[blank].all() and np.array_equal(m[~blank], ref_m[~blank])
        assert np.array_equal(t, ref_c)  # blanked cells keep their class as target


def test_dataset_items_and_sampler(tiny_pairs):
    files = find_pairs(tiny_pairs, ["00"])
    ds = PairDataset(files, factor=2, seed=3)
    item = ds[(1, 2)]
    assert item["classes"].shape == item["mask"].shape == item["target"].shape == (16, 16)
    again = ds[(1, 2)]
    assert all(np.array_equal(item[k], again[k]) for k in item)
    s = EpochBatchSampler(5, 2, seed=0, epoch=1)
    batches = list(s)
    assert len(batches) == len(s) == 3
    assert sorted(i for b in batches for _, i in b) == [0, 1, 2, 3, 4]
    assert list(EpochBatchSampler(5, 2, seed=0, epoch=1, start=1)) == batches[1:]
    assert list(EpochBatchSampler(5, 2, seed=0, epoch=2)) != batches
