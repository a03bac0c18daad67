"""Detection data for the few-shot detector: class remapping, cached features, COCO AP, progress.

Pure helpers (no network): the data set is read with :func:`shared.data.datasets.load_dataset` (YOLO or
COCO JSON); AP is computed by pycocotools, never by hand.
"""
from __future__ import annotations

import contextlib
import io
import sys
import time
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch
from torchvision.models.detection.image_list import ImageList

from shared.detection.model import (CropRoIPool, cached_crop_rows, feature_maps, imagenet_rgb_tensor, last_layer,
                                    read_bgr, robot_view)
from shared.data.datasets import load_dataset


# ---------------------------------------------------------------------------------------------
# Progress bar with ETA (stderr)
# ---------------------------------------------------------------------------------------------
class ProgressBar:
    """``[#####.....] 50/100 1.2 it/s ETA 0:41 loss 0.83`` on stderr, at most a few times a second."""

    def __init__(self, total: int, desc: str = "", stream=None, min_interval: float = 0.5, log=None):
        self.total, self.desc, self.n = max(1, int(total)), desc, 0
        self.stream = stream or sys.stderr
        self.t0 = time.monotonic()
        self._last = 0.0
        self.min_interval = min_interval
        self.log = log  # optional file-like for a plain line per update (background runs)
        self.postfix = ""

    def update(self, k: int = 1, postfix: str = "") -> None:
        self.n += k
        self.postfix = postfix or self.postfix
        now = time.monotonic()
        if now - self._last >= self.min_interval or self.n >= self.total:
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        el = now - self.t0
        rate = self.n / el if el > 0 else 0.0
        eta = (self.total - self.n) / rate if rate > 0 else float("inf")
        frac = min(1.0, self.n / self.total)
        bar = "#" * int(frac * 24) + "." * (24 - int(frac * 24))
        eta_s = "?" if eta == float("inf") else f"{int(eta // 60)}:{int(eta % 60):02d}"
        line = f"{self.desc} [{bar}] {self.n}/{self.total} {rate:.2f} it/s ETA {eta_s} {self.postfix}"
        print("\r" + line, end="", file=self.stream, flush=True)
        if self.log is not None:
            print(line, file=self.log, flush=True)

    def close(self) -> None:
        self._draw(time.monotonic())
        print(file=self.stream, flush=True)


# ---------------------------------------------------------------------------------------------
# Class remapping
# ---------------------------------------------------------------------------------------------
@dataclass
class LabelledImage:
    """An image with boxes ``(N, 4)`` xyxy in pixels and class *names*."""

    path: str
    width: int
    height: int
    boxes: np.ndarray
    labels: list[str]
    split: str = ""


def load_split(dataset: str, splits: Sequence[str] | None, keep: Iterable[str] | None = None) -> tuple[list[LabelledImage], list[str]]:
    """Images of ``splits`` with only the boxes of classes ``keep`` (all if None); images stay."""
    ds = load_dataset(dataset, splits=list(splits) if splits else None)
    names = ds.class_names
    keep = set(names if keep is None else keep)
    unknown = keep - set(names)
    if unknown:
        raise ValueError(f"classes {sorted(unknown)} not in the data set's classes {names}")
    out = []
    for im in ds.images:
        bx = [(b[1], b[2], b[3], b[4]) for b in im.boxes if names[b[0]] in keep]
        lb = [names[b[0]] for b in im.boxes if names[b[0]] in keep]
        out.append(LabelledImage(str(im.path), im.width, im.height,
                                 np.asarray(bx, np.float32).reshape(-1, 4), lb, im.split))
    return out, names


def photos_of(dataset: str, split: str, cls: str, n: int) -> list[LabelledImage]:
    """The first ``n`` photos of ``split`` that show ``cls``, with its boxes only (make bench's shots and
    held-out photos: benchmarks/detector.py)."""
    images, _ = load_split(dataset, [split], keep=[cls])
    return [im for im in images if cls in im.labels][:n]


def image_with(img: LabelledImage, keep: Iterable[str]) -> LabelledImage:
    keep = set(keep)
    idx = [i for i, l in enumerate(img.labels) if l in keep]
    return LabelledImage(img.path, img.width, img.height, img.boxes[idx].reshape(-1, 4),
                         [img.labels[i] for i in idx], img.split)


# ---------------------------------------------------------------------------------------------
# Backbone-feature cache (base training: the ImageNet features are frozen)
# ---------------------------------------------------------------------------------------------
@torch.inference_mode()
def transformed_sample(model, bgr: np.ndarray, boxes: np.ndarray | None = None, flip: bool = False,
                       short_side: int | None = None) -> tuple[ImageList, torch.Tensor | None]:
    """The model's own transform of one image: the ImageList it runs on (normalised, padded tensor
    and the size before padding) and ``boxes`` (xyxy, the image's pixels) in its pixels.

    ``flip`` mirrors the image first; ``short_side`` (aspect-keeping models only) resizes to that
    short side instead of the model's, its long-side limit scaled alike: base training's scale jitter.
    """
    if flip:
        bgr = bgr[:, ::-1]
        if boxes is not None and len(boxes):
            w = bgr.shape[1]
            boxes = np.array(boxes, np.float32)
            boxes[:, [0, 2]] = w - boxes[:, [2, 0]]
    t = imagenet_rgb_tensor(bgr)
    tgt = None if boxes is None else [{"boxes": torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4),
                                        "labels": torch.zeros(len(boxes), dtype=torch.int64)}]
    tr = model.transform
    saved = tr.min_size, tr.max_size
    if short_side:
        cfg = model.config
        if not cfg.max_size:
            raise ValueError("short_side needs a model that keeps the aspect (max_size > 0)")
        tr.min_size, tr.max_size = (int(short_side),), int(round(cfg.max_size * short_side / cfg.input_size))
    try:
        il, tgt = tr([t], tgt)
    finally:
        tr.min_size, tr.max_size = saved
    return il, (None if tgt is None else tgt[0]["boxes"])


def transformed_input(model, bgr: np.ndarray, boxes: np.ndarray | None = None, flip: bool = False):
    """:func:`transformed_sample` as (normalised tensor (1, 3, H, W), boxes in its pixels, original (h, w))."""
    il, boxes = transformed_sample(model, bgr, boxes, flip)
    return il.tensors, boxes, tuple(bgr.shape[:2])


def dummy_image_list(batch: int, size: int) -> ImageList:
    """An ImageList the RPN's anchor generator can read sizes from (the pixels are not used)."""
    return ImageList(torch.zeros(batch, 1, size, size).expand(batch, 3, size, size), [(size, size)] * batch)


# ---------------------------------------------------------------------------------------------
# Evaluation cache: box-head features of the (frozen) test proposals; only the last layer changes
# ---------------------------------------------------------------------------------------------
@dataclass
class EvalCache:
    proposals: list[torch.Tensor]     # per image (P, 4) in transformed pixels
    features: list[torch.Tensor]      # per image (P, D) box-head outputs
    orig_sizes: list[tuple[int, int]]
    sizes: list[tuple[int, int]]      # per image (h, w) after the model's transform


@torch.inference_mode()
def build_eval_cache(model, images: Sequence[LabelledImage], progress: bool = True) -> EvalCache:
    model.eval()
    bar = ProgressBar(len(images), "eval cache") if progress else None
    props, feats, sizes, in_sizes = [], [], [], []
    for im in images:
        bgr = read_bgr(im.path)
        il, _ = transformed_sample(model, bgr)
        hw = tuple(bgr.shape[:2])
        fm = feature_maps(model, il.tensors)
        p, _ = model.rpn(il, fm)
        pool = model.roi_heads.box_roi_pool
        # a crop model's crops as on the robot (a guided one's at every row: predict_from_cache picks them)
        rows = {"crop_rows": [cached_crop_rows(model, len(p[0]))]} if isinstance(pool, CropRoIPool) else {}
        bf = model.roi_heads.box_head(pool(fm, p, il.image_sizes, **rows))
        props.append(p[0])
        feats.append(bf)
        sizes.append(hw)
        in_sizes.append(il.image_sizes[0])
        if bar:
            bar.update()
    if bar:
        bar.close()
    return EvalCache(props, feats, sizes, in_sizes)


@torch.inference_mode()
def predict_from_cache(model, cache: EvalCache, predictor=None) -> list[dict]:
    """Detections (boxes in original pixels, labels = slots, scores) with ``predictor`` (default the model's)."""
    predictor = predictor or last_layer(model)
    rh = model.roi_heads
    view = robot_view(model)  # a guided crop model: the rows the robot would crop with this predictor
    out = []
    for p, f, hw, size in zip(cache.proposals, cache.features, cache.orig_sizes, cache.sizes):
        logits, deltas = predictor(view(predictor, f) if view else f)
        boxes, scores, labels = rh.postprocess_detections(logits, deltas, [p], [size])
        det = [{"boxes": boxes[0], "scores": scores[0], "labels": labels[0]}]
        det = model.transform.postprocess(det, [size], [hw])[0]
        out.append(det)
    return out


# ---------------------------------------------------------------------------------------------
# COCO AP through pycocotools
# ---------------------------------------------------------------------------------------------
def coco_ap(images: Sequence[LabelledImage], detections: Sequence[dict], slot_names: Sequence[str],
            classes: Sequence[str]) -> dict:
    """AP (0.5:0.95) and AP50 per class of ``classes`` and their mean, by pycocotools.

    ``detections[i]`` belongs to ``images[i]`` (labels are slot indices into ``slot_names``).
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    cats = [{"id": i + 1, "name": c} for i, c in enumerate(classes)]
    cid = {c: i + 1 for i, c in enumerate(classes)}
    gt = {"images": [], "annotations": [], "categories": cats}
    dt = []
    for i, (im, det) in enumerate(zip(images, detections)):
        gt["images"].append({"id": i + 1, "width": im.width, "height": im.height})
        for b, l in zip(im.boxes.tolist(), im.labels):
            if l in cid:
                w, h = b[2] - b[0], b[3] - b[1]
                gt["annotations"].append({"id": len(gt["annotations"]) + 1, "image_id": i + 1, "category_id": cid[l],
                                          "bbox": [b[0], b[1], w, h], "area": w * h, "iscrowd": 0})
        for b, s, l in zip(det["boxes"].tolist(), det["scores"].tolist(), det["labels"].tolist()):
            name = slot_names[l]
            if name in cid:
                dt.append({"image_id": i + 1, "category_id": cid[name], "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]],
                           "score": float(s)})
    result = {"per_class": {}, "AP": 0.0, "AP50": 0.0}
    with contextlib.redirect_stdout(io.StringIO()):
        cg = COCO()
        cg.dataset = gt
        cg.createIndex()
        if not dt:
            for c in classes:
                result["per_class"][c] = {"AP": 0.0, "AP50": 0.0}
            return result
        cd = cg.loadRes(dt)
        ev = COCOeval(cg, cd, "bbox")
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"]  # [T, R, K, A, M]
    aps, ap50s = [], []
    for k, c in enumerate(classes):
        pk = prec[:, :, k, 0, -1]
        ap = float(np.mean(pk[pk > -1])) if (pk > -1).any() else 0.0
        p50 = prec[0, :, k, 0, -1]
        ap50 = float(np.mean(p50[p50 > -1])) if (p50 > -1).any() else 0.0
        result["per_class"][c] = {"AP": ap * 100, "AP50": ap50 * 100}
        aps.append(ap * 100)
        ap50s.append(ap50 * 100)
    result["AP"] = float(np.mean(aps)) if aps else 0.0
    result["AP50"] = float(np.mean(ap50s)) if ap50s else 0.0
    return result
