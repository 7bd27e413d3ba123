"""Evaluation of the stereo path on synthetic sequences (``imagine eval-stereo``).

Per voxel frame with a stereo pair (``image_2``, ``image_3``, ``disparity``, ``semantic_2``):

1. **Disparity**: SGBM (and PSMNet when a checkpoint is given) against ``disparity/`` ground
   truth: EPE, D1-all, density, D1-all dense (``perception.stereo.metrics``).
2. **Segmentation**: the segmenter's train ids against ``semantic_2`` (raw -> train ids):
   mIoU over the classes present, pixel accuracy.
3. **BEV**: maps built by the shared pipeline (``perception.pipeline``) from
   - stereo: SGBM disparity + the segmenter's labels (what the service does),
   - stereo, SGBM + true pixel labels (isolates the disparity's share of the error),
   - stereo, true disparity + true pixel labels (the best a stereo map can do at 35 m),
   - PSMNet + the segmenter (with ``--psmnet``),
   - lidar: the scan with its true point labels (the method's lidar input),
   scored against two truths: the voxel target (``voxels_to_bev`` in the camera view, invalid
   voxels dropped: the inpainting network's target) and the synthetic world truth
   (``bev_truth/``). mIoU is over each map's own observed cells ("own") and over the cells
   observed by both the main stereo map and the lidar map ("common": the same cells for
   both); cells whose truth is unknown do not count. ``cells`` is the mean number of observed
   cells per frame.

With ``confidence`` (``perception.stereo.confidence``; the CLI's default), the SGBM and PSMNet
maps use only the reliable pixels (``confident_disparity``), and the disparity table gains the
masked rows ``sgbm_confident`` / ``psmnet_confident`` (denser errors removed, density lower).
With ``confidence.min_label_prob`` > 0 the segmenter maps also drop pixels whose label
probability is below it (the true-label maps do not: the probability is the segmenter's).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from perception.bev import BevConfig, voxels_to_bev
from perception.geometry import GeometryConfig
from perception.grid import DEFAULT_GRID, GridSpec
from perception.inpainting.metrics import confusion, mean_iou, obstacle_scores
from perception.io import Sequence as KittiSequence
from perception.io import read_disparity_png, read_image, read_voxel_bits
from perception.labels import NUM_TRAIN, raw_to_train
from perception.pipeline import (
    lidar_to_points,
    points_to_bev_map,
    stereo_disparity,
    stereo_to_points,
)
from perception.segmentation.evaluate import SegScores, read_semantic
from perception.segmentation.segmenter import SegmenterLike
from perception.stereo.confidence import (
    StereoConfidence,
    confident_disparity,
    segment_with_probability,
)
from perception.stereo.metrics import DisparityCounts, disparity_counts
from perception.stereo.psmnet import PSMNet
from perception.stereo.sgbm import SgbmConfig

__all__ = ["StereoFrame", "stereo_frames", "StereoEvaluation", "evaluate_stereo", "MAP_NAMES",
           "format_markdown"]

MAP_NAMES: dict[str, str] = {
    "stereo_sgbm_seg": "stereo: SGBM + segmenter",
    "stereo_psmnet_seg": "stereo: PSMNet + segmenter",
    "stereo_sgbm_truelabels": "stereo: SGBM + true pixel labels",
    "stereo_sgbm_seg_geometry": "stereo: SGBM + segmenter, geometry decides obstacles",
    "stereo_sgbm_truelabels_geometry": "stereo: SGBM + true labels, geometry decides obstacles",
    "stereo_truedisp_truelabels": "stereo: true disparity + true pixel labels",
    "lidar": "lidar: scan + true point labels",
}
_TRUTHS = ("voxel", "world")


@dataclass(frozen=True)
class StereoFrame:
    """Paths of one evaluable frame."""

    seq: str
    frame: int
    path: Path

    def file(self, folder: str, ext: str = "png") -> Path:
        return self.path / folder / f"{self.frame:06d}.{ext}"


def stereo_frames(root: str | Path, sequences: Sequence[str], max_frames: int | None = None
                  ) -> list[StereoFrame]:
    """Frames of ``sequences`` with image_2, image_3, disparity and semantic_2 PNGs, evenly
    thinned to ``max_frames`` per sequence. Raises ``ValueError`` if there is none."""
    out: list[StereoFrame] = []
    for s in sequences:
        seq = KittiSequence(root, s)
        ids = sorted(int(p.stem) for p in (seq.path / "image_2").glob("*.png") if p.stem.isdigit())
        frames = [StereoFrame(seq.name, i, seq.path) for i in ids]
        frames = [f for f in frames if all(f.file(d).is_file() for d in
                                           ("image_3", "disparity", "semantic_2"))]
        if max_frames is not None and len(frames) > max_frames:
            step = len(frames) / max_frames
            frames = [frames[int(k * step)] for k in range(max_frames)]
        out += frames
    if not out:
        raise ValueError(f"no frame with image_2, image_3, disparity and semantic_2 in "
                         f"sequences {', '.join(sequences)} of {root}")
    return out


@dataclass
class _MapAccumulator:
    conf: dict[str, np.ndarray] = field(default_factory=dict)  # "<region>/<truth>" -> (20, 20)
    cells: int = 0
    frames: int = 0

    def add(self, key: str, c: np.ndarray) -> None:
        self.conf[key] = self.conf.get(key, np.zeros((NUM_TRAIN, NUM_TRAIN), np.int64)) + c


@dataclass
class StereoEvaluation:
    """Accumulated scores; ``to_dict`` gives the results.json content."""

    frames: list[str] = field(default_factory=list)
    disparity: dict[str, DisparityCounts] = field(default_factory=dict)
    disparity_35m: dict[str, DisparityCounts] = field(default_factory=dict)
    seg_conf: np.ndarray = field(default_factory=lambda: np.zeros((NUM_TRAIN, NUM_TRAIN),
                                                                  np.int64))
    maps: dict[str, _MapAccumulator] = field(default_factory=dict)

    def segmentation(self) -> SegScores:
        return SegScores(self.seg_conf, len(self.frames))

    def to_dict(self) -> dict:
        maps = {}
        for name, acc in self.maps.items():
            entry: dict = {"label": MAP_NAMES.get(name, name),
                           "cells_per_frame": acc.cells / max(acc.frames, 1)}
            for key, c in acc.conf.items():
                entry[f"miou_{key.replace('/', '_')}"] = mean_iou(c)
                if key == "own/voxel":
                    entry["obstacle_accuracy_own_voxel"] = obstacle_scores(c)["accuracy"]
            maps[name] = entry
        return {
            "frames": self.frames,
            "n_frames": len(self.frames),
            "disparity": {k: v.to_dict() for k, v in self.disparity.items()},
            "disparity_within_35m": {k: v.to_dict() for k, v in self.disparity_35m.items()},
            "segmentation": self.segmentation().to_dict(),
            "bev": maps,
        }


def _nan_to_zero_disp(gt: np.ndarray) -> np.ndarray:
    d = gt.astype(np.float32).copy()
    d[~(d > 0)] = np.nan
    return d


def evaluate_stereo(
    root: str | Path,
    sequences: Sequence[str],
    segmenter: SegmenterLike,
    *,
    sgbm: SgbmConfig | None = None,
    psmnet: PSMNet | None = None,
    max_frames: int | None = None,
    grid: GridSpec = DEFAULT_GRID,
    config: BevConfig = BevConfig(),
    progress: bool = True,
    geometry: GeometryConfig | None = None,
    confidence: StereoConfidence | None = None,
) -> StereoEvaluation:
    """Score disparity, segmentation and BEV maps on the sequences' stereo frames (module
    docstring). With ``geometry``, the SGBM maps are also built with the ground model deciding
    obstacle / free (``perception.geometry``), as ``*_geometry`` maps; with ``confidence``, the
    estimated-disparity maps keep only reliable pixels."""
    frames = stereo_frames(root, sequences, max_frames)
    ev = StereoEvaluation()
    sgbm = sgbm or SgbmConfig()
    seqs = {s: KittiSequence(root, s) for s in {f.seq for f in frames}}
    for fr in tqdm(frames, desc="eval stereo", disable=not progress):
        seq = seqs[fr.seq]
        calib = seq.calib
        left, right = read_image(fr.file("image_2")), read_image(fr.file("image_3"))
        h, w = left.shape[:2]
        gt_disp = read_disparity_png(fr.file("disparity"))
        true_px = read_semantic(fr.file("semantic_2"))
        near = gt_disp >= calib.focal * calib.baseline / 35.0
        methods: dict[str, SgbmConfig | PSMNet] = {"sgbm": sgbm}
        if psmnet is not None:
            methods["psmnet"] = psmnet
        disps: dict[str, np.ndarray] = {}  # what the maps use
        scored: dict[str, np.ndarray] = {}  # the disparity table's rows
        for k, method in methods.items():
            if confidence is None:
                disps[k] = scored[k] = stereo_disparity(left, right, method)
            else:
                cd = confident_disparity(left, right, method, calib.focal * calib.baseline,
                                         replace(confidence, min_label_prob=0.0))
                scored[k], disps[k] = cd.raw, cd.disparity
                scored[f"{k}_confident"] = cd.disparity
        for k, d in scored.items():
            ev.disparity[k] = ev.disparity.get(k, DisparityCounts()) + disparity_counts(d, gt_disp)
            ev.disparity_35m[k] = ev.disparity_35m.get(k, DisparityCounts()) + disparity_counts(
                d, gt_disp, near)
        seg_disps = disps
        if confidence is not None and confidence.min_label_prob > 0:
            seg, prob = segment_with_probability(segmenter, left)
            unsure = prob < confidence.min_label_prob
            seg_disps = {k: np.where(unsure, np.float32(np.nan), d) for k, d in disps.items()}
        else:
            seg = np.asarray(segmenter(left), dtype=np.uint8)
        ev.seg_conf += confusion(seg, true_px)
        ev.frames.append(f"{fr.seq}/{fr.frame:06d}")

        # BEV maps: all built by the same pipeline functions.
        points = {
            "stereo_sgbm_seg": stereo_to_points(left, right, calib,
                                                disparity=seg_disps["sgbm"], labels=seg),
            "stereo_sgbm_truelabels": stereo_to_points(left, right, calib,
                                                       disparity=disps["sgbm"], labels=true_px),
            "stereo_truedisp_truelabels": stereo_to_points(
                left, right, calib, disparity=_nan_to_zero_disp(gt_disp), labels=true_px),
        }
        if psmnet is not None:
            points["stereo_psmnet_seg"] = stereo_to_points(
                left, right, calib, disparity=seg_disps["psmnet"], labels=seg)
        has_scan = seq.scan_path(fr.frame).is_file() and seq.label_path(fr.frame).is_file()
        if has_scan:
            points["lidar"] = lidar_to_points(seq.scan(fr.frame),
                                              raw_to_train(seq.labels(fr.frame)))
        bevs = {k: points_to_bev_map(p, calib, (w, h), grid, config).classes
                for k, p in points.items()}
        if geometry is not None:
            for k in ("stereo_sgbm_seg", "stereo_sgbm_truelabels"):
                bevs[f"{k}_geometry"] = points_to_bev_map(
                    points[k], calib, (w, h), grid, config, geometry).classes
        truths: dict[str, np.ndarray] = {}
        if seq.voxel_path(fr.frame, "label").is_file():
            inv_path = seq.voxel_path(fr.frame, "invalid")
            invalid = read_voxel_bits(inv_path) if inv_path.is_file() else None
            truths["voxel"] = voxels_to_bev(seq.voxel_labels(fr.frame), grid, calib, (w, h),
                                            invalid, config)
        world = fr.file("bev_truth", "npz")
        if world.is_file():
            with np.load(world, allow_pickle=False) as z:
                if z["classes"].shape == grid.shape:
                    truths["world"] = z["classes"].astype(np.uint8)
        common = bevs["stereo_sgbm_seg"] > 0
        if "lidar" in bevs:
            common &= bevs["lidar"] > 0
        for k, b in bevs.items():
            acc = ev.maps.setdefault(k, _MapAccumulator())
            acc.cells += int((b > 0).sum())
            acc.frames += 1
            for t, truth in truths.items():
                acc.add(f"own/{t}", confusion(b, truth, b > 0))
                acc.add(f"common/{t}", confusion(b, truth, common))
    return ev


def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def format_markdown(result: dict, command: str | None = None) -> str:
    """The results.json content as Markdown tables (disparity, segmentation, BEV)."""
    lines: list[str] = []
    if command:
        lines += [f"`{command}`", ""]
    lines += [f"{result['n_frames']} frames ({result['frames'][0]} .. {result['frames'][-1]}).",
              "", "| disparity | EPE px | D1-all % | density % | D1-all dense % | "
              "EPE px (d* ≤ 35 m) | D1-all % (≤ 35 m) |", "|---|---|---|---|---|---|---|"]
    for k, d in result["disparity"].items():
        n = result["disparity_within_35m"][k]
        lines.append(f"| {k} | {d['epe_px']:.2f} | {_pct(d['d1_all'])} | {_pct(d['density'])} "
                     f"| {_pct(d['d1_all_dense'])} | {n['epe_px']:.2f} | {_pct(n['d1_all'])} |")
    seg = result["segmentation"]
    lines += ["", f"Segmentation (default segmenter vs semantic_2): mIoU **{_pct(seg['miou'])}**,"
              f" pixel accuracy {_pct(seg['pixel_accuracy'])} %.", "",
              "| class | " + " | ".join(seg["class_iou"]) + " |",
              "|---|" + "---|" * len(seg["class_iou"]),
              "| IoU % | " + " | ".join(_pct(v) for v in seg["class_iou"].values()) + " |", "",
              "| BEV map | cells / frame | mIoU own cells vs voxel | vs world | "
              "mIoU common cells vs voxel | vs world | obstacle acc. own vs voxel |",
              "|---|---|---|---|---|---|---|"]
    for m in result["bev"].values():
        lines.append(
            f"| {m['label']} | {m['cells_per_frame']:.0f} | {_pct(m.get('miou_own_voxel'))} | "
            f"{_pct(m.get('miou_own_world'))} | {_pct(m.get('miou_common_voxel'))} | "
            f"{_pct(m.get('miou_common_world'))} | "
            f"{_pct(m.get('obstacle_accuracy_own_voxel'))} |")
    return "\n".join(lines) + "\n"
