"""Write synthetic sequences in the SemanticKITTI layout, resumably and deterministically.

Per sequence ``DIR/sequences/XX/``:

* ``velodyne/NNNNNN.bin``, ``labels/NNNNNN.label``: every frame (10 Hz);
* ``voxels/NNNNNN.{bin,label,invalid,occluded}``: every ``voxel.every``-th frame;
* ``image_2/``, ``image_3/`` (PNG RGB), and the extensions ``disparity/`` (uint16 PNG,
  ``round(d * 256)``, 0 = invalid: the KITTI stereo convention) and ``semantic_2/`` (uint16 PNG
  raw ids of the left view, 0 = sky): on voxel frames only by default (``stereo_every_frame``);
* ``bev_truth/NNNNNN.npz`` (key ``classes``: (H, W) uint8 train ids on ``bev_grid``, the
  complete world truth) and ``bev_truth/NNNNNN.png`` (preview): on voxel frames;
* ``calib.txt``, ``poses.txt`` (cam0 poses relative to frame 0), ``times.txt``, and
  ``synth.json`` (the settings that made the sequence; a resumed run must match them).

Determinism: sequence ``s`` of seed ``S`` draws its world from ``SeedSequence([S, s, 0])``,
its drive from ``[S, s, 3]`` and frame ``f``'s sensor noise from ``[S, s, 1, f]`` (lidar) and
``[S, s, 2, f]`` (cameras), so a frame's content does not depend on which frames were written
before: a resumed run rewrites exactly what an uninterrupted one would have.

Resumability: every file is written atomically; a frame's group of files (scan, voxels,
stereo, world-truth BEV) is skipped when all of its files exist. Voxel ground truth needs the
scans of its window: those are read back from disk when already written.

Parallel runs (``generate``: ``--jobs`` processes or ``--ray`` tasks, ``perception.parallel``)
shard by sequence, and split sequences into frame ranges when there are fewer sequences than
workers: a range writes its own frames' files, and simulates (or reads back) without writing
the scans outside it that its voxel frames' windows need. Every file is a function of
(seed, sequence, frame) only, so the files do not depend on the sharding or the worker count.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from perception.atomic import atomic_save_npz, atomic_write_bytes, atomic_write_text
from perception.grid import DEFAULT_GRID, GridSpec
from perception.io import (
    cam_poses_from_velo,
    read_labels,
    read_scan,
    write_calib,
    write_image,
    write_labels,
    write_poses,
    write_scan,
    write_times,
    write_voxel_bits,
    write_voxel_labels,
)
from perception.parallel import Backend, Shard, run_shards
from perception.render import render_bev, write_png
from perception.synth.lidar import LidarConfig, MeshLike, MeshScene, ray_directions, simulate_scan
from perception.synth.stereo import StereoConfig, disparity_to_png16, kitti_calib, render_stereo
from perception.synth.voxels import (
    VoxelGTConfig,
    WorldScan,
    to_world_scan,
    voxel_ground_truth,
    window_frames,
)

__all__ = [
    "PRESET_NAMES",
    "MIXED_CYCLE",
    "MIXED_V2_CYCLE",
    "MIXED_NAMES",
    "TEST_SEQUENCE_PRESET",
    "SynthConfig",
    "SequenceReport",
    "WorldLike",
    "preset_for_sequence",
    "sequence_rng",
    "sequence_world_seed",
    "default_world",
    "generate_sequence",
    "generate",
    "plan_shards",
    "progress_steps",
    "VOXEL_FRAME_STEPS",
    "STEREO_FRAME_STEPS",
    "frame_name",
    "sequence_world",
    "sequence_speed",
    "read_manifest",
    "config_with",
]

PRESET_NAMES: tuple[str, ...] = ("suburb", "downtown", "residential", "rural", "village", "town")
# "mixed" (world v3, the default): every sequence, test sequences included, cycles rural,
# village, town, so any four consecutive test sequences hold all three styles.
# "mixed-v2": the world-v2 cycle (downtown, suburb, residential) with sequence 10 (the held-out
# test sequence, suburban and green in the real data) a suburb.
MIXED_CYCLE: tuple[str, ...] = ("rural", "village", "town")
MIXED_V2_CYCLE: tuple[str, ...] = ("downtown", "suburb", "residential")
MIXED_NAMES: tuple[str, ...] = ("mixed", "mixed-v2")
TEST_SEQUENCE = 10
TEST_SEQUENCE_PRESET = "suburb"  # of mixed-v2

_STREAM_WORLD, _STREAM_LIDAR, _STREAM_CAMERA, _STREAM_DRIVE = 0, 1, 2, 3
# Progress steps, a scan counting 1: what a voxel frame and a stereo pair cost beside it in a
# default run (measured: docs/DATA.md, "Progress").
VOXEL_FRAME_STEPS = 14
STEREO_FRAME_STEPS = 10
FORMAT_VERSION = 1


class WorldLike(Protocol):
    """What the writer needs from a world (``perception.synth.world.World`` has it)."""

    @property
    def mesh(self) -> MeshLike: ...

    def drive(
        self, n_frames: int, rng: np.random.Generator, speed_mps: float = ..., dt: float = ...
    ) -> np.ndarray: ...

    def truth_bev(self, velo_pose: np.ndarray, grid: GridSpec) -> np.ndarray: ...


MakeWorld = Callable[[str, int, float], WorldLike]


def default_world(preset: str, seed: int, size_m: float) -> WorldLike:
    """The procedural world of ``perception.synth.world`` for a preset name."""
    from perception.synth.world import World

    return World.generate(preset, seed, size_m=size_m)


@dataclass(frozen=True)
class SynthConfig:
    """Everything that decides a generated data set (sizes in frames, metres, seconds)."""

    frames_per_sequence: int = 480
    preset: str = "mixed"
    seed: int = 0
    stereo: bool = True
    stereo_every_frame: bool = False  # False: stereo pairs on voxel frames only
    speed_mps: tuple[float, float] = (6.0, 10.0)  # each sequence draws its speed from this range
    world_size_m: float = 0.0  # 0: sized from the drive length (see world_size_for)
    dt: float = 0.1
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: StereoConfig = field(default_factory=StereoConfig)
    voxel: VoxelGTConfig = field(default_factory=VoxelGTConfig)
    bev_grid: GridSpec = DEFAULT_GRID

    def __post_init__(self) -> None:
        if self.frames_per_sequence < 1:
            raise ValueError(f"frames_per_sequence must be >= 1, got {self.frames_per_sequence}")
        if self.preset not in MIXED_NAMES and self.preset not in PRESET_NAMES:
            raise ValueError(
                f"preset must be one of {', '.join(PRESET_NAMES + MIXED_NAMES)}, got {self.preset!r}"
            )
        lo, hi = self.speed_mps
        if not 0 < lo <= hi:
            raise ValueError(f"speed_mps must be a range 0 < lo <= hi, got {self.speed_mps}")
        if self.world_size_m < 0 or self.dt <= 0:
            raise ValueError("world_size_m must be >= 0 and dt > 0")

    def world_size_for(self) -> float:
        """World side (m): given, or ~ a third of the longest drive (the route winds around
        blocks), at least 300 m, rounded up to 50 m."""
        if self.world_size_m > 0:
            return float(self.world_size_m)
        length = self.frames_per_sequence * self.dt * self.speed_mps[1]
        return float(max(300.0, 50.0 * math.ceil(length / 3.0 / 50.0)))

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["bev_grid"] = self.bev_grid.to_dict()
        return json.loads(json.dumps(d))  # tuples -> lists, as they read back from JSON

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SynthConfig:
        """Inverse of ``to_json`` (e.g. the ``config`` of a sequence's ``synth.json``)."""

        def tup(v: Any) -> Any:
            return tuple(tup(x) for x in v) if isinstance(v, list) else v

        flat = {
            k: tup(v) for k, v in d.items() if k not in ("lidar", "camera", "voxel", "bev_grid")
        }
        return cls(
            **flat,
            lidar=LidarConfig(**{k: tup(v) for k, v in d["lidar"].items()}),
            camera=StereoConfig(**{k: tup(v) for k, v in d["camera"].items()}),
            voxel=VoxelGTConfig(**{k: tup(v) for k, v in d["voxel"].items()}),
            bev_grid=GridSpec.from_dict(d["bev_grid"]),
        )


@dataclass(frozen=True)
class SequenceReport:
    """What one run did to one sequence (counts of groups written this run, seconds)."""

    sequence: int
    preset: str
    frames: int
    scans_written: int
    voxel_frames_written: int
    stereo_written: int
    bev_written: int
    seconds: float


def frame_name(frame: int) -> str:
    return f"{frame:06d}"


def preset_for_sequence(seq: int, preset: str) -> str:
    """Preset of sequence ``seq``: ``preset`` itself; for ``mixed`` the world-v3 cycle rural,
    village, town over 00, 01, 02, ...; for ``mixed-v2`` the cycle downtown, suburb,
    residential with sequence 10 a suburb."""
    if preset == "mixed":
        return MIXED_CYCLE[seq % len(MIXED_CYCLE)]
    if preset != "mixed-v2":
        return preset
    if seq == TEST_SEQUENCE:
        return TEST_SEQUENCE_PRESET
    return MIXED_V2_CYCLE[seq % len(MIXED_V2_CYCLE)]


def sequence_rng(seed: int, seq: int, stream: int, frame: int | None = None) -> np.random.Generator:
    """The generator of one stream of one sequence (and frame), from ``SeedSequence``."""
    key = [int(seed), int(seq), int(stream)] + ([] if frame is None else [int(frame)])
    return np.random.default_rng(np.random.SeedSequence(key))


def sequence_world_seed(seed: int, seq: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(seq), _STREAM_WORLD]).generate_state(1)[0])


def _write_png16(path: Path, arr: np.ndarray) -> None:
    """uint16 (H, W) -> 16-bit grey PNG, atomically."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr, dtype=np.uint16))
    if not ok:
        raise ValueError(f"could not encode 16-bit PNG for {path}")
    atomic_write_bytes(path, buf.tobytes())


class _Paths:
    def __init__(self, seq_dir: Path) -> None:
        self.root = seq_dir

    def scan(self, f: int) -> list[Path]:
        n = frame_name(f)
        return [self.root / "velodyne" / f"{n}.bin", self.root / "labels" / f"{n}.label"]

    def voxels(self, f: int) -> list[Path]:
        n = frame_name(f)
        return [self.root / "voxels" / f"{n}.{e}" for e in ("bin", "label", "invalid", "occluded")]

    def stereo(self, f: int) -> list[Path]:
        n = frame_name(f)
        return [
            self.root / d / f"{n}.png" for d in ("image_2", "image_3", "disparity", "semantic_2")
        ]

    def bev(self, f: int) -> list[Path]:
        n = frame_name(f)
        return [self.root / "bev_truth" / f"{n}.npz", self.root / "bev_truth" / f"{n}.png"]


def _done(paths: Iterable[Path]) -> bool:
    return all(p.is_file() for p in paths)


def _read_manifest_json(path: Path) -> dict[str, Any]:
    """A ``synth.json``, with the world-v2 mix of folders written before world v3 (config
    preset ``mixed``, a v2 preset for the sequence) renamed ``mixed-v2``, which it is now."""
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        raise ValueError(f"{path}: not valid JSON; delete it or use another --out") from None
    cfg = m.get("config", {})
    if cfg.get("preset") == "mixed" and m.get("preset") in MIXED_V2_CYCLE:
        m["config"] = {**cfg, "preset": "mixed-v2"}
    # Folders written before world v3.2 do not store the world settings. The v2 presets have
    # not changed since, so theirs are today's; a v3 folder of that time holds v3.0 or v3.1
    # worlds and is left without, which no current run matches.
    if "world" not in m and m.get("preset") in MIXED_V2_CYCLE:
        m["world"] = _world_json(m["preset"])
    # A setting added to WorldConfig later (world v3.4's kerb fences) is missing from older
    # files; it is read as its default, which leaves a world as it was before the setting
    # existed, so an older folder compares equal exactly when its preset has not changed since.
    if isinstance(m.get("world"), dict):
        m["world"] = {**_world_defaults_json(), **m["world"]}
    return m


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted paths of the keys whose values differ between two JSON objects."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return [] if old == new else [prefix or "(value)"]
    out: list[str] = []
    for k in sorted(set(old) | set(new)):
        out += _differences(old.get(k), new.get(k), f"{prefix}.{k}" if prefix else str(k))
    return out


def _check_manifest(path: Path, manifest: dict[str, Any]) -> None:
    if path.is_file():
        old = _read_manifest_json(path)
        if old != manifest:
            keys = _differences(old, manifest)
            diff = ", ".join(keys)
            hint = (" (world v3.1 turned porous foliage on in the v3 presets and retuned them: "
                    "a v3 folder written before it resumes only with the code of its time)"
                    if "config.lidar.porous_vegetation_m" in keys else
                    " (world v3.2 lowered and deepened the roadside thickets of the v3 presets, "
                    "v3.3 lowered them again, v3.4 added fences at the kerb: a v3 folder written "
                    "before resumes only with the code of its time)"
                    if any(k == "world" or k.startswith("world.") for k in keys) else "")
            raise ValueError(
                f"{path}: this sequence was generated with other settings ({diff}); "
                f"use the same options or another --out{hint}"
            )
    else:
        atomic_write_text(path, json.dumps(manifest, indent=2) + "\n")


def sequence_speed(cfg: SynthConfig, seq: int) -> float:
    """The drive speed (m/s) of sequence ``seq``: drawn first from its drive stream."""
    return float(sequence_rng(cfg.seed, seq, _STREAM_DRIVE).uniform(*cfg.speed_mps))


def sequence_world(
    cfg: SynthConfig, seq: int, make_world: MakeWorld = default_world
) -> tuple[WorldLike, np.ndarray]:
    """Regenerate sequence ``seq``'s world and its (N, 4, 4) velodyne poses in world
    coordinates, deterministically from (cfg.seed, seq)."""
    preset = preset_for_sequence(seq, cfg.preset)
    n = cfg.frames_per_sequence
    drive_rng = sequence_rng(cfg.seed, seq, _STREAM_DRIVE)
    speed = float(drive_rng.uniform(*cfg.speed_mps))
    world = make_world(preset, sequence_world_seed(cfg.seed, seq), cfg.world_size_for())
    poses = np.asarray(world.drive(n, drive_rng, speed_mps=speed, dt=cfg.dt), dtype=np.float64)
    if poses.shape != (n, 4, 4):
        raise ValueError(f"world.drive returned poses of shape {poses.shape}, expected {(n, 4, 4)}")
    # The roads are flat (z = 0): a sensor elsewhere than the lidar's mount means the world and
    # the sensor model disagree about the contract.
    height = poses[:, 2, 3]
    if np.abs(height - cfg.lidar.mount_height_m).max() > 0.5:
        raise ValueError(
            f"world.drive puts the lidar {height.min():.2f}-{height.max():.2f} m above z = 0, "
            f"LidarConfig.mount_height_m is {cfg.lidar.mount_height_m} m"
        )
    return world, poses


def read_manifest(seq_dir: str | Path) -> tuple[SynthConfig, dict[str, Any]]:
    """(config, manifest) of a generated sequence folder, from its ``synth.json``."""
    path = Path(seq_dir) / "synth.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (not a synthetic sequence?)")
    manifest = _read_manifest_json(path)
    return SynthConfig.from_json(manifest["config"]), manifest


def _world_defaults_json() -> dict[str, Any]:
    """``WorldConfig``'s defaults as ``synth.json`` stores a world (tuples as lists)."""
    from perception.synth.world import WorldConfig

    return json.loads(json.dumps(WorldConfig().to_dict()))


def _world_json(preset: str) -> dict[str, Any]:
    """The preset's ``WorldConfig`` as ``synth.json`` stores it (tuples as lists)."""
    from perception.synth.world import PRESETS

    return json.loads(json.dumps(PRESETS[preset].to_dict()))


def _manifest(seq: int, cfg: SynthConfig) -> dict[str, Any]:
    """What ``synth.json`` of sequence ``seq`` holds. ``world`` is the preset's
    ``WorldConfig``: a preset retuned later (world v3.2) no longer resumes a folder of the old
    worlds under the same name."""
    preset = preset_for_sequence(seq, cfg.preset)
    return {
        "format_version": FORMAT_VERSION,
        "sequence": seq,
        "preset": preset,
        "speed_mps": sequence_speed(cfg, seq),
        "world_size_m": cfg.world_size_for(),
        "config": cfg.to_json(),
        "world": _world_json(preset),
    }


def _write_sequence_files(
    seq_dir: Path, seq: int, cfg: SynthConfig, make_world: MakeWorld
) -> tuple[Any, np.ndarray, Any, str]:
    """Check the manifest, build the world, write calib / poses / times -> (world, poses
    (n, 4, 4) velodyne-to-world, calib, preset)."""
    preset = preset_for_sequence(seq, cfg.preset)
    n = cfg.frames_per_sequence
    _check_manifest(seq_dir / "synth.json", _manifest(seq, cfg))
    world, poses = sequence_world(cfg, seq, make_world)
    calib = kitti_calib(cfg.camera)
    write_calib(seq_dir / "calib.txt", calib)
    write_poses(seq_dir / "poses.txt", cam_poses_from_velo(np.linalg.inv(poses[0]) @ poses, calib))
    write_times(seq_dir / "times.txt", np.arange(n) * cfg.dt)
    return world, poses, calib, preset


@dataclass
class _VoxelPlan:
    """Which scans each pending voxel frame aggregates, and when each can be written.

    windows: voxel frame -> its scan frames; needed_by: scan frame -> voxel frames still
    needing it (its world scan is cached until this empties); ready_at: scan frame -> voxel
    frames whose window ends there."""

    windows: dict[int, np.ndarray]
    needed_by: dict[int, set[int]]
    ready_at: dict[int, list[int]]

    @classmethod
    def of(cls, pending: list[int], positions: np.ndarray, vcfg: Any) -> _VoxelPlan:
        windows = {v: window_frames(positions, v, vcfg) for v in pending}
        needed_by: dict[int, set[int]] = {}
        ready_at: dict[int, list[int]] = {}
        for v, frames in windows.items():
            for f in frames:
                needed_by.setdefault(int(f), set()).add(v)
            ready_at.setdefault(int(frames.max()), []).append(v)
        return cls(windows, needed_by, ready_at)


class _SequenceWriter:
    """The per-frame outputs of the frames ``owned`` of one sequence (scan, stereo, BEV truth,
    voxel truth), each skipped when already on disk; the ray-casting scene is built only if
    something needs it. Scans outside ``owned`` that a pending voxel window needs are read back
    or simulated, never written (their own range writes them)."""

    def __init__(
        self, paths: _Paths, seq: int, cfg: SynthConfig, world: Any, poses: np.ndarray,
        calib: Any, nthreads: int, owned: range | None = None,
    ) -> None:
        self.paths, self.seq, self.cfg = paths, seq, cfg
        self.world, self.poses, self.calib, self.nthreads = world, poses, calib, nthreads
        vcfg = cfg.voxel
        n = cfg.frames_per_sequence
        self.owned = range(n) if owned is None else owned
        voxel_frames = range(0, n, vcfg.every)
        self.stereo_frames = (
            set(range(n) if cfg.stereo_every_frame else voxel_frames) if cfg.stereo else set()
        )
        owned_voxel = [v for v in voxel_frames if v in self.owned]
        pending = [v for v in owned_voxel if not _done(paths.voxels(v))]
        self.voxel_frames_done = len(owned_voxel) - len(pending)  # on disk before this run
        self.plan = _VoxelPlan.of(pending, poses[:, :3, 3], vcfg)
        self._scene: MeshScene | None = None
        self._directions: np.ndarray | None = None
        self.cache: dict[int, WorldScan] = {}  # scan frame -> its points in the world frame
        self.current: dict[int, np.ndarray] = {}  # voxel frame -> its own scan's points
        self.counts = {"scan": 0, "vox": 0, "stereo": 0, "bev": 0}

    def scene(self) -> MeshScene:
        if self._scene is None:
            self._scene = MeshScene(self.world.mesh, nthreads=self.nthreads)
        return self._scene

    def frames(self) -> list[int]:
        """The frames to visit, in order: the owned ones and those pending windows need."""
        if len(self.owned) == self.cfg.frames_per_sequence:
            return list(self.owned)
        return sorted(set(self.owned) | set(self.plan.needed_by))

    def scan(self, f: int) -> None:
        """Write scan ``f`` (or read it back when a pending voxel frame needs it)."""
        scan_paths = self.paths.scan(f)
        needed = f in self.plan.needed_by
        if _done(scan_paths) and not needed:
            return
        if _done(scan_paths):
            points = read_scan(scan_paths[0])
            labels = read_labels(scan_paths[1], len(points))
        else:
            if self._directions is None:
                self._directions = ray_directions(self.cfg.lidar)
            rng = sequence_rng(self.cfg.seed, self.seq, _STREAM_LIDAR, f)
            scan = simulate_scan(self.scene(), self.poses[f], self.cfg.lidar, rng,
                                 self._directions)
            points, labels = scan.points, scan.labels
            if f in self.owned:
                write_scan(scan_paths[0], points)
                write_labels(scan_paths[1], labels)
                self.counts["scan"] += 1
        if needed:
            self.cache[f] = to_world_scan(points, labels, self.poses[f], self.cfg.voxel)
            if f in self.plan.windows:
                self.current[f] = points

    def stereo(self, f: int) -> None:
        if f not in self.stereo_frames or _done(self.paths.stereo(f)):
            return
        rng = sequence_rng(self.cfg.seed, self.seq, _STREAM_CAMERA, f)
        frame = render_stereo(self.scene(), self.poses[f], self.cfg.camera, rng, self.calib)
        left, right, disp, sem = self.paths.stereo(f)
        write_image(left, frame.left)
        write_image(right, frame.right)
        _write_png16(disp, disparity_to_png16(frame.disparity))
        _write_png16(sem, frame.semantic)
        self.counts["stereo"] += 1

    def bev(self, f: int) -> None:
        if f % self.cfg.voxel.every or _done(self.paths.bev(f)):
            return
        classes = np.asarray(self.world.truth_bev(self.poses[f], self.cfg.bev_grid), np.uint8)
        npz, png = self.paths.bev(f)
        atomic_save_npz(npz, classes=classes)
        write_png(png, render_bev(classes))
        self.counts["bev"] += 1

    def voxels_ready_at(self, f: int, progress: Callable[[int], None] | None = None) -> None:
        """Write the voxel truth of every frame whose window ends at scan ``f``, then drop the
        cached scans no pending voxel frame needs any more; ``progress(VOXEL_FRAME_STEPS)``
        after each voxel frame."""
        plan = self.plan
        for v in plan.ready_at.get(f, []):
            scans = [self.cache[int(j)] for j in plan.windows[v]]
            gt = voxel_ground_truth(self.current.pop(v), self.poses[v], scans, self.cfg.voxel)
            vbin, vlabel, vinvalid, voccluded = self.paths.voxels(v)
            write_voxel_bits(vbin, gt.bin)
            write_voxel_labels(vlabel, gt.label)
            write_voxel_bits(vinvalid, gt.invalid)
            write_voxel_bits(voccluded, gt.occluded)
            self.counts["vox"] += 1
            if progress is not None:
                progress(VOXEL_FRAME_STEPS)
            for j in plan.windows[v]:
                users = plan.needed_by[int(j)]
                users.discard(v)
                if not users:
                    self.cache.pop(int(j), None)


def generate_sequence(
    out: str | Path,
    seq: int,
    cfg: SynthConfig,
    make_world: MakeWorld = default_world,
    progress: Callable[[int], None] | None = None,
    nthreads: int = 0,
    frames: range | None = None,
) -> SequenceReport:
    """Write (or complete) sequence ``seq`` under ``out/sequences/XX``. ``progress(n)`` counts
    steps as they finish (``progress_steps``: per frame and per voxel frame, the voxel frames
    already on disk at once); ``nthreads`` bounds the ray caster's threads (0 =
    all); ``frames`` (a step-1 range, default all) limits the frames whose files this call
    writes."""
    t0 = time.perf_counter()
    n = cfg.frames_per_sequence
    owned = range(n) if frames is None else frames
    if owned.step != 1 or not 0 <= owned.start <= owned.stop <= n:
        raise ValueError(f"frames must be a step-1 range within 0..{n}, got {owned}")
    seq_dir = Path(out) / "sequences" / f"{seq:02d}"
    seq_dir.mkdir(parents=True, exist_ok=True)
    world, poses, calib, preset = _write_sequence_files(seq_dir, seq, cfg, make_world)
    writer = _SequenceWriter(_Paths(seq_dir), seq, cfg, world, poses, calib, nthreads, owned)
    report = progress if progress is not None else _no_progress
    if writer.voxel_frames_done:
        report(VOXEL_FRAME_STEPS * writer.voxel_frames_done)
    for f in writer.frames():
        writer.scan(f)
        if f in owned:
            writer.stereo(f)
            writer.bev(f)
            report(1 + (STEREO_FRAME_STEPS if f in writer.stereo_frames else 0))
        writer.voxels_ready_at(f, report)
    c = writer.counts
    return SequenceReport(
        sequence=seq,
        preset=preset,
        frames=len(owned),
        scans_written=c["scan"],
        voxel_frames_written=c["vox"],
        stereo_written=c["stereo"],
        bev_written=c["bev"],
        seconds=time.perf_counter() - t0,
    )


def _no_progress(n: int) -> None:
    pass


def progress_steps(cfg: SynthConfig, frames: range) -> int:
    """The progress steps of writing ``frames`` of one sequence: one per frame (its scan and
    truth BEV) plus ``STEREO_FRAME_STEPS`` where it has a stereo pair, ``VOXEL_FRAME_STEPS``
    per voxel frame."""
    every = cfg.voxel.every
    n_voxel = len(range(-(-frames.start // every) * every, frames.stop, every))
    n_stereo = 0 if not cfg.stereo else len(frames) if cfg.stereo_every_frame else n_voxel
    return len(frames) + VOXEL_FRAME_STEPS * n_voxel + STEREO_FRAME_STEPS * n_stereo


def plan_shards(cfg: SynthConfig, seqs: list[int], parallelism: int) -> list[tuple[int, range]]:
    """(sequence, frame range) shards: one per sequence, or with fewer sequences than
    ``parallelism`` each split into that many ranges (``ceil(parallelism / len(seqs))``, at
    most one per voxel frame), cut at voxel frames so that the ranges hold as many voxel
    frames each as can be. Which shards there are never changes the files written."""
    n, every = cfg.frames_per_sequence, cfg.voxel.every
    if not seqs:
        return []
    per = 1 if len(seqs) >= parallelism else -(-parallelism // len(seqs))
    voxel_frames = -(-n // every)
    per = max(1, min(per, voxel_frames))
    bounds = [every * (voxel_frames * k // per) for k in range(per)] + [n]
    return [(s, range(a, b)) for s in seqs for a, b in itertools.pairwise(bounds)]


def _shard(
    out: str, seq: int, frames: range, cfg: SynthConfig, make_world: MakeWorld, nthreads: int,
    progress: Callable[[int], None],
) -> SequenceReport:
    """One shard of ``generate``: the frames ``frames`` of sequence ``seq`` (a finished shard
    returns at once, without building its world)."""
    t0 = time.perf_counter()
    if _shard_done(Path(out) / "sequences" / f"{seq:02d}", seq, frames, cfg):
        progress(progress_steps(cfg, frames))
        preset = preset_for_sequence(seq, cfg.preset)
        return SequenceReport(seq, preset, len(frames), 0, 0, 0, 0, time.perf_counter() - t0)
    whole = len(frames) == cfg.frames_per_sequence
    return generate_sequence(
        out, seq, cfg, make_world, progress=progress, nthreads=nthreads,
        frames=None if whole else frames,
    )  # fmt: skip


def _shard_done(seq_dir: Path, seq: int, frames: range, cfg: SynthConfig) -> bool:
    """Whether every file of the shard is on disk, written with these settings."""
    if not _done(seq_dir / name for name in ("synth.json", "calib.txt", "poses.txt", "times.txt")):
        return False
    try:
        if _read_manifest_json(seq_dir / "synth.json") != _manifest(seq, cfg):
            return False  # generate_sequence raises the error naming the difference
    except (OSError, ValueError):
        return False
    paths = _Paths(seq_dir)
    every = cfg.voxel.every
    for f in frames:
        groups = [paths.scan(f)]
        if f % every == 0:
            groups += [paths.voxels(f), paths.bev(f)]
        if cfg.stereo and (cfg.stereo_every_frame or f % every == 0):
            groups.append(paths.stereo(f))
        if not all(_done(g) for g in groups):
            return False
    return True


def _merge(reports: list[SequenceReport]) -> SequenceReport:
    """The report of a sequence from its shards' (counts and seconds summed)."""
    first = reports[0]
    if len(reports) == 1:
        return first
    return dataclasses.replace(
        first,
        frames=sum(r.frames for r in reports),
        scans_written=sum(r.scans_written for r in reports),
        voxel_frames_written=sum(r.voxel_frames_written for r in reports),
        stereo_written=sum(r.stereo_written for r in reports),
        bev_written=sum(r.bev_written for r in reports),
        seconds=sum(r.seconds for r in reports),
    )


def generate(
    out: str | Path,
    cfg: SynthConfig,
    sequences: Iterable[int],
    jobs: int = 1,
    make_world: MakeWorld = default_world,
    show_progress: bool = True,
    backend: Backend | None = None,
) -> list[SequenceReport]:
    """Generate ``sequences`` under ``out`` on ``backend`` (default: ``jobs`` processes, one
    shard each at a time; ``perception.parallel``), one tqdm bar over all the work (steps:
    ``progress_steps``). Shards: see
    ``plan_shards``. Returns one report per sequence (its shards' summed), in sequence order.
    ``make_world`` must be a module-level function when the backend is not serial."""
    from tqdm import tqdm

    seqs = list(sequences)
    if backend is None:
        if jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {jobs}")
        backend = Backend("serial" if jobs == 1 else "processes", jobs)
    plan = plan_shards(cfg, seqs, 1 if backend.kind == "serial" else backend.parallelism)
    nthreads = backend.threads_per_worker() if len(plan) > 1 else 0
    shards = [Shard(_shard, (str(out), s, r, cfg, make_world, nthreads)) for s, r in plan]
    total = sum(progress_steps(cfg, r) for _, r in plan)
    # steps, not frames: a voxel frame (its 70 m window of scans accumulated, its visibility
    # masks) weighs VOXEL_FRAME_STEPS scans and a stereo pair STEREO_FRAME_STEPS, so the bar
    # does not stall near its end, where the voxel frames whose windows reach the last scans
    # are written
    bar = tqdm(total=total, unit="step", desc="synth", disable=not show_progress)
    try:
        parts: list[SequenceReport] = run_shards(shards, backend, progress=bar.update)
    finally:
        bar.close()
    by_seq: dict[int, list[SequenceReport]] = {}
    for r in parts:
        by_seq.setdefault(r.sequence, []).append(r)
    return [_merge(by_seq[s]) for s in sorted(by_seq)]


def config_with(cfg: SynthConfig, **changes: Any) -> SynthConfig:
    """``dataclasses.replace`` for the nested configs too: keys like ``lidar__azimuth_steps``."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for k, v in changes.items():
        if "__" in k:
            outer, inner = k.split("__", 1)
            nested.setdefault(outer, {})[inner] = v
        else:
            flat[k] = v
    for outer, sub in nested.items():
        flat[outer] = dataclasses.replace(getattr(cfg, outer), **sub)
    return dataclasses.replace(cfg, **flat)
