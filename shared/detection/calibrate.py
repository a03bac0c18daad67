"""A score threshold per taught class, calibrated at the base on photos the fine-tuning never saw.

A larger base pool and longer fine-tuning both push a new class's scores down as a whole, its hits
with its false alarms (docs/detector.md, "A threshold per taught class"), so the one threshold the
robot applies to base and taught classes alike sits at a different point of each taught class's
curve. The trainer therefore scores a set of base photos (none of them in its pool, each with base
objects its labels explain) as the robot's detector would, the last layer's input cached once per
photo (:func:`detector_rows`: the test proposals, the crops of the rows the robot crops; a guided crop
model's at every row, the robot's picked per head by ``view``), and sets each
taught class's threshold where at most ``false_alarms`` of those photos get a box of it
(:func:`threshold_at`). The thresholds travel with the head (``HeadUpdate`` tensor ``thresholds``,
:mod:`shared.detection.headsync`) and :func:`shared.detection.model.detect` uses a class's in place
of the robot's own. Pure: no I/O.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from shared.detection.model import CosineBoxPredictor, cached_crop_rows


@torch.inference_mode()
def detector_rows(model, bgr: np.ndarray) -> torch.Tensor:
    """The last layer's input (P, D, fp16) for every proposal the robot's detector scores on ``bgr``:
    its test-time proposals, a crop model's crops for the rows the robot crops (always cropped
    here: the robot crops whenever a taught class reads the crops, which is when this is used); a
    guided crop model's at every row (``shared.detection.model.robot_view`` picks the robot's per head)."""
    from shared.detection.fewshot import box_features, frozen_forward

    fm, il, props, _ = frozen_forward(model, bgr)
    return box_features(model, fm, il, props, cached_crop_rows(model, len(props))).to(torch.float16)


@torch.inference_mode()
def photo_scores(predictor: CosineBoxPredictor, photos: Sequence[torch.Tensor], slots: Sequence[int],
                 view=None) -> torch.Tensor:
    """(photos, slots): each photo's highest score of each slot's class over its proposals, the
    softmax the detector's postprocess takes (NMS never removes a class's best box, so a photo gets
    a box of the class at threshold ``t`` when this is >= ``t``; the postprocess also drops scores
    under its 0.05 and boxes of almost no area). ``view``: :func:`shared.detection.model.robot_view`
    of a guided crop model."""
    if not photos or not slots:
        return torch.zeros(len(photos), len(slots))
    out = []
    for rows in photos:
        logits, _ = predictor(view(predictor, rows) if view else rows)
        out.append(logits.softmax(1)[:, list(slots)].amax(0) if len(rows) else torch.zeros(len(slots)))
    return torch.stack(out).float()


def threshold_at(scores: torch.Tensor, false_alarms: float, floor: float) -> float:
    """The lowest threshold (>= ``floor``, <= 1) at which at most ``false_alarms`` of the photos with
    per-photo best ``scores`` would get a box: just above the (k+1)-th highest score, k =
    floor(false_alarms x photos)."""
    s = torch.as_tensor(scores, dtype=torch.float64).flatten().sort(descending=True).values
    k = int(math.floor(float(false_alarms) * len(s) + 1e-9))
    t = float(s[k]) + 1e-4 if k < len(s) else float(floor)
    return min(1.0, max(float(floor), t))


class Calibration:
    """The calibration photos' rows and the thresholds they give (``min_images`` before any)."""

    def __init__(self, false_alarms: float = 0.05, floor: float = 0.1, min_images: int = 10, view=None):
        if not 0.0 <= false_alarms < 1.0:
            raise ValueError(f"false_alarms must be in [0, 1), got {false_alarms!r}")
        if not 0.0 <= floor <= 1.0:
            raise ValueError(f"floor must be in [0, 1], got {floor!r}")
        self.false_alarms, self.floor, self.min_images = float(false_alarms), float(floor), max(1, int(min_images))
        self.photos: list[torch.Tensor] = []
        self.view = view  # shared.detection.model.robot_view(model): a guided crop model's rows per head

    def add(self, rows: torch.Tensor) -> None:
        self.photos.append(rows)

    @property
    def ready(self) -> bool:
        return len(self.photos) >= self.min_images

    def nbytes(self) -> int:
        return sum(r.numel() * r.element_size() for r in self.photos)

    def thresholds(self, predictor: CosineBoxPredictor, classes: Sequence[str]) -> dict[str, float]:
        """``{class: threshold}`` for those of ``classes`` the predictor has; {} until ready."""
        slots = [(c, predictor.slot_of(c)) for c in classes]
        slots = [(c, s) for c, s in slots if s is not None]
        if not self.ready or not slots:
            return {}
        scores = photo_scores(predictor, self.photos, [s for _, s in slots], self.view)
        return {c: threshold_at(scores[:, j], self.false_alarms, self.floor) for j, (c, _) in enumerate(slots)}
