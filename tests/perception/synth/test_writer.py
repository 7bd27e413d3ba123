"""The synthetic data set writer: layout, round trip through perception.io, determinism,
resumability and the ``imagine synth`` command (toy world, few frames, small sensors)."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.grid import GridSpec
from perception.io import (
    Sequence,
    read_calib,
    read_labels,
    read_poses,
    read_scan,
    read_times,
    read_voxel_bits,
    read_voxel_labels,
    velo_poses,
)
from perception.parallel import Backend
from perception.render import read_bev_png
from perception.sequences import parse_sequence_numbers as parse_sequences
from perception.synth.lidar import LidarConfig, MeshScene, simulate_scan
from perception.synth.stereo import StereoConfig, kitti_calib, render_stereo
from perception.synth.voxels import VoxelGTConfig, to_world_scan, voxel_ground_truth, window_frames
from perception.synth.writer import (
    MIXED_CYCLE,
    MIXED_V2_CYCLE,
    SynthConfig,
    generate,
    generate_sequence,
    plan_shards,
    preset_for_sequence,
    progress_steps,
    read_manifest,
    sequence_rng,
    sequence_world,
)
from service.cli import main
from tests.perception.synth.toyworld import ToyWorld

CAM = StereoConfig(width=160, height=48, fx=144.0, fy=144.0, cx=80.0, cy=24.0,
                   p1_tx=-144.0 * 0.537, p2_tx=144.0 * 0.0622, p3_tx=-144.0 * 0.4706)  # fmt: skip
CFG = SynthConfig(
    frames_per_sequence=11,
    preset="suburb",
    seed=3,
    lidar=LidarConfig(azimuth_steps=128),
    camera=CAM,
    voxel=VoxelGTConfig(window_m=12.0),
    speed_mps=(7.0, 9.0),
)


def toy_world(preset: str, seed: int, size_m: float) -> ToyWorld:
    return ToyWorld()


def all_files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate(out, CFG, [4], make_world=toy_world, show_progress=False)
    return out


def test_layout_and_round_trip(written: Path) -> None:
    d = written / "sequences" / "04"
    n = CFG.frames_per_sequence
    assert sorted(p.name for p in (d / "velodyne").iterdir()) == [f"{i:06d}.bin" for i in range(n)]
    assert sorted(p.name for p in (d / "labels").iterdir()) == [f"{i:06d}.label" for i in range(n)]
    vox = sorted(p.name for p in (d / "voxels").iterdir())
    assert vox == sorted(
        f"{i:06d}.{e}" for i in (0, 5, 10) for e in ("bin", "label", "invalid", "occluded")
    )
    for sub in ("image_2", "image_3", "disparity", "semantic_2"):
        assert sorted(p.name for p in (d / sub).iterdir()) == [
            "000000.png",
            "000005.png",
            "000010.png",
        ]
    assert sorted(p.name for p in (d / "bev_truth").iterdir()) == sorted(
        f"{i:06d}.{e}" for i in (0, 5, 10) for e in ("npz", "png")
    )
    seq = Sequence(written, 4)
    assert seq.frames == tuple(range(n)) and seq.voxel_frames == (0, 5, 10)
    assert seq.image_size == (CAM.width, CAM.height)

    # scans and labels read back bit-exactly what the simulator makes for that frame
    world, poses = sequence_world(CFG, 4, toy_world)
    assert poses.shape == (n, 4, 4)
    scene = MeshScene(world.mesh)
    scans = [
        simulate_scan(scene, poses[f], CFG.lidar, sequence_rng(CFG.seed, 4, 1, f)) for f in range(n)
    ]
    for f in (0, 7):
        np.testing.assert_array_equal(read_scan(d / "velodyne" / f"{f:06d}.bin"), scans[f].points)
        np.testing.assert_array_equal(read_labels(d / "labels" / f"{f:06d}.label"), scans[f].labels)

    # calib, poses (cam0, relative to frame 0), times
    calib = read_calib(d / "calib.txt")
    assert calib == kitti_calib(CAM)
    cam = read_poses(d / "poses.txt")
    np.testing.assert_allclose(cam[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(velo_poses(cam, calib), np.linalg.inv(poses[0]) @ poses, atol=1e-9)
    np.testing.assert_allclose(read_times(d / "times.txt"), np.arange(n) * 0.1, atol=1e-9)

    # voxel files: exactly the ground truth computed from the same scans
    v = 5
    frames = window_frames(poses[:, :3, 3], v, CFG.voxel)
    ws = [to_world_scan(scans[j].points, scans[j].labels, poses[j], CFG.voxel) for j in frames]
    gt = voxel_ground_truth(scans[v].points, poses[v], ws, CFG.voxel)
    np.testing.assert_array_equal(read_voxel_labels(d / "voxels" / "000005.label"), gt.label)
    for ext in ("bin", "invalid", "occluded"):
        np.testing.assert_array_equal(
            read_voxel_bits(d / "voxels" / f"000005.{ext}"), getattr(gt, ext)
        )
    np.testing.assert_array_equal(seq.voxel_labels(v), gt.label)

    # stereo: images, KITTI uint16 disparity, uint16 semantics of the left view
    frame = render_stereo(scene, poses[v], CAM, sequence_rng(CFG.seed, 4, 2, v), calib)
    np.testing.assert_array_equal(seq.image(v, 2), frame.left)
    np.testing.assert_array_equal(seq.image(v, 3), frame.right)
    disp = cv2.imread(str(d / "disparity" / "000005.png"), cv2.IMREAD_UNCHANGED)
    assert disp.dtype == np.uint16
    np.testing.assert_array_equal(disp, np.rint(frame.disparity * 256).astype(np.uint16))
    sem = cv2.imread(str(d / "semantic_2" / "000005.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(sem, frame.semantic)

    # world-truth BEV and its preview
    classes = np.load(d / "bev_truth" / "000005.npz")["classes"]
    np.testing.assert_array_equal(classes, world.truth_bev(poses[v], CFG.bev_grid))
    assert classes.shape == GridSpec().shape and classes.dtype == np.uint8
    png_classes, _ = read_bev_png(d / "bev_truth" / "000005.png")
    np.testing.assert_array_equal(png_classes, classes)
    manifest = json.loads((d / "synth.json").read_text())
    assert manifest["sequence"] == 4 and manifest["preset"] == "suburb"
    assert manifest["config"]["lidar"]["azimuth_steps"] == 128
    assert read_manifest(d) == (CFG, manifest)


def test_deterministic_for_a_seed(tmp_path: Path, written: Path) -> None:
    generate(tmp_path / "a", CFG, [4], make_world=toy_world, show_progress=False)
    assert all_files(tmp_path / "a") == all_files(written)
    other = dataclasses.replace(CFG, seed=4)
    generate(tmp_path / "b", other, [4], make_world=toy_world, show_progress=False)
    a, b = all_files(tmp_path / "a"), all_files(tmp_path / "b")
    assert a.keys() == b.keys()
    assert a["sequences/04/velodyne/000003.bin"] != b["sequences/04/velodyne/000003.bin"]


def test_resume_rewrites_only_what_is_missing(tmp_path: Path, written: Path) -> None:
    out = tmp_path / "r"
    generate(out, CFG, [4], make_world=toy_world, show_progress=False)
    d = out / "sequences" / "04"
    for rel in (
        "velodyne/000006.bin",
        "voxels/000005.label",
        "image_3/000010.png",
        "bev_truth/000000.npz",
    ):
        (d / rel).unlink()
    rep = generate_sequence(out, 4, CFG, make_world=toy_world)
    assert (rep.scans_written, rep.voxel_frames_written, rep.stereo_written, rep.bev_written) == (
        1,
        1,
        1,
        1,
    )
    assert all_files(out) == all_files(written)
    again = generate_sequence(out, 4, CFG, make_world=toy_world)
    assert (
        again.scans_written,
        again.voxel_frames_written,
        again.stereo_written,
        again.bev_written,
    ) == (0, 0, 0, 0)
    # other settings in the same folder are refused, naming the manifest and the setting
    with pytest.raises(ValueError, match=r"synth.json.*config\.seed"):
        generate_sequence(out, 4, dataclasses.replace(CFG, seed=9), make_world=toy_world)
    porous = dataclasses.replace(CFG, lidar=dataclasses.replace(CFG.lidar,
                                                                porous_vegetation_m=1.0))
    with pytest.raises(ValueError, match=r"config\.lidar\.porous_vegetation_m.*world v3\.1"):
        generate_sequence(out, 4, porous, make_world=toy_world)


def test_parallel_jobs_match_serial(tmp_path: Path) -> None:
    cfg = dataclasses.replace(CFG, frames_per_sequence=3, stereo=False)
    generate(tmp_path / "s", cfg, [1, 2], make_world=toy_world, show_progress=False)
    generate(tmp_path / "p", cfg, [1, 2], jobs=2, make_world=toy_world, show_progress=False)
    assert all_files(tmp_path / "s") == all_files(tmp_path / "p")
    assert not (tmp_path / "p" / "sequences" / "01" / "image_2").exists()


def file_hashes(root: Path) -> dict[str, str]:
    return {k: hashlib.sha256(v).hexdigest() for k, v in all_files(root).items()}


def no_world(preset: str, seed: int, size_m: float) -> ToyWorld:
    raise AssertionError("a finished shard must not build its world")


def test_plan_shards() -> None:
    cfg = dataclasses.replace(CFG, frames_per_sequence=23)  # voxel frames 0, 5, 10, 15, 20
    whole = range(23)
    assert plan_shards(cfg, [1, 2], 1) == plan_shards(cfg, [1, 2], 2) == [(1, whole), (2, whole)]
    assert plan_shards(cfg, [1], 2) == [(1, range(0, 10)), (1, range(10, 23))]
    assert plan_shards(cfg, [1, 2], 3) == [
        (1, range(0, 10)), (1, range(10, 23)), (2, range(0, 10)), (2, range(10, 23))
    ]  # fmt: skip
    five = [(1, range(a, b)) for a, b in ((0, 5), (5, 10), (10, 15), (15, 20), (20, 23))]
    assert plan_shards(cfg, [1], 9) == five  # at most one range per voxel frame
    assert plan_shards(dataclasses.replace(CFG, frames_per_sequence=3), [1], 4) == [(1, range(3))]
    assert plan_shards(cfg, [], 2) == []


def test_frame_ranges_write_the_whole_sequence(tmp_path: Path, written: Path) -> None:
    """Frame ranges of one sequence, written one after the other in any order (a range
    simulates the scans outside it that its voxel windows need, or reads them back), make the
    files of one whole run."""
    out = tmp_path / "f"
    d = out / "sequences" / "04"
    late = generate_sequence(out, 4, CFG, make_world=toy_world, frames=range(5, 11))
    assert (late.frames, late.scans_written, late.voxel_frames_written, late.bev_written) == (
        6, 6, 2, 2
    )  # fmt: skip
    assert not (d / "velodyne" / "000004.bin").exists()  # needed by frame 5, not written
    early = generate_sequence(out, 4, CFG, make_world=toy_world, frames=range(0, 5))
    assert (early.scans_written, early.voxel_frames_written, early.stereo_written) == (5, 1, 1)
    assert file_hashes(out) == file_hashes(written)
    for bad in (range(0, 12), range(0, 11, 2)):
        with pytest.raises(ValueError, match="frames must be"):
            generate_sequence(out, 4, CFG, make_world=toy_world, frames=bad)


def test_one_sequence_on_two_processes_matches_serial(tmp_path: Path, written: Path) -> None:
    reports = generate(tmp_path / "p", CFG, [4], jobs=2, make_world=toy_world, show_progress=False)
    assert file_hashes(tmp_path / "p") == file_hashes(written)
    assert [(r.sequence, r.frames, r.scans_written, r.voxel_frames_written) for r in reports] == [
        (4, 11, 11, 3)
    ]


def test_a_finished_shard_is_skipped(tmp_path: Path, written: Path) -> None:
    from perception.synth.writer import _shard

    out = tmp_path / "done"
    shutil.copytree(written, out)
    (r,) = generate(out, CFG, [4], make_world=no_world, show_progress=False)
    assert (r.frames, r.scans_written, r.voxel_frames_written, r.stereo_written) == (11, 0, 0, 0)
    (out / "sequences" / "04" / "velodyne" / "000007.bin").unlink()
    seen: list[int] = []
    early = _shard(str(out), 4, range(0, 5), CFG, no_world, 1, seen.append)  # still complete
    assert (early.frames, early.scans_written) == (5, 0)
    assert sum(seen) == progress_steps(CFG, range(0, 5))  # its frames' steps, counted at once
    with pytest.raises(AssertionError, match="must not build its world"):
        _shard(str(out), 4, range(5, 11), CFG, no_world, 1, seen.append)
    (r,) = generate(out, CFG, [4], make_world=toy_world, show_progress=False)
    assert r.scans_written == 1 and file_hashes(out) == file_hashes(written)
    # other settings are still refused (the fast path does not hide the manifest check)
    with pytest.raises(ValueError, match="synth.json"):
        generate(out, dataclasses.replace(CFG, seed=9), [4], make_world=toy_world,
                 show_progress=False)  # fmt: skip


needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="ray is not installed (the [ray] extra)"
)


@needs_ray
def test_ray_two_workers_match_serial(tmp_path: Path) -> None:
    """``--ray`` with 2 workers (a local Ray started and stopped for the run): the same files,
    byte for byte, as the serial run; a second run finds every shard finished."""
    cfg = dataclasses.replace(CFG, frames_per_sequence=6)
    generate(tmp_path / "s", cfg, [1, 2], make_world=toy_world, show_progress=False)
    ray2 = Backend("ray", 2)
    reports = generate(tmp_path / "r", cfg, [1, 2], make_world=toy_world, show_progress=False,
                       backend=ray2)  # fmt: skip
    assert file_hashes(tmp_path / "r") == file_hashes(tmp_path / "s")
    assert [(r.sequence, r.scans_written, r.voxel_frames_written) for r in reports] == [
        (1, 6, 2), (2, 6, 2)
    ]  # fmt: skip
    import ray

    assert not ray.is_initialized()  # the run's own Ray is stopped after it


@pytest.fixture
def local_ray() -> Iterator[None]:
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="warning",
             object_store_memory=100 * 2**20)  # fmt: skip
    try:
        yield
    finally:
        ray.shutdown()


@needs_ray
def test_ray_frame_ranges_do_not_depend_on_workers(
    tmp_path: Path, written: Path, local_ray: None
) -> None:
    """One sequence on Ray: 2 workers split it into frame ranges, 1 worker does not; both
    write the serial run's files."""
    for workers in (2, 1):
        out = tmp_path / f"w{workers}"
        (r,) = generate(out, CFG, [4], make_world=toy_world, show_progress=False,
                        backend=Backend("ray", workers))  # fmt: skip
        assert file_hashes(out) == file_hashes(written)
        assert (r.frames, r.scans_written, r.voxel_frames_written) == (11, 11, 3)


def test_sequence_parsing_and_presets() -> None:
    assert parse_sequences("00-10") == list(range(11))
    assert parse_sequences("3") == [3]
    assert parse_sequences("0,2,5-7,2") == [0, 2, 5, 6, 7]
    for bad in ("a-b", "5-2", "", "100"):
        with pytest.raises(ValueError, match="--sequences"):
            parse_sequences(bad)
    v2 = [preset_for_sequence(s, "mixed-v2") for s in range(11)]
    assert v2[10] == "suburb"
    assert set(v2[:10]) == {"suburb", "downtown", "residential"}
    assert v2[0] == v2[3] and v2[0] != v2[1]
    assert preset_for_sequence(10, "downtown") == "downtown"
    # World v3 (the default mix): any four consecutive sequences, e.g. the test worlds 10-13,
    # hold all three v3 styles.
    v3 = [preset_for_sequence(s, "mixed") for s in range(10, 14)]
    assert set(v3) == {"rural", "village", "town"}


def test_cli_rejects_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["synth", "--out", str(tmp_path), "--sequences", "x"]) == 2
    assert "--sequences" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path), "--jobs", "0"]) == 2
    assert "--jobs" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path), "--frames-per-sequence", "0"]) == 2
    assert "frames_per_sequence" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["synth", "--out", str(tmp_path), "--preset", "moon"])


def test_cli_defaults_match_the_writer() -> None:
    """The synth CLI spells out the writer's defaults (to keep ``imagine --help`` free of
    open3d and numba); they must not drift from SynthConfig."""
    from perception.synth import cli as synth_cli
    from perception.synth.writer import PRESET_NAMES

    cfg = SynthConfig()
    assert synth_cli.PRESET_NAMES == PRESET_NAMES
    assert cfg.frames_per_sequence == synth_cli.DEFAULT_FRAMES_PER_SEQUENCE
    assert cfg.preset == synth_cli.DEFAULT_PRESET
    assert cfg.seed == synth_cli.DEFAULT_SEED
    assert cfg.stereo == synth_cli.DEFAULT_STEREO
    assert cfg.lidar.azimuth_steps == synth_cli.DEFAULT_AZIMUTH_STEPS
    # World v3.1: porous foliage in the v3 presets only (the writer's own default is solid).
    assert set(synth_cli.V3_PRESETS) == {*MIXED_CYCLE, "mixed"}
    assert cfg.lidar.porous_vegetation_m == 0.0
    assert synth_cli.default_porous_foliage("mixed") == synth_cli.V3_POROUS_FOLIAGE_M > 0
    for v2 in ("mixed-v2", *MIXED_V2_CYCLE):
        assert synth_cli.default_porous_foliage(v2) == 0.0


def test_cli_porous_foliage_reaches_the_manifest(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    args = ["synth", "--out", str(tmp_path), "--sequences", "0", "--frames-per-sequence", "1",
            "--no-stereo", "--azimuth-steps", "64", "--quiet"]
    assert main([*args, "--porous-foliage", "-1"]) == 2
    assert "--porous-foliage" in capsys.readouterr().err
    assert main(args) == 0  # preset mixed: v3.1
    cfg, _ = read_manifest(tmp_path / "sequences" / "00")
    assert cfg.lidar.porous_vegetation_m == 1.0
    assert main([*args, "--porous-foliage", "0"]) == 2  # a v3.0 run refuses the v3.1 folder
    assert "porous_vegetation_m" in capsys.readouterr().err


def test_manifest_stores_the_world_and_refuses_v3_folders_written_before_v3_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """synth.json holds the preset's WorldConfig; a folder without it resumes only for the
    world-v2 presets, which have not changed since."""
    from perception.synth.world import PRESETS

    base = ["synth", "--sequences", "0", "--frames-per-sequence", "1", "--no-stereo",
            "--azimuth-steps", "64", "--quiet"]  # fmt: skip
    for preset, resumes in (("mixed", False), ("mixed-v2", True)):
        out = tmp_path / preset
        args = [*base, "--out", str(out), "--preset", preset]
        assert main(args) == 0
        path = out / "sequences" / "00" / "synth.json"
        m = json.loads(path.read_text(encoding="utf-8"))
        assert m["world"]["name"] == m["preset"]
        assert m["world"]["roadside_veg_height_m"] == list(PRESETS[m["preset"]].roadside_veg_height_m)
        del m["world"]
        path.write_text(json.dumps(m), encoding="utf-8")
        capsys.readouterr()
        assert main(args) == (0 if resumes else 2)
        err = capsys.readouterr().err
        assert ("world v3.2" in err) == (not resumes)


def test_a_v3_2_folder_refuses_to_resume_under_v3_3_and_names_the_setting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """World v3.3 lowered the roadside thickets: a folder whose stored world has v3.2's 1.0-2.5 m
    refuses, and the error names the nested setting."""
    out = tmp_path / "v32"
    args = ["synth", "--sequences", "0", "--frames-per-sequence", "1", "--no-stereo",
            "--azimuth-steps", "64", "--quiet", "--out", str(out), "--preset", "rural"]  # fmt: skip
    assert main(args) == 0
    path = out / "sequences" / "00" / "synth.json"
    m = json.loads(path.read_text(encoding="utf-8"))
    assert m["world"]["roadside_veg_height_m"] == [0.9, 2.3]
    m["world"]["roadside_veg_height_m"] = [1.0, 2.5]
    path.write_text(json.dumps(m), encoding="utf-8")
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "world.roadside_veg_height_m" in err and "v3.3" in err


def test_a_v3_3_folder_refuses_under_v3_4_while_a_v2_folder_of_then_resumes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """World v3.4 added fences at the kerb: a stored world written before has no fence keys.
    Read as "no fences", a v3 folder of that time refuses and the error names the setting; a v2
    folder (its presets have no fences) resumes."""
    for preset, resumes in (("rural", False), ("suburb", True)):
        out = tmp_path / preset
        args = ["synth", "--sequences", "0", "--frames-per-sequence", "1", "--no-stereo",
                "--azimuth-steps", "64", "--quiet", "--out", str(out), "--preset", preset]  # fmt: skip
        assert main(args) == 0
        path = out / "sequences" / "00" / "synth.json"
        m = json.loads(path.read_text(encoding="utf-8"))
        assert m["world"]["roadside_fence_prob"] == (0.0 if resumes else 0.75)
        for key in ("roadside_fence_prob", "roadside_fence_height_m", "roadside_fence_gap_prob"):
            del m["world"][key]
        path.write_text(json.dumps(m), encoding="utf-8")
        capsys.readouterr()
        assert main(args) == (0 if resumes else 2)
        err = capsys.readouterr().err
        assert ("world.roadside_fence_prob" in err and "v3.4" in err) == (not resumes)


def test_world_v2_folders_written_as_mixed_read_and_resume_as_mixed_v2(tmp_path: Path) -> None:
    """Folders generated before world v3 stored the v2 mix as preset "mixed": they regenerate
    the same (v2) worlds and resume under --preset mixed-v2, while a v3 "mixed" run refuses them."""
    cfg = dataclasses.replace(CFG, preset="mixed-v2")
    out = tmp_path / "old"
    generate(out, cfg, [4], make_world=toy_world, show_progress=False)
    path = out / "sequences" / "04" / "synth.json"
    m = json.loads(path.read_text())
    assert m["preset"] == "suburb" and m["config"]["preset"] == "mixed-v2"
    m["config"]["preset"] = "mixed"  # as a pre-v3 writer stored it
    path.write_text(json.dumps(m, indent=2) + "\n")
    read_cfg, _ = read_manifest(path.parent)
    assert read_cfg.preset == "mixed-v2"
    before = all_files(out)
    generate(out, cfg, [4], make_world=toy_world, show_progress=False)  # resumes, rewrites nothing
    assert all_files(out) == before
    with pytest.raises(ValueError, match="other settings"):
        generate(out, dataclasses.replace(CFG, preset="mixed"), [4], make_world=toy_world,
                 show_progress=False)  # fmt: skip
