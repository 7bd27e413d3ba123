"""SemanticKITTI file formats: round trips, hand-made byte fixtures, error messages."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.io import (
    VOXEL_SHAPE,
    Calib,
    Sequence,
    cam_poses_from_velo,
    format_calib_text,
    join_label,
    parse_calib_text,
    read_calib,
    read_image,
    read_labels,
    read_poses,
    read_scan,
    read_times,
    read_voxel_bits,
    read_voxel_labels,
    split_label,
    velo_poses,
    voxel_centres,
    write_calib,
    write_image,
    write_labels,
    write_poses,
    write_scan,
    write_times,
    write_voxel_bits,
    write_voxel_labels,
)

# Sequence 00 calib.txt as published (reference section 4).
SEQ00_CALIB = """\
P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""


def seq00_calib() -> Calib:
    return parse_calib_text(SEQ00_CALIB)


# -- scans and labels ------------------------------------------------------------------------


def test_scan_round_trip_and_little_endian(tmp_path: Path) -> None:
    pts = np.array([[1.5, -2.25, 0.5, 0.75], [10.0, 3.0, -1.7, 0.0]], dtype=np.float32)
    write_scan(tmp_path / "s.bin", pts)
    raw = (tmp_path / "s.bin").read_bytes()
    assert raw == struct.pack("<8f", *pts.reshape(-1))
    np.testing.assert_array_equal(read_scan(tmp_path / "s.bin"), pts)
    assert read_scan(tmp_path / "s.bin").dtype == np.float32


def test_scan_from_hand_written_bytes(tmp_path: Path) -> None:
    (tmp_path / "h.bin").write_bytes(struct.pack("<4f", 1.0, 2.0, 3.0, 0.5))
    np.testing.assert_array_equal(read_scan(tmp_path / "h.bin"), [[1.0, 2.0, 3.0, 0.5]])


def test_scan_wrong_size_names_file(tmp_path: Path) -> None:
    (tmp_path / "velodyne").mkdir()
    bad = tmp_path / "velodyne" / "000003.bin"
    bad.write_bytes(b"\0" * 20)
    with pytest.raises(ValueError, match=r"velodyne/000003\.bin has 20 bytes"):
        read_scan(bad)
    with pytest.raises(FileNotFoundError, match="000004.bin"):
        read_scan(tmp_path / "velodyne" / "000004.bin")
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        write_scan(tmp_path / "x.bin", np.zeros((3, 3), np.float32))


def test_labels_hand_bytes_split_and_join(tmp_path: Path) -> None:
    # raw 40 (road) instance 0; raw 10 (car) instance 7; raw 252 instance 65535.
    values = [40, 10 | (7 << 16), 252 | (0xFFFF << 16)]
    (tmp_path / "l.label").write_bytes(struct.pack("<3I", *values))
    lab = read_labels(tmp_path / "l.label", n_points=3)
    assert lab.dtype == np.uint32
    np.testing.assert_array_equal(lab, values)
    sem, inst = split_label(lab)
    assert sem.dtype == np.uint16 and inst.dtype == np.uint16
    np.testing.assert_array_equal(sem, [40, 10, 252])
    np.testing.assert_array_equal(inst, [0, 7, 0xFFFF])
    np.testing.assert_array_equal(join_label(sem, inst), lab)
    write_labels(tmp_path / "m.label", lab)
    assert (tmp_path / "m.label").read_bytes() == (tmp_path / "l.label").read_bytes()


def test_labels_count_mismatch_message(tmp_path: Path) -> None:
    (tmp_path / "labels").mkdir()
    p = tmp_path / "labels" / "000010.label"
    write_labels(p, np.zeros(5, np.uint32))
    with pytest.raises(ValueError, match=r"labels/000010\.label has 5 entries, scan has 4 points"):
        read_labels(p, n_points=4)
    p.write_bytes(b"\0" * 7)
    with pytest.raises(ValueError, match="not a multiple of 4"):
        read_labels(p)


# -- voxels ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("ijk", "byte_index", "byte_value"),
    [((0, 0, 0), 0, 0x80), ((0, 0, 7), 0, 0x01), ((0, 0, 8), 1, 0x80), ((0, 1, 0), 4, 0x80),
     ((1, 0, 0), 256 * 4, 0x80), ((255, 255, 31), 262143, 0x01)],
)  # fmt: skip
def test_voxel_bit_order(
    tmp_path: Path, ijk: tuple[int, int, int], byte_index: int, byte_value: int
) -> None:
    arr = np.zeros(VOXEL_SHAPE, dtype=bool)
    arr[ijk] = True
    write_voxel_bits(tmp_path / "v.bin", arr)
    data = (tmp_path / "v.bin").read_bytes()
    assert len(data) == 262144
    assert data[byte_index] == byte_value
    assert sum(1 for b in data if b) == 1
    back = read_voxel_bits(tmp_path / "v.bin")
    assert back.dtype == bool and back.shape == VOXEL_SHAPE
    assert np.argwhere(back).tolist() == [list(ijk)]


def test_voxel_bits_from_hand_bytes(tmp_path: Path) -> None:
    data = bytearray(262144)
    data[0] = 0b1010_0000  # voxels (0,0,0) and (0,0,2)
    data[5] = 0b0000_0010  # byte 5 = flat 40..47 -> (0,1,8..15); bit 1 -> flat 46 = (0,1,14)
    (tmp_path / "h.invalid").write_bytes(bytes(data))
    got = read_voxel_bits(tmp_path / "h.invalid")
    assert np.argwhere(got).tolist() == [[0, 0, 0], [0, 0, 2], [0, 1, 14]]


def test_voxel_bits_round_trip_random(tmp_path: Path) -> None:
    arr = np.random.default_rng(1).random(VOXEL_SHAPE) < 0.1
    write_voxel_bits(tmp_path / "r.occluded", arr)
    np.testing.assert_array_equal(read_voxel_bits(tmp_path / "r.occluded"), arr)


def test_voxel_labels_endianness_and_order(tmp_path: Path) -> None:
    # First three voxels by hand, little-endian uint16: (0,0,0)=40, (0,0,1)=0x0102, (0,0,2)=259.
    data = struct.pack("<3H", 40, 0x0102, 259) + b"\0" * (2 * 256 * 256 * 32 - 6)
    (tmp_path / "h.label").write_bytes(data)
    vox = read_voxel_labels(tmp_path / "h.label")
    assert vox.dtype == np.uint16 and vox.shape == VOXEL_SHAPE
    assert vox[0, 0, 0] == 40 and vox[0, 0, 1] == 0x0102 and vox[0, 0, 2] == 259
    assert np.count_nonzero(vox) == 3
    arr = np.zeros(VOXEL_SHAPE, np.uint16)
    arr[3, 2, 1] = 50
    write_voxel_labels(tmp_path / "w.label", arr)
    raw = (tmp_path / "w.label").read_bytes()
    flat = (3 * 256 + 2) * 32 + 1
    assert raw[2 * flat : 2 * flat + 2] == struct.pack("<H", 50)
    np.testing.assert_array_equal(read_voxel_labels(tmp_path / "w.label"), arr)


def test_voxel_wrong_sizes(tmp_path: Path) -> None:
    (tmp_path / "voxels").mkdir()
    (tmp_path / "voxels" / "000005.bin").write_bytes(b"\0" * 100)
    with pytest.raises(ValueError, match=r"voxels/000005\.bin has 100 bytes, expected 262144"):
        read_voxel_bits(tmp_path / "voxels" / "000005.bin")
    (tmp_path / "voxels" / "000005.label").write_bytes(b"\0" * 262144)
    with pytest.raises(ValueError, match=r"000005\.label has 262144 bytes, expected 4194304"):
        read_voxel_labels(tmp_path / "voxels" / "000005.label")
    with pytest.raises(ValueError, match="shape"):
        write_voxel_bits(tmp_path / "x.bin", np.zeros((256, 256, 31), bool))


def test_voxel_centres() -> None:
    c = voxel_centres(np.array([0, 255]), np.array([0, 128]), np.array([0, 10]))
    np.testing.assert_allclose(c, [[0.1, -25.5, -1.9], [51.1, 0.1, 0.1]])


# -- calibration -----------------------------------------------------------------------------


def test_calib_parse_seq00() -> None:
    c = seq00_calib()
    assert c.P2.shape == (3, 4) and c.P2.dtype == np.float64
    assert c.focal == pytest.approx(718.856)
    assert c.baseline == pytest.approx((45.38225 + 337.2877) / 718.856)
    assert 0.53 < c.baseline < 0.535
    assert c.Tr[2, 3] == pytest.approx(-0.2921968648686)
    assert c.Tr4.shape == (4, 4) and c.Tr4[3].tolist() == [0, 0, 0, 1]
    # A point 10 m ahead of the lidar lies ~10.3 m ahead of cam0 (z forward), ~0 across.
    cam = c.velo_to_cam0(np.array([[10.0, 0.0, 0.0]]))
    assert cam[0, 2] == pytest.approx(10.0 - 0.292, abs=0.01)
    assert abs(cam[0, 0]) < 0.05
    np.testing.assert_allclose(c.cam0_to_velo(cam), [[10.0, 0.0, 0.0]], atol=1e-9)
    # ... and projects near the principal point of image_2.
    uv, depth = c.project(np.array([[10.0, 0.0, 0.0], [-5.0, 0.0, 0.0]]))
    assert abs(uv[0, 0] - 607.19) < 10 and abs(uv[0, 1] - 185.2) < 10
    assert depth[0] > 9 and depth[1] < 0 and np.isnan(uv[1]).all()


def test_calib_round_trip_format(tmp_path: Path) -> None:
    c = seq00_calib()
    write_calib(tmp_path / "calib.txt", c)
    text = (tmp_path / "calib.txt").read_text()
    assert text.splitlines()[0].startswith("P0: 7.188560000000e+02 0.000000000000e+00")
    assert [ln.split(":")[0] for ln in text.splitlines()] == ["P0", "P1", "P2", "P3", "Tr"]
    assert read_calib(tmp_path / "calib.txt") == c
    assert format_calib_text(c) == text


def test_calib_errors() -> None:
    no_tr = "\n".join(SEQ00_CALIB.splitlines()[:4])
    with pytest.raises(ValueError, match="missing key.*Tr"):
        parse_calib_text(no_tr)
    short = SEQ00_CALIB.replace("P2: 7.188560000000e+02 ", "P2: ")
    with pytest.raises(ValueError, match="line 3: P2 has 11 values, expected 12"):
        parse_calib_text(short)
    with pytest.raises(ValueError, match="not a number"):
        parse_calib_text(SEQ00_CALIB.replace("P3: 7.188560000000e+02", "P3: abc"))
    with pytest.raises(ValueError, match="expected 'KEY: numbers'"):
        parse_calib_text("hello world\n")
    with pytest.raises(ValueError, match=r"Calib.P0 must be \(3, 4\)"):
        Calib(np.eye(3), np.eye(3, 4), np.eye(3, 4), np.eye(3, 4), np.eye(3, 4))


def test_calib_accepts_extra_keys_and_alias() -> None:
    text = SEQ00_CALIB.replace("Tr:", "Tr_velo_to_cam:") + "R0_rect: 1 0 0 0 1 0 0 0 1\n"
    assert parse_calib_text(text) == seq00_calib()


def test_calib_object_and_raw_layouts_apply_the_rectification() -> None:
    from perception.io import calib_from_fields, parse_calib_fields

    ref = seq00_calib()
    a = np.deg2rad(0.75)
    r0 = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    # Object layout: Tr_velo_to_cam maps to the unrectified cam0; R0_rect rectifies.
    unrect = r0.T @ ref.Tr
    fmt = " ".join
    obj = "\n".join([
        *(f"P{i}: " + fmt(f"{v:.12e}" for v in ref.P(i).ravel()) for i in range(4)),
        "R0_rect: " + fmt(f"{v:.12e}" for v in r0.ravel()),
        "Tr_velo_to_cam: " + fmt(f"{v:.12e}" for v in unrect.ravel()),
        "Tr_imu_to_velo: " + fmt(["0"] * 12),
    ])
    got = parse_calib_text(obj)
    assert np.allclose(got.Tr, ref.Tr, atol=1e-9)
    # Raw layout: calib_cam_to_cam (P_rect_0i, R_rect_00) + calib_velo_to_cam (R, T) in one text.
    raw = "\n".join([
        "calib_time: 09-Jan-2012 13:57:47",
        *(f"P_rect_0{i}: " + fmt(f"{v:.12e}" for v in ref.P(i).ravel()) for i in range(4)),
        "R_rect_00: " + fmt(f"{v:.12e}" for v in r0.ravel()),
        "R: " + fmt(f"{v:.12e}" for v in unrect[:, :3].ravel()),
        "T: " + fmt(f"{v:.12e}" for v in unrect[:, 3]),
    ])
    assert np.allclose(parse_calib_text(raw).Tr, ref.Tr, atol=1e-9)
    # Odometry colour calibration without Tr: fields parse, a default fills in on request.
    no_tr = "\n".join(SEQ00_CALIB.splitlines()[:4])
    fields = parse_calib_fields(no_tr)
    assert "Tr" not in fields
    assert np.array_equal(calib_from_fields(fields, default_tr=ref.Tr).Tr, ref.Tr)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda d: d.update(Tr=np.zeros((3, 4))), "Tr's 3x3 part is not a rotation"),
        (lambda d: d.update(P2=d["P3"], P3=d["P2"]), "swapped"),
        (lambda d: d["P2"].__setitem__((0, 0), 0.0), "P2 needs positive focal"),
        (lambda d: d.update(P2=np.zeros((3, 4))), "P2 needs positive focal"),
        (lambda d: d["P3"].__setitem__((0, 3), 1e308), "beyond 1e7"),
        (lambda d: d["P2"].__setitem__((2, 2), 0.0), "singular"),
    ],
)
def test_validate_calib_names_the_key(change, needle) -> None:
    from perception.io import validate_calib

    ref = seq00_calib()
    d = {k: np.array(getattr(ref, k)) for k in ("P0", "P1", "P2", "P3", "Tr")}
    validate_calib(ref)  # the real KITTI calibration passes
    change(d)
    with pytest.raises(ValueError, match=needle):
        validate_calib(Calib(**d))


# -- poses and times -------------------------------------------------------------------------


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = rng.uniform(-np.pi, np.pi)
        out[i, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        out[i, :3, 3] = rng.normal(size=3) * 10
    return out


def test_poses_round_trip_and_velo_conversion(tmp_path: Path) -> None:
    poses = _random_poses(4)
    write_poses(tmp_path / "poses.txt", poses)
    lines = (tmp_path / "poses.txt").read_text().splitlines()
    assert len(lines) == 4 and all(len(ln.split()) == 12 for ln in lines)
    back = read_poses(tmp_path / "poses.txt")
    np.testing.assert_allclose(back, poses, atol=1e-9)
    c = seq00_calib()
    vp = velo_poses(back, c)
    np.testing.assert_allclose(vp[1], np.linalg.inv(c.Tr4) @ poses[1] @ c.Tr4, atol=1e-12)
    np.testing.assert_allclose(cam_poses_from_velo(vp, c), back, atol=1e-9)


def test_velo_pose_moves_forward() -> None:
    # cam0 moving 1 m along its z (forward) is the lidar moving ~1 m along x.
    c = seq00_calib()
    p = np.eye(4)
    p[2, 3] = 1.0
    vp = velo_poses(p[None], c)[0]
    np.testing.assert_allclose(vp[:3, 3], [1.0, 0.0, 0.0], atol=0.02)


def test_poses_errors(tmp_path: Path) -> None:
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="poses.txt line 2: 11 values, expected 12"):
        read_poses(tmp_path / "poses.txt")


def test_times_round_trip(tmp_path: Path) -> None:
    t = np.arange(5) * 0.1036224
    write_times(tmp_path / "times.txt", t)
    assert (tmp_path / "times.txt").read_text().splitlines()[1] == "1.036224e-01"
    np.testing.assert_allclose(read_times(tmp_path / "times.txt"), t, rtol=1e-6)
    (tmp_path / "times.txt").write_text("0.0\n0.1 0.2\n")
    with pytest.raises(ValueError, match="line 2"):
        read_times(tmp_path / "times.txt")


# -- images and sequences --------------------------------------------------------------------


def test_image_round_trip_is_rgb(tmp_path: Path) -> None:
    img = np.zeros((4, 6, 3), np.uint8)
    img[0, 0] = (255, 0, 0)  # red in RGB
    write_image(tmp_path / "a.png", img)
    bgr = cv2.imread(str(tmp_path / "a.png"))
    assert bgr[0, 0].tolist() == [0, 0, 255]
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), img)
    (tmp_path / "b.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="b.png: not a readable image"):
        read_image(tmp_path / "b.png")


def test_sequence_lists_and_reads(tmp_path: Path) -> None:
    seq = tmp_path / "sequences" / "03"
    pts = np.random.default_rng(0).normal(size=(7, 4)).astype(np.float32)
    for i in (0, 1, 2, 5):
        write_scan(seq / "velodyne" / f"{i:06d}.bin", pts)
        write_labels(seq / "labels" / f"{i:06d}.label", np.full(7, 40, np.uint32))
    vox = np.zeros(VOXEL_SHAPE, np.uint16)
    vox[1, 2, 3] = 50
    write_voxel_labels(seq / "voxels" / "000000.label", vox)
    write_voxel_bits(seq / "voxels" / "000005.invalid", vox > 0)
    write_calib(seq / "calib.txt", seq00_calib())
    write_poses(seq / "poses.txt", _random_poses(6))
    s = Sequence(tmp_path, "3")
    assert s.name == "03"
    assert s.frames == (0, 1, 2, 5)
    assert s.voxel_frames == (0, 5)
    np.testing.assert_array_equal(s.scan(5), pts)
    np.testing.assert_array_equal(s.labels(1), np.full(7, 40))
    np.testing.assert_array_equal(s.voxel_labels(0), vox)
    assert s.voxel_invalid(5)[1, 2, 3]
    assert s.calib == seq00_calib()
    assert s.poses.shape == (6, 4, 4)
    assert s.image_size == (1241, 376)  # no image_2: the seq-00 size from the focal length
    write_image(seq / "image_2" / "000000.png", np.zeros((10, 20, 3), np.uint8))
    assert Sequence(tmp_path, "03").image_size == (20, 10)
    assert Sequence(tmp_path, "03").image(0).shape == (10, 20, 3)
    write_labels(seq / "labels" / "000002.label", np.zeros(8, np.uint32))
    with pytest.raises(ValueError, match=r"labels/000002\.label has 8 entries, scan has 7 points"):
        s.labels(2)
    with pytest.raises(FileNotFoundError, match="sequence 04 not found"):
        Sequence(tmp_path, "04")


def test_nominal_calibration_is_the_synthetic_rig() -> None:
    from perception.io import nominal_kitti_calib, validate_calib
    from perception.synth.stereo import kitti_calib

    assert nominal_kitti_calib() == kitti_calib()
    validate_calib(nominal_kitti_calib())
