"""Camera sources: a mission replay, a video file, an image folder, a device index or a stream URL.

Each yields BGR uint8 frames; ``open_source`` picks the kind from the spec string.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

log = logging.getLogger(__name__)
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


class SourceError(RuntimeError):
    pass


def image_folder(path: Path) -> Iterator[np.ndarray]:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise SourceError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in {path}")
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            log.warning("skipping unreadable image %s", f)
            continue
        yield img


def capture(spec: str | int) -> Iterator[np.ndarray]:
    cap = cv2.VideoCapture(spec)
    if not cap.isOpened():
        raise SourceError(f"OpenCV cannot open {spec!r}")
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                return
            yield img
    finally:
        cap.release()


def open_source(spec: str, replay_factory=None) -> Iterator[np.ndarray]:
    """Frames from ``spec``: ``replay``, a camera index (``0``), a folder, a video file or a URL.

    ``replay_factory`` builds the mission replay (so its flags come from the caller's config).
    """
    if spec == "replay":
        if replay_factory is None:
            raise SourceError("source 'replay' needs a replay configuration")
        return (fr.image for fr in replay_factory())
    if spec.isdigit():
        return capture(int(spec))
    if "://" in spec:
        return capture(spec)
    path = Path(spec)
    if not path.exists():
        raise SourceError(f"source not found: {spec} (expected replay, a camera index, a folder, a video or a URL)")
    if path.is_dir():
        return image_folder(path)
    return capture(str(path))


def frames(spec: str, loop: bool, replay_factory=None) -> Iterator[np.ndarray]:
    """``open_source`` repeated forever when ``loop`` (a live camera simply never ends)."""
    while True:
        n = 0
        for img in open_source(spec, replay_factory):
            n += 1
            yield img
        if not loop or n == 0:
            return
