"""Uploaded bytes -> validated arrays. Every failure is a ``ServiceError`` naming the field.

Status codes: 415 for a recognisable but unsupported format (a GIF where a PNG/JPEG belongs),
422 for content that is the right kind but broken (an undecodable PNG, a .bin whose size is not
a multiple of 16 bytes, NaN points, a label count that does not match the scan).
"""

from __future__ import annotations

import math
from enum import StrEnum

import cv2
import numpy as np

from perception.grid import GridSpec
from perception.io import Calib, parse_calib_text
from perception.labels import CITYSCAPES_RGB, cityscapes_to_train, raw_to_train, rgb_to_train
from perception.render import decode_bev
from service.errors import ServiceError

__all__ = [
    "LabelsFormat",
    "sniff_image",
    "decode_image",
    "decode_label_image",
    "decode_scan",
    "decode_point_labels",
    "decode_calib",
    "decode_bev_image",
    "parse_xy",
]

_SIGNATURES: tuple[tuple[bytes, str], ...] = (
    (b"\x89PNG\r\n\x1a\n", "png"),
    (b"\xff\xd8\xff", "jpeg"),
    (b"GIF87a", "gif"),
    (b"GIF89a", "gif"),
    (b"BM", "bmp"),
    (b"II*\x00", "tiff"),
    (b"MM\x00*", "tiff"),
    (b"%PDF", "pdf"),
)
_SUPPORTED_IMAGES = ("png", "jpeg")


class LabelsFormat(StrEnum):
    """What a per-pixel labels image holds."""

    KITTI_RAW = "kitti_raw"  # grey 8/16-bit PNG of SemanticKITTI raw ids
    CITYSCAPES_TRAIN = "cityscapes_train"  # grey 8-bit PNG of Cityscapes train ids (255 ignore)
    KITTI_RGB = "kitti_rgb"  # colour image in the SemanticKITTI palette
    CITYSCAPES_RGB = "cityscapes_rgb"  # colour image in the Cityscapes palette


def sniff_image(data: bytes) -> str | None:
    """The format a file's leading bytes announce ('png', 'jpeg', 'gif', ...), or None."""
    for sig, name in _SIGNATURES:
        if data.startswith(sig):
            return name
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    return None


MAX_IMAGE_PIXELS = 40_000_000
"""Images above this many pixels are refused before decoding (a small file can hold a huge
image; KITTI frames have 0.47 Mpx)."""

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_dimensions(data: bytes, kind: str) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's SOF header, without decoding; None if
    the header cannot be read (the decoder then reports the file as corrupt)."""
    if kind == "png":
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    i = 2
    while i + 9 < len(data):  # JPEG: walk the marker segments up to the frame header
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _JPEG_SOF:
            h = int.from_bytes(data[i + 5 : i + 7], "big")
            w = int.from_bytes(data[i + 7 : i + 9], "big")
            return w, h
        i += 2 + length
    return None


def _imdecode(data: bytes, field: str, flags: int) -> np.ndarray:
    kind = sniff_image(data)
    if kind is not None and kind not in _SUPPORTED_IMAGES:
        raise ServiceError(415, field, f"{kind.upper()} is not supported: send a PNG or JPEG")
    if kind is None:
        raise ServiceError(422, field, "not a PNG or JPEG image (unrecognised leading bytes)")
    dims = image_dimensions(data, kind)
    if dims is not None and dims[0] * dims[1] > MAX_IMAGE_PIXELS:
        raise ServiceError(
            422,
            field,
            f"image is {dims[0]}x{dims[1]} px, over the {MAX_IMAGE_PIXELS / 1e6:.0f} Mpx limit",
        )
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None or img.size == 0:
        raise ServiceError(422, field, f"could not decode the {kind.upper()} image (corrupt?)")
    return img


def decode_image(data: bytes, field: str) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB (grey is expanded to three channels)."""
    img = _imdecode(data, field, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[:, :, ::-1])


def _colour_lut_decode(rgb: np.ndarray, palette_to_ids) -> np.ndarray:
    # A labels image has few distinct colours: decode each once, then index back.
    packed = (
        (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
    )
    uniq, inverse = np.unique(packed.reshape(-1), return_inverse=True)
    colours = np.stack([(uniq >> 16) & 255, (uniq >> 8) & 255, uniq & 255], axis=1)
    ids = palette_to_ids(colours)
    return ids[inverse].reshape(rgb.shape[:2]).astype(np.uint8)


def _cityscapes_rgb_to_train(colours: np.ndarray, tolerance: float = 30.0) -> np.ndarray:
    palette = CITYSCAPES_RGB.astype(np.int64)
    d2 = ((colours[:, None, :].astype(np.int64) - palette[None]) ** 2).sum(-1)
    best = d2.argmin(1)
    cs = np.where(d2[np.arange(len(colours)), best] <= tolerance**2, best, 255)
    return cityscapes_to_train(cs)


def decode_label_image(data: bytes, field: str, fmt: LabelsFormat) -> np.ndarray:
    """A per-pixel labels image -> (H, W) uint8 SemanticKITTI train ids (0 = none)."""
    img = _imdecode(data, field, cv2.IMREAD_UNCHANGED)
    grey = img.ndim == 2 or (
        img.ndim == 3 and img.shape[2] >= 3 and bool(np.all(img[..., 0:1] == img[..., 1:3]))
    )
    if fmt in (LabelsFormat.KITTI_RAW, LabelsFormat.CITYSCAPES_TRAIN):
        if not grey:
            raise ServiceError(
                422,
                field,
                f"labels_format={fmt.value} needs a single-channel id image, got a colour image "
                "(use labels_format=kitti_rgb or cityscapes_rgb)",
            )
        ids = img if img.ndim == 2 else img[..., 0]
        if fmt is LabelsFormat.KITTI_RAW:
            return raw_to_train(ids.astype(np.uint32))
        return cityscapes_to_train(ids)
    if img.dtype != np.uint8:
        raise ServiceError(422, field, "a colour labels image must be 8-bit")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    rgb = np.ascontiguousarray(img[..., :3][..., ::-1])
    if fmt is LabelsFormat.KITTI_RGB:
        return _colour_lut_decode(rgb, rgb_to_train)
    return _colour_lut_decode(rgb, _cityscapes_rgb_to_train)


def decode_scan(data: bytes, field: str = "scan") -> np.ndarray:
    """KITTI .bin bytes (float32 x, y, z, remission) -> (N, 4) float32, checked finite."""
    if len(data) == 0:
        raise ServiceError(422, field, "empty scan (0 bytes)")
    if len(data) % 16:
        raise ServiceError(
            422, field, f"{len(data)} bytes is not a multiple of 16 (4 float32 per point)"
        )
    pts = np.frombuffer(data, dtype="<f4").reshape(-1, 4).astype(np.float32)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise ServiceError(
            422,
            field,
            f"{int(bad.sum())} of {len(pts)} points contain NaN or inf "
            f"(first at point {int(np.flatnonzero(bad)[0])})",
        )
    return pts


def decode_point_labels(data: bytes, n_points: int, field: str = "labels") -> np.ndarray:
    """SemanticKITTI .label bytes (uint32 per point) -> (N,) uint32; N must match the scan."""
    if len(data) % 4:
        raise ServiceError(422, field, f"{len(data)} bytes is not a multiple of 4 (uint32 labels)")
    labels = np.frombuffer(data, dtype="<u4").astype(np.uint32)
    if len(labels) != n_points:
        raise ServiceError(
            422, field, f"{len(labels)} labels for a scan of {n_points} points (must be equal)"
        )
    return labels


def decode_calib(data: bytes, field: str = "calib") -> Calib:
    """KITTI calib.txt bytes -> ``Calib``."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ServiceError(422, field, "not UTF-8 text (expected a KITTI calib.txt)") from None
    try:
        return parse_calib_text(text, source=field)
    except ValueError as exc:
        raise ServiceError(422, field, str(exc)) from None


def decode_bev_image(data: bytes, grid: GridSpec, field: str = "bev") -> tuple[np.ndarray, np.ndarray]:
    """A BEV colour PNG in the method's convention -> (train ids (H, W) uint8, mask (H, W) bool)."""
    img = _imdecode(data, field, cv2.IMREAD_COLOR)
    if img.shape[:2] != grid.shape:
        raise ServiceError(
            422,
            field,
            f"BEV image is {img.shape[1]}x{img.shape[0]} px, the grid is "
            f"{grid.cols}x{grid.rows} ({grid.resolution} m cells)",
        )
    return decode_bev(np.ascontiguousarray(img[:, :, ::-1]))


def parse_xy(text: str, field: str) -> tuple[float, float]:
    """'x,y' in metres -> (x, y) floats, both finite."""
    parts = text.replace(" ", "").split(",")
    if len(parts) != 2:
        raise ServiceError(422, field, f"expected 'x,y' in metres, got {text[:40]!r}")
    try:
        x, y = float(parts[0]), float(parts[1])
    except ValueError:
        raise ServiceError(422, field, f"expected two numbers 'x,y', got {text[:40]!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ServiceError(422, field, f"coordinates must be finite, got {text[:40]!r}")
    return x, y
