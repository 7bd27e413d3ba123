"""Stereo input for the study: the test frames' stereo pairs through the shared pipeline
(``perception.pipeline.stereo_to_bev``: SGBM disparity, per-pixel labels, the BEV rule) into
BEV pairs like the lidar ones.

Each stereo BEV is written as a pair file ``OUT/stereo_pairs/XX/NNNNNN.npz``: ``input`` and
``mask`` from stereo, ``target`` / ``target_world`` / ``meta`` copied from the lidar pair of the
same frame (same grid, same BEV rule), so the inpainting scores and the planning study run on
them unchanged. Labels come from the default segmenter (``weights/segmenter.pt`` or the file
given) or, with ``labels="oracle"``, from the data set's ``semantic_2`` ground truth (an upper
bound on what segmentation can give). A file is rebuilt when its source key (label source and
segmenter version) changes.

The frames are built in shards of one sequence each (``perception.parallel``: serial, a
process pool or Ray tasks, ``backend``); a shard skips the files already built from the same
source and loads the segmenter only when it has something to build. The files do not depend
on the backend (each is a function of its frame and the source).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from tqdm import tqdm

from perception.atomic import atomic_save_npz
from perception.bev import BevConfig
from perception.grid import DEFAULT_GRID, GridSpec
from perception.inpainting.data import pair_meta
from perception.parallel import Backend, Shard, run_shards
from planning.results.scenes import Frame, difficulty

if TYPE_CHECKING:
    from perception.stereo.confidence import StereoConfidence

__all__ = ["StereoSource", "stereo_unavailable", "build_stereo_pairs"]

LabelMode = Literal["segmenter", "oracle"]
ConfidenceMode = Literal["on", "off", "strict"]
MaskMode = Literal["view", "hull"]


@dataclass(frozen=True)
class StereoSource:
    """Where the stereo study's images and labels come from."""

    sk_root: Path  # SemanticKITTI root: sequences/XX/{image_2,image_3,calib.txt[,semantic_2]}
    labels: LabelMode = "segmenter"
    seg_weights: Path | None = None  # None: the shipped default segmenter
    geometry: bool = False  # the open3d ground model decides obstacle / free (perception.geometry)
    confidence: ConfidenceMode = "strict"  # which disparity pixels become points, as in the service
    mask: MaskMode = "view"  # the cells to imagine: the camera's view (the service's) or the hull


def _seg_path(src: StereoSource) -> Path:
    if src.seg_weights is not None:
        return Path(src.seg_weights)
    from perception.segmentation.segmenter import DEFAULT_SEGMENTER_WEIGHTS

    return DEFAULT_SEGMENTER_WEIGHTS


def stereo_unavailable(src: StereoSource | None) -> str | None:
    """Why the stereo study cannot run (one line), or None when it can."""
    if src is None:
        return "not run: no --sk-root given (the SemanticKITTI root with image_2/image_3)"
    try:
        import perception.pipeline  # noqa: F401
    except ImportError as exc:
        return f"not available: the stereo pipeline does not import ({exc})"
    if not (Path(src.sk_root) / "sequences").is_dir():
        return f"not available: {src.sk_root}/sequences not found"
    if src.labels == "segmenter" and not _seg_path(src).is_file():
        return (f"not available: segmenter weights {_seg_path(src)} not found (train with "
                "'imagine train-seg', or pass --seg-weights or --stereo-labels oracle)")
    return None


def _confidence(src: StereoSource) -> StereoConfidence | None:
    """The ``StereoConfidence`` of a mode, as ``imagine serve --stereo-confidence`` builds it."""
    from perception.stereo.confidence import confidence_mode

    return confidence_mode(src.confidence)


def _file_version(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def build_stereo_pairs(
    src: StereoSource, frames: list[Frame], out_dir: Path, progress: bool = True,
    backend: Backend | None = None,
) -> tuple[list[Frame], list[str]]:
    """Stereo pair files for ``frames`` (lidar pairs) under ``out_dir`` -> (stereo frames, with
    their own difficulty, in the order given; frames skipped for want of images, as lines).
    ``backend`` (default serial) runs one shard per sequence."""
    by_seq: dict[str, list[int]] = {}
    for i, f in enumerate(frames):
        by_seq.setdefault(f.sequence, []).append(i)
    shards = [Shard(_stereo_shard, (src, tuple(frames[i] for i in idx), Path(out_dir)))
              for idx in by_seq.values()]  # fmt: skip
    with tqdm(total=len(frames), desc="stereo BEV", unit="frame", disable=not progress) as bar:
        parts = run_shards(shards, backend or Backend(), progress=bar.update)
    results: list[tuple[Frame | None, str | None]] = [(None, None)] * len(frames)
    for idx, part in zip(by_seq.values(), parts, strict=True):
        for i, r in zip(idx, part, strict=True):
            results[i] = r
    out = [f for f, _ in results if f is not None]
    skipped = [line for _, line in results if line is not None]
    return out, skipped


def _stereo_shard(
    src: StereoSource, frames: tuple[Frame, ...], out_dir: Path, progress: Callable[[int], None]
) -> list[tuple[Frame | None, str | None]]:
    """One shard of ``build_stereo_pairs``: per frame (its stereo frame, None) or (None, why
    it was skipped), ``progress(1)`` after each."""
    from perception.geometry import STEREO_DEFAULT_GEOMETRY
    from perception.io import Sequence, read_image
    from perception.pipeline import DisparitySource, LabelSource, stereo_to_bev
    from perception.stereo.confidence import confident_disparity, segment_with_probability

    labeller = None
    if src.labels == "segmenter":
        from perception.segmentation.segmenter import Segmenter

        seg_file = _seg_path(src)
        source_key = f"segmenter:{_file_version(seg_file)}"
    elif src.labels == "oracle":
        from perception.segmentation.evaluate import read_semantic

        source_key = "oracle:semantic_2"
    else:
        raise ValueError(f"stereo labels must be 'segmenter' or 'oracle', got {src.labels!r}")
    if src.geometry:
        # Since session 9 a ground-only obstacle cell stays unknown (STEREO_DEFAULT_GEOMETRY):
        # pairs built by the earlier rule ("+geometry") are rebuilt.
        source_key += "+geometry:ground-unknown"
    if src.confidence not in ("on", "off", "strict"):
        raise ValueError(f"stereo confidence must be on, off or strict, got {src.confidence!r}")
    conf = _confidence(src)
    if conf is not None:
        # Files written before the study had confidence carry no suffix: they are "off".
        source_key += f"+confidence:{src.confidence}"
    if src.mask not in ("view", "hull"):
        raise ValueError(f"stereo mask must be view or hull, got {src.mask!r}")
    if src.mask == "view":
        # Files written before the view mask carry no suffix: their mask is the hull.
        source_key += "+mask:view"
    sequences: dict[str, Sequence] = {}

    def one(f: Frame) -> tuple[Frame | None, str | None]:
        nonlocal labeller
        dest = Path(out_dir) / f.sequence / f"{f.frame}.npz"
        if dest.is_file():
            try:
                with np.load(dest, allow_pickle=False) as z:
                    if str(z["source_key"]) == source_key:
                        return Frame(dest, f.sequence, f.frame,
                                     difficulty(z["input"], z["mask"])), None
            except (KeyError, ValueError, OSError):
                pass  # rebuild below
        if f.sequence not in sequences:
            try:
                sequences[f.sequence] = Sequence(src.sk_root, f.sequence)
            except (FileNotFoundError, ValueError) as exc:
                return None, f"{f.key}: {exc}"
        seq = sequences[f.sequence]
        i = int(f.frame)
        left_p, right_p = seq.image_path(i, 2), seq.image_path(i, 3)
        sem_p = seq.path / "semantic_2" / f"{f.frame}.png"
        need = [left_p, right_p] + ([sem_p] if src.labels == "oracle" else [])
        missing = [p for p in need if not p.is_file()]
        if missing:
            return None, f"{f.key}: {missing[0]} missing"
        left, right = read_image(left_p), read_image(right_p)
        labels: LabelSource
        if src.labels == "oracle":
            labels = read_semantic(sem_p)
        else:
            if labeller is None:
                labeller = Segmenter.load(seg_file)
            labels = labeller
        meta = pair_meta(f.path)
        grid = GridSpec.from_dict(meta["grid"]) if "grid" in meta else DEFAULT_GRID
        bev_cfg = BevConfig(**meta["bev_config"]) if "bev_config" in meta else BevConfig()
        disparity: DisparitySource = "sgbm"
        if conf is not None:
            # The service's rule (planning.pipeline): unreliable pixels give no point; the
            # strict label rule needs the segmenter's probability, oracle labels have none.
            prob = None
            if conf.min_label_prob > 0 and labeller is not None:
                labels, prob = segment_with_probability(labeller, left)
            c = conf if prob is not None else replace(conf, min_label_prob=0.0)
            disparity = confident_disparity(left, right, "sgbm", seq.calib.focal
                                            * seq.calib.baseline, c, label_prob=prob).disparity
        bev = stereo_to_bev(left, right, seq.calib, disparity=disparity, labels=labels,
                            grid=grid, config=bev_cfg,
                            geometry=STEREO_DEFAULT_GEOMETRY if src.geometry else None,
                            mask=src.mask)
        with np.load(f.path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k in ("target", "target_world")}
        if bev.classes.shape != arrays["target"].shape:
            raise ValueError(f"{f.path}: stereo BEV {bev.classes.shape} and pair "
                             f"{arrays['target'].shape} differ in shape")
        meta = {**meta, "source": f"stereo ({src.labels})"}
        atomic_save_npz(dest, input=bev.classes.astype(np.uint8), mask=bev.mask.astype(bool),
                        meta=np.array(json.dumps(meta, sort_keys=True)),
                        source_key=np.array(source_key), **arrays)
        return Frame(dest, f.sequence, f.frame, difficulty(bev.classes, bev.mask)), None

    out: list[tuple[Frame | None, str | None]] = []
    for f in frames:
        out.append(one(f))
        progress(1)
    return out
