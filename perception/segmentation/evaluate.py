"""Segmentation scores: per-pixel confusion of a segmenter against SemanticKITTI label images.

mIoU is over train ids 1..19 present in the ground truth (``perception.inpainting.metrics``,
the same definition as the BEV scores); pixels whose true train id is 0 (sky, unlabelled) do
not count, and a labelled pixel predicted 0 counts as a miss of its class.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from perception.inpainting.metrics import class_iou, confusion, mean_iou
from perception.io.image import read_image
from perception.io.sequence import find_sequence_dir, normalise_seq
from perception.labels import NUM_TRAIN, TRAIN_NAMES, raw_to_train
from perception.segmentation.segmenter import SegmenterLike
from perception.segmentation.train import find_pairs

__all__ = ["SegScores", "seg_scores", "evaluate_segmenter", "sequence_pairs", "read_semantic"]


@dataclass(frozen=True)
class SegScores:
    """Scores from a (20, 20) confusion (rows truth, columns prediction)."""

    conf: np.ndarray
    n_images: int

    @property
    def miou(self) -> float:
        return mean_iou(self.conf)

    @property
    def class_iou(self) -> dict[str, float]:
        """IoU per class name for the classes present in the ground truth."""
        iou = class_iou(self.conf)
        return {TRAIN_NAMES[i + 1]: float(v) for i, v in enumerate(iou) if np.isfinite(v)}

    @property
    def pixel_accuracy(self) -> float:
        total = self.conf[1:].sum()
        return float(np.trace(self.conf[1:, 1:]) / total) if total else float("nan")

    def to_dict(self) -> dict:
        return {"miou": self.miou, "pixel_accuracy": self.pixel_accuracy,
                "class_iou": self.class_iou, "n_images": self.n_images}


def seg_scores(preds: Sequence[np.ndarray], truths: Sequence[np.ndarray]) -> SegScores:
    """Scores of predicted train-id images against true train-id images (same shapes)."""
    conf = np.zeros((NUM_TRAIN, NUM_TRAIN), np.int64)
    for p, t in zip(preds, truths, strict=True):
        if p.shape != t.shape:
            raise ValueError(f"prediction {p.shape} and ground truth {t.shape} differ in shape")
        conf += confusion(p, t)
    return SegScores(conf, len(truths))


def read_semantic(path: str | Path) -> np.ndarray:
    """A ``semantic_2`` PNG (uint16 raw ids) -> (H, W) uint8 train ids."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel label PNG")
    return raw_to_train(raw)


def sequence_pairs(root: str | Path, sequences: Sequence[str]) -> list[tuple[Path, Path]]:
    """(image_2, semantic_2) PNG pairs of the given sequences of a data set root, by frame.

    Raises ``ValueError`` naming a sequence with no pair (missing or not yet generated)."""
    out: list[tuple[Path, Path]] = []
    for s in sequences:
        try:
            d = find_sequence_dir(root, s)
        except FileNotFoundError as exc:
            raise ValueError(str(exc)) from None
        try:
            out += find_pairs(d / "image_2", d / "semantic_2")
        except ValueError as exc:
            raise ValueError(f"sequence {normalise_seq(s)}: {exc}") from None
    return out


def evaluate_segmenter(segmenter: SegmenterLike, pairs: Sequence[tuple[Path, Path]],
                       progress: bool = True) -> SegScores:
    """Run ``segmenter`` on every image of ``pairs`` and score it against the label PNGs."""
    conf = np.zeros((NUM_TRAIN, NUM_TRAIN), np.int64)
    for img, lbl in tqdm(pairs, desc="eval seg", disable=not progress, leave=False):
        conf += confusion(segmenter(read_image(img)), read_semantic(lbl))
    return SegScores(conf, len(pairs))
