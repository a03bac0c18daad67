"""Image files without surprises: the stored pixel size from the header, and a decode that never raises.

Why a module of its own: the data set readers (:mod:`shared.data.datasets`) need the size of
hundreds of images up front and read only their headers; the replay (:mod:`shared.data.replay`)
decodes the same files later, with the same flags, so sizes and pixels always agree.
"""
from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

__all__ = ["image_size", "read_image"]

#: Stored pixels: YOLO/COCO labels refer to them, so EXIF orientation is ignored.
_DECODE_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image from its header (JPEG/PNG/BMP; others are decoded).

    Why: the replay plan needs pixel sizes for hundreds of images up front; reading a few header
    bytes is ~100x cheaper than decoding.  The size is the *stored* size (EXIF orientation is
    ignored, as YOLO/COCO labels refer to stored pixels and frames decode with
    ``IMREAD_IGNORE_ORIENTATION``).  Raises ``ValueError`` naming the path if unreadable.
    """
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(26)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
            w, h = struct.unpack(">II", head[16:24])
            return _checked_size(path, w, h)
        if head[:2] == b"BM" and len(head) >= 26:
            w, h = struct.unpack("<ii", head[18:26])
            return _checked_size(path, w, abs(h))
        if head[:2] == b"\xff\xd8":
            f.seek(2)
            size = _jpeg_sof_size(f)
            if size is not None:
                return _checked_size(path, *size)
            raise ValueError(f"{path}: JPEG without a frame header (corrupt?)")
    img = read_image(path)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return img.shape[1], img.shape[0]


def _checked_size(path: Path, w: int, h: int) -> tuple[int, int]:
    if w <= 0 or h <= 0 or w > 100_000 or h > 100_000:
        raise ValueError(f"{path}: implausible image size {w}x{h}")
    return int(w), int(h)


def _jpeg_sof_size(f) -> tuple[int, int] | None:
    while True:
        b = f.read(1)
        if not b:
            return None
        if b != b"\xff":
            continue
        marker = f.read(1)
        while marker == b"\xff":
            marker = f.read(1)
        if not marker:
            return None
        m = marker[0]
        if m == 0x00 or m == 0x01 or 0xD0 <= m <= 0xD8:
            continue  # stuffed byte / markers without a length
        if m in (0xD9, 0xDA):
            return None  # end of image / start of scan before any frame header
        raw = f.read(2)
        if len(raw) < 2:
            return None
        (length,) = struct.unpack(">H", raw)
        if 0xC0 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):
            data = f.read(5)
            if len(data) < 5:
                return None
            h, w = struct.unpack(">HH", data[1:5])
            return w, h
        f.seek(length - 2, 1)


def read_image(path: str | Path) -> np.ndarray | None:
    """BGR uint8 decode of the stored pixels that tolerates non-ASCII paths and never raises (None)."""
    try:
        buf = np.fromfile(str(path), dtype=np.uint8)
    except OSError:
        return None
    if buf.size == 0:
        return None
    try:
        return cv2.imdecode(buf, _DECODE_FLAGS)
    except cv2.error:
        return None
