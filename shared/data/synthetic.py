"""The synthetic stream's data set: procedural scenes with exact boxes, for machines without photos.

Why: without a data set the demo, the tests and the benchmarks still need a camera stream whose
ground truth is known.  :func:`synthetic_dataset` describes scenes (geometry and a seed, no
pixels) as a :class:`~shared.data.datasets.Dataset` of format ``"synthetic"``;
:func:`render_scene` draws one on demand, which :class:`shared.data.replay.MissionReplay` does
where it would decode a photo.  Frames of it carry :data:`SYNTHETIC_OVERLAY` so nobody mistakes
them for real data.  Deterministic by seed.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from shared.data.datasets import Box, Dataset, DatasetImage

__all__ = ["SYNTHETIC_LABEL", "SYNTHETIC_OVERLAY", "render_scene", "seed_word", "synthetic_dataset"]

SYNTHETIC_LABEL = "SYNTHETIC STREAM \u2014 no data set found"
#: Hershey fonts are ASCII only, so the text drawn on frames uses a plain hyphen.
SYNTHETIC_OVERLAY = "SYNTHETIC STREAM - no data set found"


def seed_word(seed: int) -> int:
    """A seed as the non-negative 63-bit word the replay's and the scenes' generators are seeded with."""
    return int(seed) % (2**63)


_SYNTH_CLASSES = ["fish", "circle", "square", "triangle"]


def synthetic_dataset(seed: int = 0, n_boring: int = 72, n_interesting: int = 12,
                      scene_size: tuple[int, int] = (480, 360)) -> Dataset:
    """Procedural stand-in for a data set: water-like textured scenes with dull "fish" ellipses,
    some with one or two bright shapes (circle/square/triangle) as the interesting objects.

    Scenes are only *described* here (geometry + a seed); pixels are rendered on demand by the
    replay, exactly like decoding a photo.  Boxes are exact pixel bounds of the drawn shapes.
    """
    rng = np.random.default_rng([seed_word(seed), 0x53594E])
    W, H = scene_size
    images, scenes = [], []
    kinds = ["boring"] * n_boring + ["interesting"] * n_interesting
    for k, kind in enumerate(kinds):
        spec = {"seed": int(rng.integers(2**31)), "size": (W, H), "fish": [], "shapes": []}
        boxes: list[Box] = []
        for _ in range(int(rng.integers(2, 7))):
            a = int(rng.integers(14, 30))
            b = max(5, int(a * rng.uniform(0.35, 0.5)))
            reach = int(a * 1.6) + 2  # body half-length + tail
            cx, cy = int(rng.integers(reach, W - reach)), int(rng.integers(b + 8, H - b - 8))
            d = 1 if rng.random() < 0.5 else -1
            col = tuple(int(v) for v in rng.integers(60, 140, 3))
            spec["fish"].append((cx, cy, a, b, d, col))
            tx, bb = cx - d * (a + int(a * 0.6)), int(b * 1.2)  # tail tip x, tail half-height
            # drawn pixels span [min, max] inclusive -> continuous box [min, max + 1)
            boxes.append((0, float(min(cx - a, tx)), float(cy - bb), float(max(cx + a, tx) + 1), float(cy + bb + 1)))
        if kind == "interesting":
            for _ in range(int(rng.integers(1, 3))):
                cls = int(rng.integers(1, 4))
                r = int(rng.integers(18, 40))
                cx, cy = int(rng.integers(int(0.3 * W), int(0.7 * W))), int(rng.integers(int(0.3 * H), int(0.7 * H)))
                hue = [(40, 40, 235), (40, 220, 240), (230, 60, 230), (60, 230, 60)][int(rng.integers(4))]
                spec["shapes"].append((cls, cx, cy, r, hue))
                boxes.append((cls, float(cx - r), float(cy - r), float(cx + r + 1), float(cy + r + 1)))
        images.append(DatasetImage(Path("synthetic") / f"scene_{k:04d}", W, H, boxes, "synthetic"))
        scenes.append(spec)
    return Dataset(list(_SYNTH_CLASSES), images, Path("synthetic"), "synthetic", [], 0, 0, scenes)


def render_scene(spec: dict) -> np.ndarray:
    W, H = spec["size"]
    rng = np.random.default_rng(spec["seed"])
    base = np.empty((5, 7, 3), np.float32)
    base[..., 0] = rng.uniform(110, 190, (5, 7))  # B
    base[..., 1] = rng.uniform(70, 150, (5, 7))   # G
    base[..., 2] = rng.uniform(15, 60, (5, 7))    # R
    img = cv2.resize(base, (W, H), interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.uniform(-1, 1, (H // 6 + 1, W // 6 + 1)).astype(np.float32), (W, H),
                      interpolation=cv2.INTER_LINEAR)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    ph = rng.uniform(0, 6.283, 2)
    caustic = np.sin(xx / 13.0 + ph[0] + 2 * np.sin(yy / 29.0)) * np.sin(yy / 17.0 + ph[1])
    tex = 22 * fine + 12 * caustic
    img = np.clip(img + tex[..., None], 0, 255).astype(np.uint8)
    for cx, cy, a, b, d, col in spec["fish"]:
        tx, bb = cx - d * (a + int(a * 0.6)), int(b * 1.2)
        pts = np.array([[cx - d * int(a * 0.6), cy], [tx, cy - bb], [tx, cy + bb]], np.int32)
        cv2.fillPoly(img, [pts], col)
        cv2.ellipse(img, (cx, cy), (a, b), 0, 0, 360, col, -1)
    for cls, cx, cy, r, col in spec["shapes"]:
        if cls == 1:
            cv2.circle(img, (cx, cy), r, col, -1)
        elif cls == 2:
            cv2.rectangle(img, (cx - r, cy - r), (cx + r, cy + r), col, -1)
        else:
            pts = np.array([[cx, cy - r], [cx - r, cy + r], [cx + r, cy + r]], np.int32)
            cv2.fillPoly(img, [pts], col)
    return img
