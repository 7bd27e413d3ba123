"""The BEV pair builder on a tiny SemanticKITTI-layout sequence made on disk."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import pytest

from perception import cli as perception_cli
from perception.bev import BevConfig, scan_to_bev, voxels_to_bev
from perception.dataset import (
    build_dataset,
    grid_for_resolution,
    read_pair,
)
from perception.grid import DEFAULT_GRID
from perception.io import (
    VOXEL_SHAPE,
    read_voxel_labels,
    voxel_centres,
    write_calib,
    write_labels,
    write_poses,
    write_scan,
    write_voxel_bits,
    write_voxel_labels,
)
from perception.labels import raw_to_train
from perception.render import read_bev_png
from perception.sequences import parse_sequences
from tests.perception.test_io import seq00_calib

IMG = (1241, 376)


def _world_voxels(shift: int) -> np.ndarray:
    """Road ahead, sidewalk and a building wall on the left, a car on the road."""
    vox = np.zeros(VOXEL_SHAPE, np.uint16)
    vox[:, 100:156, 1] = 40  # road, 11 m wide
    vox[:, 156:170, 2] = 48  # sidewalk
    vox[:, 170:172, 1:20] = 50  # wall
    vox[60 + shift : 80 + shift, 110:118, 2:9] = 10  # car
    vox[90:95, 140:145, 2:9] = 252  # moving car: dropped
    return vox


def _scan_from_voxels(vox: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points at a random subset of labelled voxel centres (a sparse 'scan'), raw labels."""
    rng = np.random.default_rng(seed)
    i, j, k = np.nonzero(vox)
    keep = rng.random(len(i)) < 0.3
    i, j, k = i[keep], j[keep], k[keep]
    xyz = voxel_centres(i, j, k) + rng.uniform(-0.05, 0.05, (len(i), 3))
    pts = np.concatenate([xyz, rng.random((len(i), 1))], axis=1).astype(np.float32)
    labels = vox[i, j, k].astype(np.uint32) | (np.uint32(3) << 16)  # instance bits set
    return pts, labels


def make_sequence(root: Path, name: str = "00", frames: int = 11) -> Path:
    seq = root / "sequences" / name
    write_calib(seq / "calib.txt", seq00_calib())
    write_poses(seq / "poses.txt", np.tile(np.eye(4), (frames, 1, 1)))
    for f in range(frames):
        vox = _world_voxels(shift=f)
        pts, labels = _scan_from_voxels(vox, seed=f)
        write_scan(seq / "velodyne" / f"{f:06d}.bin", pts)
        write_labels(seq / "labels" / f"{f:06d}.label", labels)
        if f % 5 == 0:
            write_voxel_labels(seq / "voxels" / f"{f:06d}.label", vox)
            write_voxel_bits(seq / "voxels" / f"{f:06d}.invalid", np.zeros(VOXEL_SHAPE, bool))
            write_voxel_bits(seq / "voxels" / f"{f:06d}.bin", vox > 0)
    return seq


def test_parse_sequences() -> None:
    assert parse_sequences("00-03") == ["00", "01", "02", "03"]
    assert parse_sequences("10") == ["10"]
    assert parse_sequences("00,02") == ["00", "02"]
    assert parse_sequences("08, 00-01,1") == ["00", "01", "08"]
    for bad in ("", "a-b", "05-02", "1-"):
        with pytest.raises(ValueError, match="--sequences"):
            parse_sequences(bad)


def test_grid_for_resolution() -> None:
    assert grid_for_resolution(0.4).shape == (128, 128)
    with pytest.raises(ValueError, match="whole number of cells"):
        grid_for_resolution(0.3)


def test_build_dataset_pairs_missing_and_resume(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    seq = make_sequence(tmp_path / "kitti")
    (seq / "labels" / "000010.label").unlink()  # frame 10: missing labels
    truth = np.full(DEFAULT_GRID.shape, 9, np.uint8)
    (seq / "bev_truth").mkdir()
    np.savez_compressed(seq / "bev_truth" / "000005.npz", classes=truth)
    out = tmp_path / "pairs"
    s = build_dataset(tmp_path / "kitti", ["00"], out, progress=False)
    err = capsys.readouterr().err
    assert "000010.label" in err and "warning" in err

    d = json.loads((out / "summary.json").read_text())
    assert d["pairs_written"] == 2 and d["frames_missing"] == 1 and d["pairs_skipped_existing"] == 0
    assert "labels/000010.label" in d["missing"][0]
    assert s.count("written") == 2

    pair = read_pair(out / "00" / "000000.npz")
    assert pair.input.dtype == np.uint8 and pair.input.shape == (256, 256)
    assert pair.mask.dtype == bool and pair.target.dtype == np.uint8
    assert pair.meta["sequence"] == "00" and pair.meta["frame"] == 0
    assert pair.meta["grid"] == DEFAULT_GRID.to_dict()
    assert pair.target_world is None
    # Same functions as the service: the stored arrays are what they compute.
    vox = read_voxel_labels(seq / "voxels" / "000000.label")
    np.testing.assert_array_equal(pair.target, voxels_to_bev(vox, DEFAULT_GRID, seq00_calib(), IMG))
    pts, labels = _scan_from_voxels(_world_voxels(0), seed=0)
    bev = scan_to_bev(pts, raw_to_train(labels), seq00_calib(), IMG)
    np.testing.assert_array_equal(pair.input, bev.classes)
    np.testing.assert_array_equal(pair.mask, bev.mask)
    # The scene shows through: a wall and a car in view, the moving car nowhere.
    assert {1, 9, 13}.issubset(set(np.unique(pair.target).tolist()))
    assert pair.mask.any() and not (pair.mask & (pair.input > 0)).any()
    hist = d["target_class_histogram"]
    assert hist["car"] > 0 and hist["building"] > 0 and hist["bicyclist"] == 0
    assert 0 < d["mask_share_mean"] < 1

    world = read_pair(out / "00" / "000005.npz")
    np.testing.assert_array_equal(world.target_world, truth)

    classes, mask = read_bev_png(out / "00" / "000000.png")
    assert classes.shape == (256, 3 * 256 + 4)
    np.testing.assert_array_equal(classes[:, :256], pair.input)
    np.testing.assert_array_equal(mask[:, 258:514], pair.mask)
    np.testing.assert_array_equal(classes[:, 516:], pair.target)
    assert read_bev_png(out / "00" / "000005.png")[0].shape[1] == 4 * 256 + 6

    # Resume: nothing rewritten, the missing frame reported again, stats unchanged.
    mtime = (out / "00" / "000000.npz").stat().st_mtime_ns
    (out / "00" / "000005.png").unlink()
    s2 = build_dataset(tmp_path / "kitti", ["00"], out, progress=False)
    d2 = s2.to_dict()
    assert d2["pairs_written"] == 0 and d2["pairs_skipped_existing"] == 2
    assert d2["frames_missing"] == 1
    assert (out / "00" / "000000.npz").stat().st_mtime_ns == mtime
    assert (out / "00" / "000005.png").is_file()  # preview restored from the pair
    assert d2["mask_share_mean"] == pytest.approx(d["mask_share_mean"])
    assert d2["target_class_histogram"] == d["target_class_histogram"]


def test_parallel_matches_serial(tmp_path: Path) -> None:
    make_sequence(tmp_path / "kitti", frames=11)
    build_dataset(tmp_path / "kitti", ["00"], tmp_path / "a", jobs=1, preview=False, progress=False)
    build_dataset(tmp_path / "kitti", ["00"], tmp_path / "b", jobs=2, preview=False, progress=False)
    for f in (0, 5, 10):
        a = read_pair(tmp_path / "a" / "00" / f"{f:06d}.npz")
        b = read_pair(tmp_path / "b" / "00" / f"{f:06d}.npz")
        np.testing.assert_array_equal(a.input, b.input)
        np.testing.assert_array_equal(a.target, b.target)
    assert not (tmp_path / "a" / "00" / "000000.png").exists()


def test_corrupt_file_stops_with_its_name(tmp_path: Path) -> None:
    seq = make_sequence(tmp_path / "kitti", frames=6)
    (seq / "voxels" / "000005.label").write_bytes(b"\0" * 1000)
    with pytest.raises(ValueError, match=r"voxels/000005\.label has 1000 bytes"):
        build_dataset(tmp_path / "kitti", ["00"], tmp_path / "out", progress=False)


def _cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="imagine")
    perception_cli.register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_cli_dataset(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    make_sequence(tmp_path / "kitti", frames=6)
    args = _cli(
        ["dataset", "--root", str(tmp_path / "kitti"), "--sequences", "00", "--out",
         str(tmp_path / "out"), "--grid-res", "0.4", "--quiet"]
    )  # fmt: skip
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "2 pairs written" in out
    pair = read_pair(tmp_path / "out" / "00" / "000005.npz")
    assert pair.input.shape == (128, 128) and pair.meta["grid"]["resolution"] == 0.4
    assert pair.meta["bev_config"] == BevConfig().__dict__
    bad = _cli(["dataset", "--root", str(tmp_path / "kitti"), "--sequences", "01", "--out", "x"])
    with pytest.raises(FileNotFoundError, match="sequence 01 not found"):
        bad.func(bad)


def test_world_truth_png_and_finer_grid(tmp_path: Path) -> None:
    from perception.dataset import _read_world_truth
    from perception.render import render_bev, write_png

    seq = tmp_path / "00"
    truth = np.zeros((256, 256), np.uint8)
    truth[:, :128] = 13
    truth[:, 128:] = 9
    truth[0:2, 0:2] = [[15, 15], [15, 0]]  # majority of the block's labelled cells
    write_png(seq / "bev_truth" / "000000.png", render_bev(truth))
    np.testing.assert_array_equal(_read_world_truth(seq, 0, DEFAULT_GRID), truth)
    np.savez_compressed(seq / "bev_truth" / "000005.npz", classes=truth)
    coarse = _read_world_truth(seq, 5, DEFAULT_GRID.scaled(2))
    assert coarse.shape == (128, 128)
    assert coarse[0, 0] == 15 and coarse[5, 10] == 13 and coarse[5, 100] == 9
    assert _read_world_truth(seq, 10, DEFAULT_GRID) is None
    np.savez_compressed(seq / "bev_truth" / "000015.npz", other=truth)
    with pytest.raises(ValueError, match="no key 'classes'"):
        _read_world_truth(seq, 15, DEFAULT_GRID)


def test_rerun_on_a_finished_folder_reads_no_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every pair written and indexed: a rerun takes the statistics from OUT/XX/index.json,
    opens no scan, voxel or pair file and starts no shard; a pair changed on disk (or with
    other settings) is read again."""
    import perception.dataset as ds

    seq = make_sequence(tmp_path / "kitti", frames=11)
    (seq / "labels" / "000010.label").unlink()  # a frame that stays missing
    out = tmp_path / "pairs"
    first = build_dataset(tmp_path / "kitti", ["00"], out, progress=False, jobs=2)
    assert (out / "00" / "index.json").is_file()

    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("a finished folder was decoded again")

    for name in ("read_scan", "read_labels", "read_voxel_labels", "read_voxel_bits",
                 "read_pair", "build_pair"):  # fmt: skip
        monkeypatch.setattr(ds, name, forbidden)
    monkeypatch.setattr(ds, "run_shards", lambda shards, *a, **k: forbidden() if shards else [])
    again = build_dataset(tmp_path / "kitti", ["00"], out, progress=False, jobs=2)
    assert again.count("existing") == 2 and again.count("written") == 0
    assert again.count("missing") == 1 and "000010.label" in again.results[-1].missing
    d1, d2 = first.to_dict(), again.to_dict()
    assert d2["pairs_skipped_existing"] == 2 and d1["pairs_written"] == 2
    for key in ("mask_share_mean", "mask_share_std", "target_class_histogram", "missing"):
        assert d2[key] == d1[key]
    monkeypatch.undo()

    # A pair rewritten behind the index's back is read, not trusted.
    pair = out / "00" / "000005.npz"
    pair.write_bytes(pair.read_bytes())
    os.utime(pair, ns=(1, 1))
    reads: list[Path] = []
    real = ds.read_pair
    monkeypatch.setattr(ds, "read_pair", lambda p: reads.append(Path(p)) or real(p))
    build_dataset(tmp_path / "kitti", ["00"], out, progress=False)
    assert reads == [pair]
    # Other settings: the index does not vouch for the pairs.
    reads.clear()
    build_dataset(tmp_path / "kitti", ["00"], out, progress=False, bev=BevConfig(min_points=2))
    assert sorted(reads) == [out / "00" / "000000.npz", pair]
