"""One rule for "the detector found the object": a box on an instance of its class.

A box of class ``c`` counts as a detection of an object only if it overlaps a ground-truth box of
``c`` at IoU >= :data:`ON_INSTANCE_IOU` (COCO's AP50 match). The benchmark, ``eval fsod``'s
operating point, the mission report's delay table and the live Zenoh test all use this, so a box
anywhere else in the frame (a false positive with the right label) never passes as a detection.

Pure Python (no torch): the mission report reads recorded JSON with it.
"""
from __future__ import annotations

from typing import Iterable, Sequence

ON_INSTANCE_IOU = 0.5


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two ``[x1, y1, x2, y2]`` boxes (0 for empty ones)."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def on_instance(box: Sequence[float], truth: Iterable[Sequence[float]], thresh: float = ON_INSTANCE_IOU) -> bool:
    """True if ``box`` overlaps one of the ground-truth boxes ``truth`` (of its class) at IoU >= ``thresh``."""
    return any(iou(box, g) >= thresh for g in truth)


def truth_of(boxes: Iterable[Sequence[float]], labels: Iterable[str], label: str) -> list[list[float]]:
    """The ground-truth boxes of class ``label`` (``boxes`` and ``labels`` side by side)."""
    return [[float(c) for c in b[:4]] for b, l in zip(boxes, labels) if l == label]
