"""The few-shot detector: torchvision Faster R-CNN assembled from named parts (TFA architecture).

Parts, each a module you can swap (torchvision's ``FasterRCNN(backbone, box_predictor=...)``):

* ``model.backbone.features`` - ImageNet MobileNetV2 ``features`` (fetched at setup), with block
  13's output joined to the last map (:class:`SkipFeatures`, ``skip_block``); base training's
  second stage tunes the last stage (blocks >= ``model.tuned_from``), which the checkpoint then
  carries; frozen in fine-tuning;
* ``model.backbone.reduce``   - 1x1 conv 1376 -> 256 + ReLU: a whitened PCA of those features,
  fixed in base training (:func:`set_pca_reduction`), or learned (``--reduce learned``);
* ``model.rpn``, ``model.roi_heads.box_head`` - trained in base training, then frozen;
* ``model.roi_heads.box_predictor`` - :class:`CosineBoxPredictor`, TFA's last layer: scaled cosine
  classifier (scale 20) + class-specific box regression. The only part fine-tuning trains.

With ``DetectorConfig(neck="fpn")`` the backbone is :class:`FPNBackbone` instead: the frozen
ImageNet blocks' stride-8/16/32 outputs (:data:`FPN_TAPS`) through a trained feature pyramid
(``model.backbone.fpn``), RoIs pooled from the level that fits their size, and with ``max_size``
the input keeps its aspect (short side ``input_size``): the multi-scale base detector of the
detector issue (docs/detector.md). With ``semantic`` as well (the default model), the last layer
also reads each RoI's ImageNet 1280-d feature (:class:`SemanticRoIPool`, :func:`add_semantic`):
what new classes are imprinted and fine-tuned on, since the box head knows only the base classes.

"Freeze all but the last layer" is :func:`freeze_all_but_last_layer` - one line.

Slots of the last layer: ``0`` background, ``1..B`` base classes, then a novel capacity (default
10) that :meth:`CosineBoxPredictor.grow` extends when it is used up. Unused slots are masked to a
very negative logit, so they never win.

The model id is a hash of everything frozen (:func:`model_id`): a head is only applied to a model
with the same id.
"""
from __future__ import annotations

import copy
import hashlib
import io
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Sequence

import cv2
import numpy as np
import torch
from torch import nn
import torch.nn.functional as F
from torchvision.models.detection import FasterRCNN
from torchvision.models.detection.faster_rcnn import TwoMLPHead
from torchvision.models.detection.rpn import AnchorGenerator, RegionProposalNetwork
from torchvision.models.detection.transform import GeneralizedRCNNTransform
from torchvision.ops import MultiScaleRoIAlign, nms
from torchvision.ops.feature_pyramid_network import FeaturePyramidNetwork, LastLevelMaxPool

from shared.detection.roialign import PyramidRoIAlign, fast_roi_align
from shared.vision.weights import load_imagenet_features

CHECKPOINT_FORMAT = 1
BACKGROUND = "__background__"
UNUSED_LOGIT = -1e4  # unused slots: softmax gives exactly 0, they never win
IMAGENET_MEAN, IMAGENET_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]  # the model's transform normalises


@dataclass
class DetectorConfig:
    """Everything that shapes the frozen part of the model (and therefore its id)."""

    input_size: int = 320
    backbone_stride: int = 16          # 32 = MobileNetV2 as is; 16 = last stage dilated (20x20 map at 320 px)
    skip_block: int = 14               # features[:14]'s output (96 ch, stride 16) joins the last map; 0 = off
    reduced_channels: int = 256
    representation_size: int = 512
    roi_output_size: int = 7
    anchor_sizes: tuple = (16, 32, 64, 128, 256)
    aspect_ratios: tuple = (0.5, 1.0, 2.0)
    rpn_pre_nms_test: int = 300
    rpn_post_nms_test: int = 150
    rpn_pre_nms_train: int = 1000
    rpn_post_nms_train: int = 500
    box_score_thresh: float = 0.05
    box_detections_per_img: int = 50
    box_batch_size_per_image: int = 128
    cosine_scale: float = 20.0
    neck: str = "single"               # "single": one map (1x1-reduced); "fpn": a pyramid over strides 8/16/32
    fpn_channels: int = 128            # neck "fpn": channels of every pyramid level
    max_size: int = 0                  # 0: square input_size x input_size; > 0: short side input_size, long <= max_size
    semantic: int = 0                  # neck "fpn": > 0 = the last layer also sees each RoI's ImageNet 1280-d
                                       # feature (block 18 at stride 32, RoIAligned semantic x semantic, averaged)
    crop: int = 0                      # semantic models: > 0 = that feature is instead the RoI cropped from the
                                       # input (crop_context added on each side), resized to crop x crop and
                                       # embedded by all of ImageNet MobileNetV2, for the first crop_top
                                       # proposals of a frame (the RPN's best); zero for the rest (CropRoIPool)
    crop_top: int = 30
    crop_context: float = 0.1
    crop_nms: float = 1.0              # crop models: < 1 = the crop_top proposals cropped are the best that an
                                       # NMS at this IoU keeps (PyramidRPN; measured, not the default:
                                       # bench/crop_rows_spread/), 1 = the best
    crop_guide: int = 0                # crop models: > 0 = that many of the crop_top rows cropped are the ones
                                       # the taught classes score highest on the box head's part alone, the rest
                                       # the RPN's best (guided_crop_rows; bench/crop_guide/)

    # Fields added after the first checkpoints, with the values that build the model those had: they
    # are left out of to_dict() (so of the model id) at those values, and older models keep their id.
    LATER_FIELDS: ClassVar[dict] = {"neck": "single", "fpn_channels": 128, "max_size": 0, "semantic": 0,
                                    "crop": 0, "crop_top": 30, "crop_context": 0.1, "crop_nms": 1.0,
                                    "crop_guide": 0}

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()
                if k not in self.LATER_FIELDS or v != self.LATER_FIELDS[k]}

    @classmethod
    def from_dict(cls, d: dict) -> "DetectorConfig":
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in cls.__dataclass_fields__}
        kw.setdefault("skip_block", 0)  # checkpoints from before the skip connection
        return cls(**kw)


def dilate_last_stage(features: nn.Module, start: int = 14) -> nn.Module:
    """Stride 32 -> 16: the last stride-2 conv gets stride 1, the 3x3 convs after it dilation 2.

    The ImageNet weights stay valid (DeepLab's trick); small objects get a 2x finer RoI grid.
    """
    if getattr(features, "dilated_stride16", False):
        return features  # already done (a module shared between models)
    d = 1
    for block in list(features)[start:]:
        for m in block.modules():
            if isinstance(m, nn.Conv2d) and m.kernel_size == (3, 3):
                if m.stride == (2, 2):
                    m.stride, d = (1, 1), 2
                    m.dilation, m.padding = (1, 1), (1, 1)
                else:
                    m.dilation, m.padding = (d, d), (d, d)
    features.dilated_stride16 = True
    return features


class SkipFeatures(nn.Sequential):
    """MobileNetV2 ``features`` whose output also carries block ``tap``'s output (same stride).

    The last stage's 1280 channels are tuned to ImageNet's whole-image classes; block 13's 96
    mid-level channels localise better. Same children and keys as the plain ``features``, so the
    ImageNet weights load unchanged. Validation AP50 of the base model rose from 1.4-2.8 to 6.0
    with them (docs/detector.md).
    """

    def __init__(self, features: nn.Sequential, tap: int):
        super().__init__(*features.children())
        self.tap = int(tap)
        self.dilated_stride16 = getattr(features, "dilated_stride16", False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x, mid = run_blocks(self, x, 0, len(self))
        return torch.cat([mid, x], 1)


def run_blocks(features: nn.Sequential, x: torch.Tensor, start: int, stop: int,
               mid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Blocks ``start..stop-1`` of MobileNetV2 ``features``: ``(output, the skip tap's input)``.

    The tap's input is ``mid`` unless the tap lies in the range (plain features: no tap). Base
    training's second stage runs the tuned blocks from cached inputs with it.
    """
    tap = getattr(features, "tap", None)
    for i in range(start, stop):
        if i == tap:
            mid = x
        x = features[i](x)
    return x, mid


def feature_channels(features: nn.Module) -> int:
    with torch.no_grad():
        return int(features.eval()(torch.zeros(1, 3, 64, 64)).shape[1])


#: MobileNetV2 blocks whose outputs the pyramid reads: strides 8, 16, 32 (32, 96, 320 channels).
FPN_TAPS = {6: "0", 13: "1", 17: "2"}


class FPNBackbone(nn.Module):
    """Frozen ImageNet MobileNetV2 blocks 0-17 tapped at :data:`FPN_TAPS`, + a trained FPN neck.

    ``features`` keeps all 19 blocks so the ImageNet weights load by their keys (block 18, the
    1280-channel head, is not run). :meth:`taps` is the frozen part (base training caches it),
    ``fpn`` the trained part; the output has the levels ``"0"``, ``"1"``, ``"2"`` and ``"pool"``.
    """

    def __init__(self, features: nn.Sequential, out_channels: int = 128, semantic: bool = False, crop: bool = False):
        super().__init__()
        self.features = features
        self.semantic = bool(semantic)
        self.crop = bool(crop)  # the input goes out under IMAGE for CropRoIPool; block 18 is not run on the frame
        with torch.no_grad():
            chans = [m.shape[1] for m in self._taps(features.eval(), torch.zeros(1, 3, 64, 64)).values()]
        self.fpn = FeaturePyramidNetwork(chans, out_channels, extra_blocks=LastLevelMaxPool())
        self.out_channels = out_channels

    @staticmethod
    def _taps(features: nn.Sequential, x: torch.Tensor) -> "OrderedDict[str, torch.Tensor]":
        out: OrderedDict[str, torch.Tensor] = OrderedDict()
        for i in range(max(FPN_TAPS) + 1):
            x = features[i](x)
            if i in FPN_TAPS:
                out[FPN_TAPS[i]] = x
        return out

    def taps(self, x: torch.Tensor) -> "OrderedDict[str, torch.Tensor]":
        """The frozen ImageNet maps the pyramid reads (what base training caches)."""
        return self._taps(self.features, x)

    def forward(self, x: torch.Tensor) -> "OrderedDict[str, torch.Tensor]":
        # channels-last: oneDNN's depthwise and 1x1 convs run ~1.6x faster on the CPU in that layout
        # (blocks 0-17 at 448 px; bench/detector_speed/); the numbers are the same to float
        # rounding, and every later layer follows the layout by itself
        taps = self.taps(x.contiguous(memory_format=torch.channels_last))
        out = self.fpn(taps)
        if self.crop:
            out[IMAGE] = x
        elif self.semantic:  # ImageNet's own last layer on the stride-32 map: what its classes were read from
            out[SEMANTIC] = self.features[len(self.features) - 1](taps[FPN_TAPS[max(FPN_TAPS)]])
        return out


#: Key of the ImageNet 1280-channel map in the backbone's output (``semantic`` models): read by the
#: RoI pool for the last layer, never by the RPN.
SEMANTIC = "semantic"
#: Key of the normalised input image in a crop model's backbone output (:class:`CropRoIPool` crops it).
IMAGE = "image"
#: Keys of a backbone's output that are not pyramid levels (the RPN skips them).
NOT_LEVELS = (SEMANTIC, IMAGE)
#: Largest RoIAlign size of the semantic feature (the stride-32 map of a 448-px input is 14 cells high).
MAX_SEMANTIC = 14
#: Crop sizes a crop model may use (px): MobileNetV2 needs 32 for one stride-32 cell.
MIN_CROP, MAX_CROP = 32, 224


def spread_first(boxes: torch.Tensor, scores: torch.Tensor, iou: float, top: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``boxes`` (sorted by ``scores``, best first) reordered so that the first ``top`` are the best
    that a greedy NMS at ``iou`` keeps, the rest following in their own order."""
    if iou >= 1.0 or top <= 0 or len(boxes) <= 1:
        return boxes, scores
    first = nms(boxes, scores, float(iou))[:top]
    rest = torch.ones(len(boxes), dtype=torch.bool, device=boxes.device)
    rest[first] = False
    order = torch.cat([first, torch.where(rest)[0]])
    return boxes[order], scores[order]


class PyramidRPN(RegionProposalNetwork):
    """torchvision's RPN over the pyramid levels only (the semantic map and the image are not anchor levels).

    ``spread_iou`` < 1 (a crop model's ``crop_nms``): each image's proposals are reordered so that its
    first ``spread_top`` (the rows :class:`CropRoIPool` crops, whoever reads the proposals: the robot,
    the fine-tuning and calibration caches, the evaluation) are spread by an NMS at that IoU instead
    of crowding the best-scored objects. The set of proposals is the same, so base detections are too.
    """

    spread_iou: float = 1.0
    spread_top: int = 0

    def forward(self, images, features, targets=None):
        return super().forward(images, OrderedDict((k, v) for k, v in features.items() if k not in NOT_LEVELS), targets)

    def filter_proposals(self, proposals, objectness, image_shapes, num_anchors_per_level):
        boxes, scores = super().filter_proposals(proposals, objectness, image_shapes, num_anchors_per_level)
        if self.spread_iou < 1.0 and self.spread_top > 0:
            pairs = [spread_first(b, s, self.spread_iou, self.spread_top) for b, s in zip(boxes, scores)]
            boxes, scores = [b for b, _ in pairs], [s for _, s in pairs]
        return boxes, scores


class SemanticRoIPool(nn.Module):
    """The pyramid's RoIAlign, plus each RoI's ImageNet feature: ``(pooled levels, (N, 1280))``.

    The semantic feature is the RoI's ``size x size`` RoIAlign of the 1280-channel map, averaged:
    ImageNet's global-average-pooled embedding restricted to the box. No parameters.
    """

    def __init__(self, levels: MultiScaleRoIAlign, size: int, stride: int = 32):
        super().__init__()
        self.levels, self.size, self.stride = levels, int(size), int(stride)

    def forward(self, features, proposals, image_shapes):
        pooled = self.levels(features, proposals, image_shapes)
        sem = fast_roi_align(features[SEMANTIC], proposals, self.size, 1.0 / self.stride, sampling_ratio=2, aligned=True)
        return pooled, sem.mean((2, 3))


class CropRoIPool(nn.Module):
    """The pyramid's RoIAlign, plus each RoI's ImageNet feature taken from a crop of the input.

    The first ``top`` RoIs of each image (the RPN's best: its proposals come sorted by objectness),
    or the rows ``crop_rows`` names, are cut out of the normalised input with ``context`` of their
    size added on each side, resampled to ``size x size`` (RoIAlign on the image itself, bilinear)
    and embedded by every block of the frozen ImageNet MobileNetV2 ``features``, average-pooled:
    the 1280-d embedding of the object on its own, which ranks new classes 2-3x better than the
    same features read off the whole frame (bench/probe_crop_reembed/). The other RoIs get zeros
    there, so a new class is scored on them by the box head's part alone; base and background rows
    are zero on this part, so they score exactly as without it. ``wanted = False`` (no row reads
    the part: :func:`sync_crop_need`) skips the crops and returns zeros, unless ``crop_rows`` names
    rows (the fine-tuning and eval caches always crop). No parameters.

    ``guide`` > 0 (``DetectorConfig.crop_guide``): which rows are cropped depends on the box head's
    output and the last layer, so the crops wait for them: the pool returns a :class:`PendingCrops`
    that :class:`SemanticBoxHead` resolves (:func:`guided_crop_rows`).
    """

    def __init__(self, levels: MultiScaleRoIAlign, features: nn.Sequential, size: int, top: int, context: float,
                 guide: int = 0):
        super().__init__()
        self.levels, self.size, self.top, self.context = levels, int(size), int(top), float(context)
        self.guide = int(guide)
        self.wanted = True
        self._features = [features]  # a plain list: the backbone owns these weights (no second state key)
        self._heads: list = []       # [the model's RoIHeads]: a guided pool reads the current last layer

    def rows(self, n: int) -> torch.Tensor:
        """The first ``top`` of an image's ``n`` proposals (the RPN orders them: best first, or spread by
        ``crop_nms``): the rows an unguided pool crops, and the ones every training image is cropped at."""
        return torch.arange(min(self.top, int(n)))

    def crop_boxes(self, boxes: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """``boxes`` grown by the context on each side, clipped to the image (before padding)."""
        h, w = image_size
        wh = (boxes[:, 2:] - boxes[:, :2]).clamp_min(1.0) * self.context
        out = torch.cat([boxes[:, :2] - wh, boxes[:, 2:] + wh], 1)
        out[:, 0::2] = out[:, 0::2].clamp(0, w)
        out[:, 1::2] = out[:, 1::2].clamp(0, h)
        out[:, 2:] = torch.maximum(out[:, 2:], out[:, :2] + 1.0)
        return out

    def embed(self, image: torch.Tensor, boxes: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        """(N, 1280) embeddings of ``boxes`` (the input's pixels) of one normalised image (1, 3, H, W)."""
        from torchvision.ops import roi_align

        if not len(boxes):
            return image.new_zeros(0, self._features[0][-1][0].out_channels)
        crops = roi_align(image, [self.crop_boxes(boxes.to(image.dtype), image_size)], self.size, 1.0, 2, True)
        return self._features[0](crops.contiguous(memory_format=torch.channels_last)).mean((2, 3))

    def crop_rows(self, features, proposals, image_sizes, rows: Sequence[torch.Tensor],
                  like: torch.Tensor) -> torch.Tensor:
        """The part for every RoI (dtype and device of ``like``): the embeddings of ``rows[b]`` of image
        ``b``, zeros elsewhere."""
        dim = self._features[0][-1][0].out_channels
        sem = like.new_zeros(sum(len(p) for p in proposals), dim)
        image, start = features[IMAGE], 0
        for b, (boxes, size) in enumerate(zip(proposals, image_sizes)):
            r = torch.as_tensor(rows[b], dtype=torch.long)
            if len(r):
                sem[start + r] = self.embed(image[b:b + 1], boxes[r], size).to(sem.dtype)
            start += len(boxes)
        return sem

    def forward(self, features, proposals, image_sizes, crop_rows=None):
        pooled = self.levels(features, proposals, image_sizes)
        if crop_rows is not None:  # rows named explicitly (the caches) are always cropped
            return pooled, self.crop_rows(features, proposals, image_sizes, crop_rows, pooled)
        if not self.wanted:
            dim = self._features[0][-1][0].out_channels
            return pooled, pooled.new_zeros(sum(len(p) for p in proposals), dim)
        if self.guide and self._heads:
            return pooled, PendingCrops(self, features, proposals, image_sizes, pooled)
        return pooled, self.crop_rows(features, proposals, image_sizes, [self.rows(len(p)) for p in proposals], pooled)


class PendingCrops:
    """A guided :class:`CropRoIPool`'s crops of one batch, made once the box head's output is known."""

    def __init__(self, pool: CropRoIPool, features, proposals, image_sizes, like: torch.Tensor):
        self.pool, self.features, self.proposals, self.image_sizes = pool, features, proposals, image_sizes
        self.like = like

    def __call__(self, head_part: torch.Tensor) -> torch.Tensor:
        pool, predictor = self.pool, self.pool._heads[0].box_predictor
        rows, start, slots = [], 0, crop_slots(predictor)
        for boxes in self.proposals:
            rows.append(guided_crop_rows(predictor, head_part[start:start + len(boxes)], pool.top, pool.guide, slots))
            start += len(boxes)
        return pool.crop_rows(self.features, self.proposals, self.image_sizes, rows, self.like)


def crop_slots(predictor: "CosineBoxPredictor") -> torch.Tensor:
    """The used slots whose rows read the ImageNet part: the taught classes (base and background rows are
    zero there)."""
    if not predictor.split:
        return torch.zeros(0, dtype=torch.long)
    reads = (predictor.cls_weight.detach()[:, predictor.split:] != 0).any(1) & predictor.active
    return torch.where(reads)[0]


@torch.no_grad()
def guided_crop_rows(predictor: "CosineBoxPredictor", head_part: torch.Tensor, top: int, guide: int,
                     slots: torch.Tensor | None = None) -> torch.Tensor:
    """Which of an image's proposals a guided crop model crops, from the box head's output ``head_part``
    (P, split) of each: the RPN's first ``top - guide``, then the ``guide`` others that the taught classes
    score highest on the box head's part alone (the softmax the detector takes, the best taught class).

    The RPN ranks by base-class objectness, so its best proposals miss most objects of a new class
    (the tuned model's best 30 reach a third of them); the taught rows' box-head part knows the class
    a little, enough to say where its ImageNet part should be read (bench/crop_guide/). Without a
    taught class: the RPN's first ``top``. ``slots``: :func:`crop_slots` of ``predictor`` where the caller
    has them."""
    n, top = len(head_part), int(top)
    slots = crop_slots(predictor) if slots is None else slots
    if not guide or not len(slots) or n <= top:
        return torch.arange(min(top, n))
    first = max(0, top - int(guide))
    score = predictor.head_part_logits(head_part).softmax(1)[:, slots].amax(1)
    score[:first] = float("-inf")
    best = score.topk(top - first).indices
    return torch.cat([torch.arange(first), best.sort().values])


def robot_view(model: FasterRCNN):
    """For a guided crop model (``crop_guide``): ``view(predictor, rows) -> rows``, the last layer's input
    of one photo cropped at every proposal (:func:`cached_crop_rows`) as the robot's detector would have
    it with ``predictor``: the ImageNet part zeroed on the rows it would not crop. None otherwise (the
    caches crop what the robot crops)."""
    pool = model.roi_heads.box_roi_pool
    if not (isinstance(pool, CropRoIPool) and pool.guide):
        return None
    top, guide = pool.top, pool.guide

    def view(predictor: "CosineBoxPredictor", rows: torch.Tensor) -> torch.Tensor:
        keep = torch.zeros(len(rows), dtype=torch.bool)
        slots = crop_slots(predictor)
        if len(slots):  # no taught class: the robot crops nothing (sync_crop_need)
            keep[guided_crop_rows(predictor, rows[:, :predictor.split], top, guide, slots)] = True
        out = rows.clone()
        out[~keep, predictor.split:] = 0
        return out

    return view


def cached_crop_rows(model: FasterRCNN, n: int) -> torch.Tensor:
    """The rows a cache of what the robot's detector sees crops among an image's ``n`` proposals (the
    eval and calibration caches): those the robot crops, or every row for a guided model, whose crops
    depend on the last layer (:func:`robot_view` then picks them per head)."""
    pool = model.roi_heads.box_roi_pool
    if isinstance(pool, CropRoIPool) and pool.guide:
        return torch.arange(int(n))
    return robot_crop_rows(model, n)


def robot_crop_rows(model: FasterRCNN, n: int) -> torch.Tensor:
    """The rows of an image's ``n`` proposals that the robot's detector crops (none: not a crop model); a
    guided model's first ``crop_top``, what a training image is cropped at (its crops at the other rows
    depend on a last layer that does not exist yet when the image is cached)."""
    pool = model.roi_heads.box_roi_pool
    return pool.rows(n) if isinstance(pool, CropRoIPool) else torch.arange(0)


def sync_crop_need(model: FasterRCNN) -> bool:
    """A crop model embeds crops only while some used row of its last layer reads them (a taught
    class); returns whether it does. Call after the last layer changes (the robot: after a head)."""
    pool = model.roi_heads.box_roi_pool
    if not isinstance(pool, CropRoIPool):
        return False
    pred = last_layer(model)
    with torch.no_grad():
        pool.wanted = bool((pred.cls_weight[pred.active][:, pred.split:] != 0).any())
    return pool.wanted


class SemanticBoxHead(TwoMLPHead):
    """The trained box head's 512-d output with the RoI's semantic feature appended (same keys as
    :class:`TwoMLPHead`, so a pyramid model's weights load into it unchanged)."""

    def forward(self, x):
        pooled, sem = x
        head = super().forward(pooled)
        if isinstance(sem, PendingCrops):  # a guided crop model: the crops follow from the head's output
            sem = sem(head)
        return torch.cat([head, sem], 1)


def feature_maps(model: FasterRCNN, x: torch.Tensor) -> dict[str, torch.Tensor]:
    """The backbone's maps by level name, for one neck or the other (``{"0": map}`` for one map)."""
    out = model.backbone(x)
    return out if isinstance(out, dict) else {"0": out}


class ReducedBackbone(nn.Module):
    """ImageNet MobileNetV2 features (1280 ch, + 96 with the skip) + 1x1 conv to ``out_channels``."""

    def __init__(self, features: nn.Module, out_channels: int = 256):
        super().__init__()
        self.features = features
        self.reduce = nn.Sequential(nn.Conv2d(feature_channels(features), out_channels, 1), nn.ReLU(inplace=True))
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.reduce(self.features(x))


@torch.no_grad()
def set_pca_reduction(reduce: nn.Sequential, cubes: Sequence[torch.Tensor], max_vectors: int = 200_000) -> float:
    """Make the 1x1 reduction a fixed, whitened PCA of the frozen ImageNet features.

    ``cubes``: feature cubes (1280, H, W) of training images. Half the output channels are the top
    principal components and half their negatives, so the ReLU after the conv keeps all of them
    (``x = relu(x) - relu(-x)``). Nothing below RoIAlign is then trained, so base training never
    runs RoIAlign's (single-threaded, slow) backward, and the box head sees what varies most in
    the features rather than a map shaped by the RPN's objectness alone. Returns the fraction of
    the features' variance kept.
    """
    conv = reduce[0]
    k = conv.out_channels // 2
    step = max(1, sum(c[0].numel() for c in cubes) // max_vectors)
    x = torch.cat([c.float().flatten(1).t() for c in cubes])[::step].double()
    mean = x.mean(0)
    cov = (x - mean).t() @ (x - mean) / max(1, len(x) - 1)
    lam, vec = torch.linalg.eigh(cov)                     # ascending
    lam, vec = lam.flip(0).clamp_min(1e-8), vec.flip(1)
    p = vec[:, :k].t() / lam[:k].sqrt()[:, None]           # whitened: unit variance per component
    w = torch.cat([p, -p])
    conv.weight.copy_(w[:, :, None, None].to(conv.weight))
    conv.bias.copy_((-(w @ mean)).to(conv.bias))
    return float(lam[:k].sum() / lam.sum())


class CosineBoxPredictor(nn.Module):
    """TFA's last layer: ``scale * cos(x, w_c)`` for every slot + class-specific box deltas.

    ``slot_names[i]`` names slot ``i`` (``""`` = unused); ``active`` masks the used slots.

    ``split`` > 0 (semantic models): ``x`` is the box head's ``split`` features followed by the RoI's
    ImageNet feature. Each part is L2-normalised on its own before the cosine (so neither swamps the
    other), and the box deltas read the box head's part only. A row that is zero on the ImageNet
    part scores exactly as it would without it: the base rows of a converted model
    (:func:`add_semantic`) keep the pyramid model's detections.
    """

    def __init__(self, in_features: int, class_names: Sequence[str], novel_capacity: int = 10,
                 scale: float = 20.0, split: int = 0):
        super().__init__()
        n = 1 + len(class_names) + int(novel_capacity)
        self.in_features = int(in_features)
        if not 0 <= int(split) < self.in_features:
            raise ValueError(f"split must be in 0..{self.in_features - 1}, got {split}")
        self.split = int(split)
        self.scale = float(scale)
        self.cls_weight = nn.Parameter(torch.randn(n, in_features) * 0.01)
        self.bbox_pred = nn.Linear(self.reg_features, n * 4)
        nn.init.normal_(self.bbox_pred.weight, std=0.001)
        nn.init.zeros_(self.bbox_pred.bias)
        self.slot_names: list[str] = [BACKGROUND, *class_names] + [""] * int(novel_capacity)
        self.register_buffer("active", torch.tensor([bool(s) for s in self.slot_names]))
        # a taught class's score threshold, calibrated at the base (shared.detection.calibrate) and
        # sent with the head; a class without one is boxed at the detector's own threshold. Not
        # state: the checkpoint and the model id do not carry it.
        self.score_thresholds: dict[str, float] = {}

    @property
    def num_slots(self) -> int:
        return len(self.slot_names)

    @property
    def class_names(self) -> list[str]:
        """Used class names in slot order (background excluded)."""
        return [s for s in self.slot_names[1:] if s]

    def slot_of(self, name: str) -> int | None:
        return self.slot_names.index(name) if name in self.slot_names else None

    def free_slots(self) -> int:
        return sum(1 for s in self.slot_names if not s)

    def add_class(self, name: str, weight: torch.Tensor | None = None, copy_regression: bool = True) -> int:
        """Put class ``name`` into the first unused slot (growing if none is free); return the slot.

        ``weight``: its cosine weight (imprinting); None keeps the slot's random init (TFA).
        ``copy_regression``: start its box regression from the mean of the used classes' (else
        small random, as TFA).
        """
        if not name or name == BACKGROUND:
            raise ValueError(f"bad class name {name!r}")
        if name in self.slot_names:
            return self.slot_names.index(name)
        if self.free_slots() == 0:
            self.grow(max(1, self.num_slots - 1 - len(self.class_names) or 10))
        slot = self.slot_names.index("")
        self.slot_names[slot] = name
        with torch.no_grad():
            self.active[slot] = True
            if weight is not None:
                self.cls_weight[slot] = weight.to(self.cls_weight)
            # class-specific regression of a new class starts from the mean of the used classes
            used = [i for i, s in enumerate(self.slot_names) if s and i not in (0, slot)]
            w = self.bbox_pred.weight.view(self.num_slots, 4, -1)
            b = self.bbox_pred.bias.view(self.num_slots, 4)
            if used and copy_regression:
                w[slot] = w[used].mean(0)
                b[slot] = b[used].mean(0)
            else:
                w[slot] = torch.randn_like(w[slot]) * 0.001
                b[slot] = 0.0
        return slot

    def remove_class(self, name: str) -> int:
        """Free ``name``'s slot (its rows back to a random init); returns the slot. For evaluation:
        a class the base model was trained on, learned again from a few shots like a new one."""
        slot = self.slot_of(name)
        if slot is None or slot == 0:
            raise ValueError(f"no class {name!r} to remove")
        with torch.no_grad():
            self.slot_names[slot] = ""
            self.active[slot] = False
            self.cls_weight[slot].normal_(0, 0.01)
            self.bbox_pred.weight.view(self.num_slots, 4, -1)[slot].normal_(0, 0.001)
            self.bbox_pred.bias.view(self.num_slots, 4)[slot].zero_()
        return slot

    def grow(self, extra: int = 10) -> None:
        """Add ``extra`` unused slots (the paper's capacity was fixed; ours is not)."""
        extra = int(extra)
        if extra <= 0:
            return
        d, r = self.in_features, self.reg_features
        with torch.no_grad():
            w = torch.cat([self.cls_weight.data, torch.randn(extra, d) * 0.01])
            bw = torch.cat([self.bbox_pred.weight.data, torch.zeros(extra * 4, r)])
            bb = torch.cat([self.bbox_pred.bias.data, torch.zeros(extra * 4)])
        self.cls_weight = nn.Parameter(w)
        self.bbox_pred = nn.Linear(r, w.shape[0] * 4)
        self.bbox_pred.weight = nn.Parameter(bw)
        self.bbox_pred.bias = nn.Parameter(bb)
        self.slot_names += [""] * extra
        self.active = torch.cat([self.active, torch.zeros(extra, dtype=torch.bool)])

    @property
    def reg_features(self) -> int:
        """Input width of the box regression (the box head's part of ``x``)."""
        return self.split or self.in_features

    def head_part_logits(self, head_part: torch.Tensor) -> torch.Tensor:
        """The logits of features whose ImageNet part is zero, from their box-head part (P, split) alone:
        what ``forward`` gives such rows, without building them."""
        cos = F.normalize(head_part.flatten(1).float(), dim=1) @ F.normalize(self.cls_weight, dim=1)[:, :self.split].t()
        return (self.scale * cos).masked_fill(~self.active, UNUSED_LOGIT)

    def normalized(self, x: torch.Tensor) -> torch.Tensor:
        """What the cosine sees of ``x``: unit length, or each part unit length with ``split``."""
        x = x.flatten(1)
        if not self.split:
            return F.normalize(x.float(), dim=1)
        # one copy, each part divided by its own norm in place (fine-tuning runs this every step)
        out = x.to(torch.float32, copy=True)
        for part in (out[:, :self.split], out[:, self.split:]):
            part.div_(part.norm(dim=1, keepdim=True).clamp_min(1e-12))
        return out

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.flatten(1)  # fp16 (the fine-tuning cache) or fp32: converted once, here
        cos = self.normalized(x) @ F.normalize(self.cls_weight, dim=1).t()
        logits = (self.scale * cos).masked_fill(~self.active, UNUSED_LOGIT)
        return logits, self.bbox_pred(x[:, :self.reg_features].to(self.bbox_pred.weight.dtype))


def imagenet_rgb_tensor(bgr: np.ndarray) -> torch.Tensor:
    """BGR uint8 (H, W, 3) -> RGB float (3, H, W) in [0, 1]; the model's transform normalises."""
    if not isinstance(bgr, np.ndarray) or bgr.dtype != np.uint8 or bgr.ndim != 3:
        raise ValueError("expected a BGR uint8 image (H, W, 3)")
    return torch.from_numpy(np.ascontiguousarray(bgr[:, :, ::-1].transpose(2, 0, 1))).float().div_(255.0)


def build_detector(class_names: Sequence[str], novel_capacity: int = 10, config: DetectorConfig | None = None,
                   backbone_weights: str | nn.Module | None = "local", imagenet: nn.Module | None = None) -> FasterRCNN:
    """Assemble the detector from its parts. ``backbone_weights=None`` -> random features (tests).

    ``imagenet``: the untouched ImageNet blocks a crop model embeds its crops with, where the
    backbone's own blocks were tuned (:func:`keep_imagenet`); default: the backbone's features.
    """
    cfg = config or DetectorConfig()
    if isinstance(backbone_weights, nn.Module):
        features = backbone_weights
    elif backbone_weights is None:
        from torchvision.models import mobilenet_v2
        features = mobilenet_v2(weights=None).features
    else:
        features = load_imagenet_features(backbone_weights)
    if isinstance(features, SkipFeatures):  # another model's features: re-tap below
        plain = nn.Sequential(*features.children())
        plain.dilated_stride16 = features.dilated_stride16
        features = plain
    if cfg.neck == "fpn":
        return _build_fpn_detector(class_names, novel_capacity, cfg, features, imagenet)
    if cfg.neck != "single":
        raise ValueError(f"neck must be 'single' or 'fpn', got {cfg.neck!r}")
    if cfg.semantic:
        raise ValueError("semantic features need neck 'fpn' (they are read from its stride-32 tap)")
    if cfg.backbone_stride == 16:
        features = dilate_last_stage(features)
    elif cfg.backbone_stride != 32:
        raise ValueError(f"backbone_stride must be 16 or 32, got {cfg.backbone_stride}")
    if cfg.skip_block:
        if cfg.backbone_stride != 16:
            raise ValueError("skip_block needs backbone_stride 16 (block 13 and the dilated last stage share it)")
        if not 1 <= cfg.skip_block < len(features):
            raise ValueError(f"skip_block must be in 1..{len(features) - 1}, got {cfg.skip_block}")
        features = SkipFeatures(features, cfg.skip_block)
    backbone = ReducedBackbone(features, cfg.reduced_channels)
    anchors = AnchorGenerator(sizes=(tuple(cfg.anchor_sizes),), aspect_ratios=(tuple(cfg.aspect_ratios),))
    roi_pool = MultiScaleRoIAlign(featmap_names=["0"], output_size=cfg.roi_output_size, sampling_ratio=2)
    box_head = TwoMLPHead(cfg.reduced_channels * cfg.roi_output_size ** 2, cfg.representation_size)
    predictor = CosineBoxPredictor(cfg.representation_size, class_names, novel_capacity, cfg.cosine_scale)
    return _assemble(backbone, anchors, roi_pool, box_head, predictor, cfg)


def _assemble(backbone: nn.Module, anchors: AnchorGenerator, roi_pool: MultiScaleRoIAlign, box_head: nn.Module,
              predictor: CosineBoxPredictor, cfg: DetectorConfig) -> FasterRCNN:
    """torchvision's FasterRCNN from our parts, with the config's proposal counts and input transform."""
    model = FasterRCNN(
        backbone, num_classes=None, rpn_anchor_generator=anchors, box_roi_pool=roi_pool, box_head=box_head,
        box_predictor=predictor, min_size=cfg.input_size, max_size=cfg.max_size or cfg.input_size,
        rpn_pre_nms_top_n_train=cfg.rpn_pre_nms_train, rpn_post_nms_top_n_train=cfg.rpn_post_nms_train,
        rpn_pre_nms_top_n_test=cfg.rpn_pre_nms_test, rpn_post_nms_top_n_test=cfg.rpn_post_nms_test,
        box_score_thresh=cfg.box_score_thresh, box_detections_per_img=cfg.box_detections_per_img,
        box_batch_size_per_image=cfg.box_batch_size_per_image)
    if cfg.max_size:  # short side input_size, long side at most max_size, padded to a multiple of 32
        if cfg.max_size < cfg.input_size:
            raise ValueError(f"max_size {cfg.max_size} is below input_size {cfg.input_size}")
        model.transform = GeneralizedRCNNTransform(cfg.input_size, cfg.max_size, IMAGENET_MEAN, IMAGENET_STD)
    else:  # square input of input_size x input_size (boxes are mapped back per axis by postprocess)
        model.transform = GeneralizedRCNNTransform(cfg.input_size, cfg.input_size, IMAGENET_MEAN, IMAGENET_STD,
                                                   fixed_size=(cfg.input_size, cfg.input_size))
    model.config = cfg
    return model


def _build_fpn_detector(class_names: Sequence[str], novel_capacity: int, cfg: DetectorConfig,
                        features: nn.Sequential, imagenet: nn.Sequential | None = None) -> FasterRCNN:
    """The multi-scale detector: :class:`FPNBackbone`, one anchor size per pyramid level."""
    if cfg.backbone_stride != 32 or cfg.skip_block:
        raise ValueError("neck 'fpn' reads strides 8/16/32 itself: it needs backbone_stride 32 and skip_block 0")
    if getattr(features, "dilated_stride16", False):
        raise ValueError("neck 'fpn' needs undilated MobileNetV2 features")
    levels = len(FPN_TAPS) + 1  # + the max-pooled level above stride 32
    if len(cfg.anchor_sizes) != levels:
        raise ValueError(f"neck 'fpn' takes one anchor size per level: {levels} sizes, got {list(cfg.anchor_sizes)}")
    if not 0 <= cfg.semantic <= MAX_SEMANTIC:
        raise ValueError(f"semantic must be 0 (off) or a RoIAlign size 1..{MAX_SEMANTIC}, got {cfg.semantic}")
    if cfg.crop and not (cfg.semantic and MIN_CROP <= cfg.crop <= MAX_CROP and cfg.crop_top >= 1
                         and 0 <= cfg.crop_context <= 1 and 0 < cfg.crop_nms <= 1
                         and 0 <= cfg.crop_guide <= cfg.crop_top):
        raise ValueError(f"crop needs semantic features, a crop size {MIN_CROP}..{MAX_CROP} px, crop_top >= 1, "
                         f"crop_context in [0, 1] and crop_guide in 0..crop_top (got crop {cfg.crop}, "
                         f"crop_top {cfg.crop_top}, crop_context {cfg.crop_context}, crop_nms {cfg.crop_nms}, "
                         f"crop_guide {cfg.crop_guide}, semantic {cfg.semantic})")
    if cfg.crop_guide and not cfg.crop:
        raise ValueError(f"crop_guide {cfg.crop_guide} needs a crop model (crop > 0)")
    backbone = FPNBackbone(features, cfg.fpn_channels, semantic=bool(cfg.semantic), crop=bool(cfg.crop))
    anchors = AnchorGenerator(sizes=tuple((s,) for s in cfg.anchor_sizes),
                              aspect_ratios=(tuple(cfg.aspect_ratios),) * levels)
    roi_pool = PyramidRoIAlign(featmap_names=list(FPN_TAPS.values()), output_size=cfg.roi_output_size,
                               sampling_ratio=2)  # torchvision's pooler, its op 3x faster (roialign.py)
    rep = cfg.representation_size
    head_cls = SemanticBoxHead if cfg.semantic else TwoMLPHead
    box_head = head_cls(cfg.fpn_channels * cfg.roi_output_size ** 2, rep)
    sem = features[len(features) - 1][0].out_channels if cfg.semantic else 0  # 1280: ImageNet's last conv
    predictor = CosineBoxPredictor(rep + sem, class_names, novel_capacity, cfg.cosine_scale, split=rep if sem else 0)
    model = _assemble(backbone, anchors, roi_pool, box_head, predictor, cfg)
    model.rpn.__class__ = PyramidRPN  # same parameters and keys; it skips the semantic map
    if cfg.crop:  # FasterRCNN accepts only a MultiScaleRoIAlign as the pool, so it is wrapped afterwards
        model.rpn.spread_iou, model.rpn.spread_top = float(cfg.crop_nms), int(cfg.crop_top)
        model.roi_heads.box_roi_pool = CropRoIPool(roi_pool, imagenet if imagenet is not None else features,
                                                   cfg.crop, cfg.crop_top, cfg.crop_context, cfg.crop_guide)
        model.roi_heads.box_roi_pool._heads = [model.roi_heads]
    elif cfg.semantic:
        model.roi_heads.box_roi_pool = SemanticRoIPool(roi_pool, cfg.semantic)
    if imagenet is not None and imagenet is not features:
        model._imagenet = [imagenet]
    return model


def imagenet_features(model: FasterRCNN) -> nn.Sequential:
    """The ImageNet MobileNetV2 blocks as ImageNet trained them: what a crop model embeds its crops
    with. The backbone's own features, unless base training tuned some of them (``tuned_from``):
    then the frozen copy :func:`keep_imagenet` kept beside them."""
    kept = getattr(model, "_imagenet", None)
    return kept[0] if kept else model.backbone.features


def keep_imagenet(model: FasterRCNN) -> nn.Sequential:
    """Keep a frozen copy of the backbone's (still ImageNet) features for the crops, before blocks
    of the backbone change (base training tunes them, or a checkpoint's tuned blocks are loaded).

    The new classes are learnt from the crops' ImageNet embedding, which base training must not
    erase (docs/detector.md); the frame's pyramid reads the tuned blocks. The copy is a plain
    attribute, not a submodule: the checkpoint and the model id do not hold it (setup fetches it).
    """
    kept = copy.deepcopy(model.backbone.features).eval()
    for p in kept.parameters():
        p.requires_grad_(False)
    model._imagenet = [kept]
    pool = model.roi_heads.box_roi_pool
    if isinstance(pool, CropRoIPool):
        pool._features = [kept]
    return kept


def add_semantic(model: FasterRCNN, size: int = 1) -> FasterRCNN:
    """A pyramid model whose last layer also sees each RoI's ImageNet feature (``DetectorConfig.semantic``).

    Everything trained is kept; the last layer gets zero weights on the new part, so the base
    classes and the background score exactly as before, and only the classes fine-tuned or
    imprinted later use it. The new part needs no training: it is ImageNet's (docs/detector.md,
    "Novel classes that keep what ImageNet knows"). The model id changes (the config does).
    """
    from dataclasses import replace

    cfg = model.config
    if cfg.neck != "fpn":
        raise ValueError("add_semantic needs a pyramid model (neck 'fpn')")
    if cfg.semantic:
        raise ValueError(f"the model already has semantic features (size {cfg.semantic})")
    old = last_layer(model)
    new = build_detector([], novel_capacity=0, config=replace(cfg, semantic=int(size)),
                         backbone_weights=model.backbone.features, imagenet=imagenet_features(model))
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("roi_heads.box_predictor.")}
    missing, unexpected = new.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("roi_heads.box_predictor.")]
    if missing or unexpected:  # cannot happen for a pyramid model: the semantic parts have no parameters
        raise ValueError(f"add_semantic: the models do not match (missing {missing[:3]}, unexpected {unexpected[:3]})")
    pred = CosineBoxPredictor(last_layer(new).in_features, [], novel_capacity=old.num_slots - 1, scale=old.scale,
                              split=old.in_features)
    with torch.no_grad():
        # zero on the new part: the used rows score as before; an unused row keeps its random init
        # on the box head's part (TFA's init of a new class) and learns the new part from zero
        pred.cls_weight.zero_()
        pred.cls_weight[:, :old.in_features] = old.cls_weight
        pred.bbox_pred.weight.copy_(old.bbox_pred.weight)
        pred.bbox_pred.bias.copy_(old.bbox_pred.bias)
    pred.active = old.active.clone()
    pred.slot_names = list(old.slot_names)
    new.roi_heads.box_predictor = pred
    new.tuned_from = int(getattr(model, "tuned_from", 0))
    new.meta = dict(getattr(model, "meta", {}))
    return new.train(model.training)


def add_crop(model: FasterRCNN, size: int = 96, top: int = 30, context: float = 0.1) -> FasterRCNN:
    """A semantic model whose ImageNet part is read from crops of the input (``DetectorConfig.crop``).

    The same trained weights and last layer (its base and background rows are zero on that part,
    so they score as before); only where the part comes from changes, and so the model id. A head
    trained on the model before does not apply to it: its new classes read the other feature.
    """
    from dataclasses import replace

    cfg = model.config
    if not cfg.semantic:
        raise ValueError("add_crop needs a model with semantic features (train-base --semantic, add_semantic)")
    if cfg.crop:
        raise ValueError(f"the model already reads crops (size {cfg.crop})")
    return _rebuilt(model, replace(cfg, crop=int(size), crop_top=int(top), crop_context=float(context)))


def _rebuilt(model: FasterRCNN, config: DetectorConfig) -> FasterRCNN:
    """``model`` built again with ``config``, which adds no parameters: the same weights and last layer."""
    new = build_detector([], novel_capacity=0, config=config, backbone_weights=model.backbone.features,
                         imagenet=imagenet_features(model))
    new.roi_heads.box_predictor = copy.deepcopy(last_layer(model))  # the same last layer, slots and all
    new.load_state_dict(model.state_dict())  # the same keys and shapes
    new.tuned_from = int(getattr(model, "tuned_from", 0))
    new.meta = dict(getattr(model, "meta", {}))
    return new.train(model.training)


def spread_crops(model: FasterRCNN, iou: float = 0.5) -> FasterRCNN:
    """A crop model that crops the best proposals an NMS at ``iou`` keeps (``DetectorConfig.crop_nms``)
    instead of the best ``crop_top``: more objects of a frame get the ImageNet part at the same cost
    (bench/proposals_crop_rows/). The same weights and last layer, so the same base detections; the
    model id changes (a head tuned on the model before was tuned on other crops)."""
    from dataclasses import replace

    cfg = model.config
    if not cfg.crop:
        raise ValueError("spread_crops needs a model that reads crops (add_crop)")
    if not 0 < float(iou) <= 1:
        raise ValueError(f"the NMS IoU must be in (0, 1], got {iou!r}")
    return _rebuilt(model, replace(cfg, crop_nms=float(iou)))


def guide_crops(model: FasterRCNN, guide: int) -> FasterRCNN:
    """A crop model that crops, of its ``crop_top`` rows, the ``guide`` proposals its taught classes score
    highest on the box head's part instead of the RPN's next best (``DetectorConfig.crop_guide``,
    :func:`guided_crop_rows`). The same weights and last layer, so the same base detections and the same
    crop count; the model id changes (a head tuned on the model before was calibrated on other crops)."""
    from dataclasses import replace

    cfg = model.config
    if not cfg.crop:
        raise ValueError("guide_crops needs a model that reads crops (add_crop)")
    if not 0 <= int(guide) <= cfg.crop_top:
        raise ValueError(f"the guided crops must be in 0..crop_top ({cfg.crop_top}), got {guide!r}")
    return _rebuilt(model, replace(cfg, crop_guide=int(guide)))


def last_layer(model: FasterRCNN) -> CosineBoxPredictor:
    return model.roi_heads.box_predictor


def freeze_all_but_last_layer(model: FasterRCNN) -> None:
    """Fine-tuning: backbone, RPN and box head frozen; only the cosine last layer trains."""
    for p in model.parameters():
        p.requires_grad_(False)
    for p in last_layer(model).parameters():
        p.requires_grad_(True)


def frozen_state(model: FasterRCNN) -> dict[str, torch.Tensor]:
    """Every tensor outside the last layer (what the model id hashes)."""
    return {k: v for k, v in model.state_dict().items() if not k.startswith("roi_heads.box_predictor.")}


def model_id(model: FasterRCNN) -> str:
    """sha256 (first 16 hex digits) of the config and every frozen tensor, in key order.

    A model whose BatchNorms were folded (:func:`fold_batchnorm`) keeps the id it had before.
    """
    if getattr(model, "folded_from_id", None):
        return model.folded_from_id
    h = hashlib.sha256()
    h.update(repr(sorted(model.config.to_dict().items())).encode())
    for k, v in sorted(frozen_state(model).items()):
        h.update(k.encode())
        h.update(str(tuple(v.shape)).encode())
        h.update(v.detach().to(torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def fold_batchnorm(model: FasterRCNN) -> int:
    """Fold each BatchNorm of the backbone's MobileNetV2 features into the conv before it.

    For inference only (the robot's detector): the features are frozen and their BatchNorms
    use fixed statistics, so ``conv -> BN`` is one conv with rescaled weights and a bias. The
    detections are the same up to float rounding, and a frame takes about 6 % less time on one
    CPU thread (`make bench`). The model keeps its model id, so heads still apply; it can no
    longer be trained or saved. Returns the number of BatchNorms folded.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    if getattr(model, "folded_from_id", None):
        return 0
    ident = model_id(model)
    folded = 0
    parts = [model.backbone.features]
    if imagenet_features(model) is not parts[0]:  # a tuned model's crops run the ImageNet copy
        parts.append(imagenet_features(model))
    for features in parts:
        features.eval()
        for seq in [m for m in features.modules() if isinstance(m, nn.Sequential)]:
            kids = list(seq.children())
            for i in range(len(kids) - 1):
                if isinstance(kids[i], nn.Conv2d) and isinstance(kids[i + 1], nn.BatchNorm2d):
                    seq[i] = fuse_conv_bn_eval(kids[i], kids[i + 1])
                    seq[i + 1] = nn.Identity()
                    folded += 1
        for p in features.parameters():
            p.requires_grad_(False)
    model.folded_from_id = ident
    return folded


# ---------------------------------------------------------------------------------------------
# Checkpoint: everything but the ImageNet features (fetched at setup; the blocks base training
# tuned are stored), fp16
# ---------------------------------------------------------------------------------------------
def stored_key(model: FasterRCNN, key: str) -> bool:
    """Whether the checkpoint holds tensor ``key``: everything but the ImageNet features, except
    the MobileNetV2 blocks that base training tuned (``model.tuned_from``: blocks >= it; 0 = none)."""
    if not key.startswith("backbone.features."):
        return True
    start = getattr(model, "tuned_from", 0)
    return bool(start) and int(key.split(".")[2]) >= start


def save_checkpoint(model: FasterRCNN, path: str | Path, meta: dict | None = None, dtype=torch.float16) -> Path:
    if getattr(model, "folded_from_id", None):
        raise ValueError("a model with folded BatchNorms (fold_batchnorm) is for inference only: save the original")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: (v.to(dtype) if v.is_floating_point() else v)
             for k, v in model.state_dict().items() if stored_key(model, k)}
    pred = last_layer(model)
    blob = {"format": CHECKPOINT_FORMAT, "config": model.config.to_dict(), "slot_names": list(pred.slot_names),
            "state": state, "meta": dict(meta or {}), "tuned_from": int(getattr(model, "tuned_from", 0))}
    buf = io.BytesIO()
    torch.save(blob, buf)
    tmp = path.with_name(path.name + ".partial")  # an interrupted save leaves no half-written checkpoint
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, backbone_weights: str | nn.Module | None = "local") -> FasterRCNN:
    """Base checkpoint + ImageNet features -> an eval-mode fp32 detector with ``model.meta``."""
    try:
        blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # a truncated or foreign file: torch raises several unrelated types
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    fmt = blob.get("format") if isinstance(blob, dict) else None
    if fmt != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: checkpoint format {fmt!r}, expected {CHECKPOINT_FORMAT}")
    cfg = DetectorConfig.from_dict(blob["config"])
    slots = blob["slot_names"]
    base = [s for s in slots[1:] if s]
    model = build_detector(base, novel_capacity=0, config=cfg, backbone_weights=backbone_weights)
    pred = last_layer(model)
    pred.grow(len(slots) - pred.num_slots)
    pred.slot_names = list(slots)
    state = {k: v.float() if v.is_floating_point() else v for k, v in blob["state"].items()}
    if int(blob.get("tuned_from", 0)) and cfg.neck == "fpn":
        keep_imagenet(model)  # the crops keep ImageNet's blocks; the file's tuned ones go to the pyramid
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as e:  # same names, other shapes: another architecture's weights
        raise ValueError(f"{path}: checkpoint does not fit its own config ({str(e).splitlines()[-1].strip()})") from None
    model.tuned_from = int(blob.get("tuned_from", 0))  # the ImageNet blocks >= it came from the file
    missing = [k for k in missing if stored_key(model, k)]
    if missing or unexpected:
        raise ValueError(f"{path}: checkpoint does not fit the model (missing {missing[:3]}, unexpected {unexpected[:3]})")
    model.meta = blob.get("meta", {})
    return model.eval()


# ---------------------------------------------------------------------------------------------
# Inference helpers
# ---------------------------------------------------------------------------------------------
@dataclass
class Detection:
    box: list[float]
    label: str
    score: float


def set_test_proposals(model: FasterRCNN, n: int) -> int:
    """RPN proposals per image at inference (0: keep the checkpoint's); returns the number in use.

    Only the robot's side changes: the boxes' features, and so the model id and the heads, stay the
    same. More proposals find more objects of the taught classes, whose objectness the base RPN
    never learnt, and cost time in RoIAlign and the box head's first layer (docs/detector.md).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"proposals must be a whole number >= 0 (0 = the checkpoint's), got {n!r}")
    rpn = model.rpn
    if n:
        rpn._post_nms_top_n["testing"] = n
        rpn._pre_nms_top_n["testing"] = max(model.config.rpn_pre_nms_test, 2 * n)
    return rpn._post_nms_top_n["testing"]


@torch.inference_mode()
def detect(model: FasterRCNN, bgr: np.ndarray, score_thresh: float = 0.3,
           calibrated: bool = True) -> list[Detection]:
    """Boxes in the frame's pixels, labels by slot name, scores >= ``score_thresh``, or >= the class's
    own threshold where the last layer holds one (``score_thresholds``) and ``calibrated``."""
    model.eval()
    out = model([imagenet_rgb_tensor(bgr)])[0]
    layer = last_layer(model)
    names, own = layer.slot_names, getattr(layer, "score_thresholds", {}) if calibrated else {}
    dets = []
    for b, l, s in zip(out["boxes"].tolist(), out["labels"].tolist(), out["scores"].tolist()):
        if names[l] and s >= own.get(names[l], score_thresh):
            dets.append(Detection([float(c) for c in b], names[l], float(s)))
    return dets


def read_bgr(path: str | Path) -> np.ndarray:
    img = cv2.imdecode(np.fromfile(str(path), dtype=np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return img
