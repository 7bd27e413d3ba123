"""File bytes (as uploaded, read from disk or taken from a message) -> validated arrays.

Every failure is a ``perception.errors.InputError`` naming the input (``field``):
``UnsupportedInput`` for a recognisable but unsupported format (a GIF where a PNG/JPEG
belongs; the service answers 415), a plain ``InputError`` for content that is the right kind
but broken (an undecodable PNG, a .bin whose size is not a multiple of 16 bytes, NaN points, a
label count that does not match the scan; 422).
"""

from __future__ import annotations

import functools
import io
import math
import warnings
from enum import StrEnum

import cv2
import numpy as np
from PIL import Image

from perception.errors import InputError, UnsupportedInput
from perception.grid import GridSpec
from perception.io import Calib, calib_from_fields, parse_calib_fields, validate_calib
from perception.labels import (
    CITYSCAPES_RGB,
    DECODE_RGB,
    DECODE_TRAIN,
    cityscapes_to_train,
    looks_like_train_ids,
    raw_to_train,
)
from perception.render import decode_bev

__all__ = [
    "LabelsFormat",
    "sniff_image",
    "check_image_header",
    "image_dimensions",
    "MIN_IMAGE_SIDE",
    "decode_image",
    "decode_label_image",
    "decode_scan",
    "decode_point_labels",
    "decode_calib",
    "decode_calib_fields",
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

MIN_IMAGE_SIDE = 16
"""Images need at least this many pixels on each side: the segmentation network's kernels and
the stereo matcher's windows need room (smaller inputs crashed the segmenter)."""


def image_dimensions(data: bytes, kind: str) -> tuple[int, int] | None:
    """(width, height) from the image header, without decoding the pixels (Pillow reads the
    header lazily and walks JPEG markers as the standard allows, fill bytes included); None if
    no header can be read."""
    del kind  # Pillow identifies the format itself
    try:
        with warnings.catch_warnings():
            # Our own pixel limit is the check; Pillow's bomb warning says nothing new.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:
                w, h = im.size
    except Image.DecompressionBombError:
        return (1 << 20, 1 << 20)  # far over any limit: reported as too large
    except (OSError, ValueError, SyntaxError):
        return None
    return int(w), int(h)


def check_image_header(
    data: bytes, field: str, max_pixels: int = MAX_IMAGE_PIXELS
) -> tuple[int, int]:
    """(width, height) of a PNG/JPEG upload from its header, or an InputError naming
    ``field``: 415 for another format, 422 for no readable header, a side under
    ``MIN_IMAGE_SIDE`` or more than ``max_pixels`` pixels. Nothing is decoded."""
    kind = sniff_image(data)
    if kind is not None and kind not in _SUPPORTED_IMAGES:
        raise UnsupportedInput(field, f"{kind.upper()} is not supported: send a PNG or JPEG")
    if kind is None:
        raise InputError(field, "not a PNG or JPEG image (unrecognised leading bytes)")
    dims = image_dimensions(data, kind)
    if dims is None:
        raise InputError(field, f"the {kind.upper()} header cannot be read (corrupt?)")
    w, h = dims
    if min(w, h) < MIN_IMAGE_SIDE:
        raise InputError(
            field, f"image is {w}x{h} px; images need at least {MIN_IMAGE_SIDE} px a side"
        )
    if w * h > max_pixels:
        raise InputError(
            field, f"image is {w}x{h} px, over the {max_pixels / 1e6:g} Mpx limit"
        )
    return w, h


def _imdecode(data: bytes, field: str, flags: int) -> np.ndarray:
    check_image_header(data, field)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None or img.size == 0:
        kind = sniff_image(data) or "image"
        raise InputError(field, f"could not decode the {kind.upper()} image (corrupt?)")
    return img


def decode_image(data: bytes, field: str) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB (grey is expanded to three channels)."""
    img = _imdecode(data, field, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[:, :, ::-1])


@functools.cache
def _colour_lut(palette: str) -> np.ndarray:
    """(2**24,) uint8: packed 0xRRGGBB -> SemanticKITTI train id, by nearest palette colour
    within 30 (Euclidean RGB), 0 beyond; built once per palette, 16 MB. Only the cube around
    each palette colour can be within the tolerance, so only those cubes are computed."""
    if palette == "kitti":
        colours, ids = DECODE_RGB.astype(np.int64), DECODE_TRAIN.astype(np.uint8)
    else:
        colours = CITYSCAPES_RGB.astype(np.int64)
        ids = cityscapes_to_train(np.arange(len(colours)))
    tol = 30
    lut = np.zeros(1 << 24, np.uint8)
    best = np.full(1 << 24, np.iinfo(np.uint16).max, np.uint16)
    off = np.arange(-tol, tol + 1)
    dr, dg, db = np.meshgrid(off, off, off, indexing="ij")
    d2 = (dr**2 + dg**2 + db**2).ravel()
    inside = d2 <= tol * tol
    dr, dg, db, d2 = dr.ravel()[inside], dg.ravel()[inside], db.ravel()[inside], d2[inside]
    for (r, g, b), k in zip(colours, ids, strict=True):
        rr, gg, bb = r + dr, g + dg, b + db
        ok = (rr >= 0) & (rr < 256) & (gg >= 0) & (gg < 256) & (bb >= 0) & (bb < 256)
        key = (rr[ok] << 16) | (gg[ok] << 8) | bb[ok]
        closer = d2[ok] < best[key]  # strict: ties keep the earlier palette entry
        best[key[closer]] = d2[ok][closer]
        lut[key[closer]] = k
    lut.setflags(write=False)
    return lut


def _colour_lut_decode(rgb: np.ndarray, palette: str) -> np.ndarray:
    # One lookup per pixel on the packed colour: memory is O(pixels), whatever the colours.
    packed = (
        (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
    )
    return _colour_lut(palette)[packed]


def decode_label_image(
    data: bytes, field: str, fmt: LabelsFormat, notes: list[str] | None = None
) -> np.ndarray:
    """A per-pixel labels image -> (H, W) uint8 SemanticKITTI train ids (0 = none). A
    ``kitti_raw`` image that holds learning ids 0..19 instead is read as such, with a note."""
    img = _imdecode(data, field, cv2.IMREAD_UNCHANGED)
    grey = img.ndim == 2 or (
        img.ndim == 3 and img.shape[2] >= 3 and bool(np.all(img[..., 0:1] == img[..., 1:3]))
    )
    if fmt in (LabelsFormat.KITTI_RAW, LabelsFormat.CITYSCAPES_TRAIN):
        if not grey:
            raise InputError(
                field,
                f"labels_format={fmt.value} needs a single-channel id image, got a colour image "
                "(use labels_format=kitti_rgb or cityscapes_rgb)",
            )
        ids = img if img.ndim == 2 else img[..., 0]
        if fmt is LabelsFormat.KITTI_RAW:
            if looks_like_train_ids(ids):
                if notes is not None:
                    notes.append(
                        f"{field} holds learning ids 0..19, not raw SemanticKITTI ids: read "
                        "them as learning (train) ids"
                    )
                return ids.astype(np.uint8)
            return raw_to_train(ids.astype(np.uint32))
        return cityscapes_to_train(ids)
    if img.dtype != np.uint8:
        raise InputError(field, "a colour labels image must be 8-bit")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    rgb = np.ascontiguousarray(img[..., :3][..., ::-1])
    if fmt is LabelsFormat.KITTI_RGB:
        return _colour_lut_decode(rgb, "kitti")
    return _colour_lut_decode(rgb, "cityscapes")


def decode_scan(data: bytes, field: str = "scan") -> np.ndarray:
    """KITTI .bin bytes (float32 x, y, z, remission) -> (N, 4) float32, checked finite."""
    if len(data) == 0:
        raise InputError(field, "empty scan (0 bytes)")
    if len(data) % 16:
        raise InputError(
            field, f"{len(data)} bytes is not a multiple of 16 (4 float32 per point)"
        )
    pts = np.frombuffer(data, dtype="<f4").reshape(-1, 4).astype(np.float32)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise InputError(
            field,
            f"{int(bad.sum())} of {len(pts)} points contain NaN or inf "
            f"(first at point {int(np.flatnonzero(bad)[0])})",
        )
    return pts


def decode_point_labels(data: bytes, n_points: int, field: str = "labels") -> np.ndarray:
    """SemanticKITTI .label bytes (uint32 per point) -> (N,) uint32; N must match the scan."""
    if len(data) % 4:
        raise InputError(field, f"{len(data)} bytes is not a multiple of 4 (uint32 labels)")
    labels = np.frombuffer(data, dtype="<u4").astype(np.uint32)
    if len(labels) != n_points:
        raise InputError(
            field, f"{len(labels)} labels for a scan of {n_points} points (must be equal)"
        )
    return labels


def decode_calib_fields(data: bytes, field: str = "calib") -> dict[str, np.ndarray]:
    """KITTI calibration bytes (odometry, object or raw layout) -> its matrices
    (``perception.io.parse_calib_fields``); Tr may be absent."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(field, "not UTF-8 text (expected a KITTI calib.txt)") from None
    try:
        return parse_calib_fields(text, source=field)
    except ValueError as exc:
        raise InputError(field, str(exc)) from None


def decode_calib(data: bytes, field: str = "calib") -> Calib:
    """KITTI calibration bytes -> a validated ``Calib`` (Tr required)."""
    fields = decode_calib_fields(data, field)
    try:
        calib = calib_from_fields(fields, field)
        validate_calib(calib, field)
    except ValueError as exc:
        raise InputError(field, str(exc)) from None
    return calib


def decode_bev_image(
    data: bytes, grid: GridSpec, field: str = "bev"
) -> tuple[np.ndarray, np.ndarray]:
    """A BEV colour PNG in the method's convention -> (train ids (H, W) uint8, mask (H, W) bool)."""
    img = _imdecode(data, field, cv2.IMREAD_COLOR)
    if img.shape[:2] != grid.shape:
        raise InputError(
            field,
            f"BEV image is {img.shape[1]}x{img.shape[0]} px, the grid is "
            f"{grid.cols}x{grid.rows} ({grid.resolution} m cells)",
        )
    return decode_bev(np.ascontiguousarray(img[:, :, ::-1]))


def parse_xy(text: str, field: str) -> tuple[float, float]:
    """'x,y' in metres -> (x, y) floats, both finite."""
    parts = text.replace(" ", "").split(",")
    if len(parts) != 2:
        raise InputError(field, f"expected 'x,y' in metres, got {text[:40]!r}")
    try:
        x, y = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(field, f"expected two numbers 'x,y', got {text[:40]!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise InputError(field, f"coordinates must be finite, got {text[:40]!r}")
    return x, y
