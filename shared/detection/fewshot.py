"""Few-shot fine-tuning of the last layer on cached box-head features (pure maths, no I/O).

* :func:`cache_image` runs the frozen part once per training image: RPN proposals (+ the ground
  truth boxes, as torchvision does) and their box-head features, matched to the ground truth.
* :class:`FineTuner` then iterates on the cosine last layer only: sample RoIs per cached image
  (torchvision's balanced sampler), ``fastrcnn_loss``, SGD. ~100x cheaper than full forwards.
* Samplers: :class:`TFASampler` (fixed balanced K-shot set, uniform minibatches) and
  :class:`WeightedMixtureSampler` (AirInteraction: novel images ``r`` times as often as base).
* :func:`imprint` sets a class's cosine weight from the normalised box-head features of its
  boxes, so a class is detectable the moment its first box arrives; :func:`blend_imprint` gives a
  fine-tuned row back a share of its imprint (what the trainer publishes).
* :func:`k_shot_images` draws TFA-style K-shot sets (K instances of a class in total).
"""
from __future__ import annotations

import copy
import random
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.roi_heads import fastrcnn_loss
from torchvision.ops import box_iou

from shared.detection.model import (CosineBoxPredictor, CropRoIPool, feature_maps, imagenet_rgb_tensor, last_layer,
                                    robot_crop_rows)

FG_IOU = 0.5


@dataclass
class ImageCache:
    """One training image's frozen-part outputs. Labels are names, resolved to slots at sampling."""

    key: str
    kind: str                    # "base" | "novel"
    proposals: torch.Tensor      # (P, 4) transformed pixels; the last G rows are the GT boxes
    features: torch.Tensor       # (P, D) box-head outputs (fp16 in the cache)
    matched: torch.Tensor        # (P,) index into gt_labels, -1 = background (IoU < 0.5)
    reg_targets: torch.Tensor    # (P, 4) box-coder deltas to the matched GT (0 for background)
    gt_labels: list[str]
    n_gt: int

    def gt_features(self, label: str | None = None) -> torch.Tensor:
        """Box-head features of the ground-truth boxes themselves (of ``label`` if given)."""
        f = self.features[-self.n_gt:] if self.n_gt else self.features[:0]
        if label is None:
            return f
        idx = [i for i, l in enumerate(self.gt_labels) if l == label]
        return f[idx]

    def background_features(self) -> torch.Tensor:
        """Box-head features of the proposals that match no box (IoU < 0.5): this image's background."""
        return self.features[self.matched < 0]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.proposals, self.features, self.matched, self.reg_targets))


def frozen_maps(model, bgr: np.ndarray, boxes: np.ndarray | None = None):
    """Transform + backbone (eval mode): ``(feature maps, image list, gt boxes in the transformed pixels)``."""
    model.eval()
    t = imagenet_rgb_tensor(bgr)
    tgt = None
    if boxes is not None:
        tgt = [{"boxes": torch.as_tensor(np.asarray(boxes, np.float32)).reshape(-1, 4),
                "labels": torch.zeros(len(boxes), dtype=torch.int64)}]
    il, tgt = model.transform([t], tgt)
    gt = tgt[0]["boxes"] if tgt is not None else torch.zeros(0, 4)
    return feature_maps(model, il.tensors), il, gt


def frozen_forward(model, bgr: np.ndarray, boxes: np.ndarray | None = None, n_proposals: int | None = None):
    """Transform + backbone + RPN (eval mode): ``(feature maps, image list, proposals, gt boxes)``."""
    fm, il, gt = frozen_maps(model, bgr, boxes)
    rpn = model.rpn
    saved = dict(rpn._pre_nms_top_n), dict(rpn._post_nms_top_n)
    if n_proposals:
        rpn._pre_nms_top_n["testing"] = max(saved[0]["training"], n_proposals)
        rpn._post_nms_top_n["testing"] = n_proposals
    try:
        props, _ = rpn(il, fm)
    finally:
        rpn._pre_nms_top_n, rpn._post_nms_top_n = saved
    return fm, il, props[0], gt


def box_features(model, fm: dict, il: ImageList, boxes: torch.Tensor, crop_rows=None) -> torch.Tensor:
    """The box head's output (P, D) for ``boxes`` on the feature maps (frozen part).

    A crop model (``DetectorConfig.crop``) embeds crops for the rows the robot crops, or for the rows
    ``crop_rows`` names (a training image: :func:`shared.detection.model.robot_crop_rows` and its
    ground-truth boxes)."""
    rh = model.roi_heads
    if crop_rows is not None and isinstance(rh.box_roi_pool, CropRoIPool):
        return rh.box_head(rh.box_roi_pool(fm, [boxes], il.image_sizes, crop_rows=[crop_rows]))
    return rh.box_head(rh.box_roi_pool(fm, [boxes], il.image_sizes))


def mirrored_boxes(boxes: np.ndarray, width: int) -> np.ndarray:
    """xyxy ``boxes`` of an image ``width`` px wide, where they lie in its left-right mirror."""
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    return np.stack([width - b[:, 2], b[:, 1], width - b[:, 0], b[:, 3]], 1)


@torch.inference_mode()
def cache_image(model, bgr: np.ndarray, boxes: np.ndarray, labels: Sequence[str], key: str = "",
                kind: str = "novel", n_proposals: int | None = None, mirror: bool = False) -> ImageCache:
    """Run the frozen part once for a training image (boxes xyxy in the image's pixels).

    ``mirror``: each ground-truth box's features are the mean of its own and those of the same box in
    the mirrored image (the frozen part run a second time), so an imprint and the positives of one
    shot depend less on which way the object faces (the trainer's default, ``trainer.mirror_shots``;
    docs/detector.md, "Shots and their mirror")."""
    n_proposals = n_proposals or model.config.rpn_post_nms_train
    fm, il, props, gt = frozen_forward(model, bgr, boxes, n_proposals)
    allp = torch.cat([props, gt])
    # a crop model: the proposals the robot would crop and every ground-truth box
    rows = torch.cat([robot_crop_rows(model, len(props)), len(props) + torch.arange(len(gt))])
    feats = box_features(model, fm, il, allp, rows)
    if mirror and len(gt):
        flipped = mirrored_boxes(boxes, bgr.shape[1])
        fm_m, il_m, gt_m = frozen_maps(model, np.ascontiguousarray(bgr[:, ::-1]), flipped)  # no proposals needed
        gt_feats = box_features(model, fm_m, il_m, gt_m, torch.arange(len(gt_m)))
        feats = torch.cat([feats[:len(props)], (feats[len(props):] + gt_feats) / 2])
    if len(gt):
        iou = box_iou(allp, gt)
        best, idx = iou.max(1)
        matched = torch.where(best >= FG_IOU, idx, torch.full_like(idx, -1))
        tgt_boxes = gt[idx.clamp(min=0)]
        reg = model.roi_heads.box_coder.encode([tgt_boxes], [allp])[0]
        reg[matched < 0] = 0
    else:
        matched = torch.full((len(allp),), -1, dtype=torch.int64)
        reg = torch.zeros(len(allp), 4)
    return ImageCache(key, kind, allp.clone(), feats.to(torch.float16).clone(), matched.clone(), reg.clone(),
                      list(labels), len(gt))


def labels_for(cache: ImageCache, predictor: CosineBoxPredictor) -> torch.Tensor:
    """Slot label per cached RoI (0 = background; a GT of a class without a slot = background)."""
    slots = torch.tensor([predictor.slot_of(l) or 0 for l in cache.gt_labels] + [0], dtype=torch.int64)
    return slots[cache.matched]  # -1 indexes the trailing 0


def sample_rois(labels: torch.Tensor, n: int, positive_fraction: float, gen: torch.Generator) -> torch.Tensor:
    """torchvision's balanced sampling (at most ``positive_fraction`` foreground), seeded."""
    pos = torch.where(labels > 0)[0]
    neg = torch.where(labels == 0)[0]
    n_pos = min(int(n * positive_fraction), len(pos))
    n_neg = min(n - n_pos, len(neg))
    p = pos[torch.randperm(len(pos), generator=gen)[:n_pos]]
    q = neg[torch.randperm(len(neg), generator=gen)[:n_neg]]
    return torch.cat([p, q])


def last_layer_loss(predictor: CosineBoxPredictor, features: torch.Tensor, labels: torch.Tensor,
                    reg_targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    logits, deltas = predictor(features)  # the predictor converts the fp16 cache once
    return fastrcnn_loss(logits, deltas, [labels], [reg_targets.float()])


def full_forward_loss(model, bgr: np.ndarray, cache: ImageCache, roi_index: torch.Tensor):
    """The same loss through a full forward pass (backbone, box head; used to check the cache)."""
    predictor = last_layer(model)
    with torch.no_grad():
        fm, il, _, _ = frozen_forward(model, bgr, None)
        feats = box_features(model, fm, il, cache.proposals[roi_index])
    labels = labels_for(cache, predictor)[roi_index]
    return last_layer_loss(predictor, feats, labels, cache.reg_targets[roi_index])


# ---------------------------------------------------------------------------------------------
# Samplers
# ---------------------------------------------------------------------------------------------
class TFASampler:
    """TFA baseline: a fixed balanced set; each minibatch drawn uniformly (epochs, shuffled)."""

    def __init__(self, keys: Sequence[str], seed: int = 0):
        self.keys = list(keys)
        self.rng = random.Random(seed)
        self._order: list[str] = []

    def sample(self, n: int) -> list[str]:
        out = []
        while len(out) < n and self.keys:
            if not self._order:
                self._order = self.rng.sample(self.keys, len(self.keys))
            out.append(self._order.pop())
        return out


class WeightedMixtureSampler:
    """AirInteraction: novel images drawn ``ratio`` times as often as base images (with replacement).

    The pool grows online (:meth:`add`); nothing is duplicated, only the draw weights differ.
    """

    def __init__(self, ratio: float = 3.0, seed: int = 0):
        self.ratio = float(ratio)
        self.rng = random.Random(seed)
        self.base: list[str] = []
        self.novel: list[str] = []

    def add(self, key: str, kind: str) -> None:
        target = self.novel if kind == "novel" else self.base
        if key not in target:
            target.append(key)

    def probability_novel(self) -> float:
        wn, wb = self.ratio * len(self.novel), float(len(self.base))
        return wn / (wn + wb) if wn + wb else 0.0

    def sample(self, n: int) -> list[str]:
        keys = self.novel + self.base
        if not keys:
            return []
        w = [self.ratio] * len(self.novel) + [1.0] * len(self.base)
        return self.rng.choices(keys, weights=w, k=n)


# ---------------------------------------------------------------------------------------------
# Imprinting
# ---------------------------------------------------------------------------------------------
def imprint_weight(features: torch.Tensor, background: torch.Tensor | None = None, normalized=None) -> torch.Tensor:
    """Qi et al.'s weight imprinting: the normalised mean of the L2-normalised box features.

    ``background`` (box-head features of background RoIs, e.g. the shot image's other proposals):
    their normalised mean is subtracted first ("centred" imprinting). Box-head features come out of
    a ReLU, so every RoI has a large cosine with a plain imprinted weight and the new class fires on
    everything; the difference points from "any RoI" to "this object" (docs/detector.md).

    ``normalized``: how the last layer normalises a feature (:meth:`CosineBoxPredictor.normalized`;
    a semantic model normalises its two parts apart); default: the whole vector.
    """
    if features.numel() == 0:
        raise ValueError("imprinting needs at least one box")
    norm = normalized or (lambda x: F.normalize(x.float(), dim=1))
    w = norm(features.float()).mean(0)
    if background is not None and len(background):
        w = w - norm(background.float()).mean(0)
    return F.normalize(w, dim=0)


def imprint(predictor: CosineBoxPredictor, name: str, features: torch.Tensor,
            background: torch.Tensor | None = None) -> int:
    """Add (or re-imprint) class ``name`` from its boxes' features; grow if needed; return its slot."""
    w = imprint_weight(features, background, predictor.normalized)
    slot = predictor.slot_of(name)
    if slot is None:
        return predictor.add_class(name, w)
    with torch.no_grad():
        predictor.cls_weight[slot] = w * predictor.cls_weight[slot].norm().clamp(min=1e-6)
    return slot


def class_imprints(caches: Iterable[ImageCache], classes: Iterable[str], predictor: CosineBoxPredictor,
                   centred: bool = True) -> dict[str, torch.Tensor]:
    """Each of ``classes``' imprint (:func:`imprint_weight`) from every box of it in ``caches`` (its
    shots so far), centred on those images' background RoIs; a class without a box is left out."""
    out = {}
    for name in classes:
        feats, bgs = [], []
        for c in caches:
            if name in c.gt_labels:
                feats.append(c.gt_features(name))
                bgs.append(c.background_features())
        if feats:
            out[name] = imprint_weight(torch.cat(feats), torch.cat(bgs) if centred else None, predictor.normalized)
    return out


def blend_imprint(predictor: CosineBoxPredictor, imprints: dict[str, torch.Tensor], share: float) -> CosineBoxPredictor:
    """A copy of ``predictor`` whose rows of ``imprints``' classes have ``share`` of their ImageNet part's
    direction from the imprint and the rest from the fine-tuned row (Wortsman et al.'s WiSE-FT, per row).

    Fine-tuning on one to three shots makes a row precise on what it was shown but turns it away from
    other objects of its class; the imprint generalises better and boxes more that is not the class
    (docs/detector.md, "Fine-tuned rows blended with their imprint"). Only the part a semantic model
    reads from ImageNet is blended (blending the box head's part too gave nothing); the box-head part,
    the box regression and every other row stay as they are, so a model without that part, or
    ``share`` 0, gets the rows unchanged."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"the imprint's share must be in [0, 1], got {share}")
    out = copy.deepcopy(predictor)
    if not predictor.split or share == 0.0:
        return out
    sp = predictor.split
    with torch.no_grad():
        for name, w in imprints.items():
            slot = out.slot_of(name)
            if slot is None:
                continue
            row = F.normalize(out.cls_weight[slot].float(), dim=0)
            w = F.normalize(w.float(), dim=0)
            row[sp:] = (1.0 - share) * row[sp:] + share * w[sp:]
            # the cosine normalises the row: only its direction matters; keep its norm for the fine-tuning
            out.cls_weight[slot] = F.normalize(row, dim=0) * out.cls_weight[slot].norm()
    return out


# ---------------------------------------------------------------------------------------------
# Fine-tuner
# ---------------------------------------------------------------------------------------------
class FineTuner:
    """SGD on the cosine last layer over a pool of :class:`ImageCache`.

    ``fixed_slots``: slots whose classifier and regression rows stay as they are (e.g. background
    and the base classes, so that fine-tuning on a few K-shot base images cannot forget them; the
    TFA protocol trains every row). Only the other rows move.

    ``train_regression``: False keeps every row's box regression as it is (a new class keeps the
    base classes' mean it was given by ``add_class``) and trains the classifier only. Fitted on
    1-3 boxes, the class-specific regression overfit within seconds and took most of the new
    class's AP with it (docs/detector.md, "Fine-tuning that keeps the imprint").
    """

    def __init__(self, predictor: CosineBoxPredictor, lr: float = 0.01, momentum: float = 0.9,
                 weight_decay: float = 1e-4, rois_per_image: int = 128, positive_fraction: float = 0.25,
                 seed: int = 0, fixed_slots: Sequence[int] = (), train_regression: bool = True):
        self.predictor = predictor
        self.train_regression = bool(train_regression)
        self.fixed_slots = sorted(set(int(s) for s in fixed_slots))
        self.lr, self.momentum, self.weight_decay = lr, momentum, weight_decay
        self.rois_per_image = rois_per_image
        self.positive_fraction = positive_fraction
        self.gen = torch.Generator().manual_seed(seed)
        self.pool: dict[str, ImageCache] = {}
        self.iteration = 0
        self.last_loss = float("nan")
        self._make_optimizer()

    def _make_optimizer(self) -> None:
        self._params = [id(p) for p in self.predictor.parameters()]
        p = self.predictor
        params = [p.cls_weight] + ([p.bbox_pred.weight, p.bbox_pred.bias] if self.train_regression else [])
        self.opt = torch.optim.SGD(params, lr=self.lr, momentum=self.momentum, weight_decay=self.weight_decay)

    def add(self, cache: ImageCache) -> None:
        self.pool[cache.key] = cache

    def batch(self, keys: Iterable[str]):
        """Sampled (features, labels, regression targets) over the images ``keys``."""
        fs, ls, rs = [], [], []
        for k in keys:
            c = self.pool[k]
            lab = labels_for(c, self.predictor)
            idx = sample_rois(lab, self.rois_per_image, self.positive_fraction, self.gen)
            fs.append(c.features[idx])
            ls.append(lab[idx])
            rs.append(c.reg_targets[idx])
        return torch.cat(fs), torch.cat(ls), torch.cat(rs)

    def step(self, keys: Sequence[str]) -> float:
        if not keys:
            return float("nan")
        if [id(p) for p in self.predictor.parameters()] != self._params:
            self._make_optimizer()  # the last layer grew: new parameter tensors
        self.predictor.train()
        f, l, r = self.batch(keys)
        cls_loss, box_loss = last_layer_loss(self.predictor, f, l, r)
        loss = cls_loss + box_loss if self.train_regression else cls_loss
        self.opt.zero_grad()
        loss.backward()
        if self.fixed_slots:
            p = self.predictor
            fixed = torch.tensor(self.fixed_slots)
            keep_w = p.cls_weight.data[fixed].clone()
            keep_b = p.bbox_pred.weight.data.view(p.num_slots, 4, -1)[fixed].clone()
            keep_bb = p.bbox_pred.bias.data.view(p.num_slots, 4)[fixed].clone()
        self.opt.step()
        if self.fixed_slots:  # restore after the step: momentum and weight decay move them too
            with torch.no_grad():
                p.cls_weight.data[fixed] = keep_w
                p.bbox_pred.weight.data.view(p.num_slots, 4, -1)[fixed] = keep_b
                p.bbox_pred.bias.data.view(p.num_slots, 4)[fixed] = keep_bb
        self.iteration += 1
        self.last_loss = float(loss.detach())
        return self.last_loss


# ---------------------------------------------------------------------------------------------
# K-shot sets (TFA protocol: K annotated instances of each class in total)
# ---------------------------------------------------------------------------------------------
def k_shot_images(images: Sequence, cls: str, k: int, seed: int, exclude: set | None = None) -> list[tuple[int, list[int]]]:
    """``[(image index, [box indices of cls])]`` with exactly ``k`` instances when possible.

    Random images containing ``cls``; an image is taken with all its instances of ``cls`` if they
    fit in what is left of ``k`` (TFA's few-shot split rule). ``images[i].labels`` are names.
    """
    rng = random.Random(f"{seed}-{cls}-{k}")
    cand = [i for i, im in enumerate(images) if cls in im.labels and i not in (exclude or set())]
    best: list[tuple[int, list[int]]] = []
    best_left = k + 1
    for _ in range(50):  # TFA's rule is greedy over a random order; retry orders until exactly k
        rng.shuffle(cand)
        out, left = [], k
        for i in cand:
            idx = [j for j, l in enumerate(images[i].labels) if l == cls]
            if len(idx) <= left:
                out.append((i, idx))
                left -= len(idx)
            if left == 0:
                break
        if left < best_left:
            best, best_left = out, left
        if left == 0:
            break
    if not best and cand:  # every image has more than k instances: take k of one
        i = cand[0]
        best = [(i, [j for j, l in enumerate(images[i].labels) if l == cls][:k])]
    return best
