"""Frame -> interestingness: backbone features read against, then written into, the memory.

Used by the robot's filter service and by the offline ``airint eval interest``, so both score
frames identically.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from shared.vision.backbone import Backbone
from shared.vision.memory import VisualMemory
from shared.vision.selection import MovingAverage


@dataclass
class ScoredFrame:
    score: float            # smoothed interestingness, what selection looks at
    raw: float              # 1 - reading confidence of this frame alone
    features: torch.Tensor  # the (C, H, W) cube, kept for feedback


class InterestScorer:
    def __init__(self, backbone: Backbone, memory: VisualMemory, smoothing: int = 1):
        self.backbone = backbone
        self.memory = memory
        self.smooth = MovingAverage(smoothing)

    @classmethod
    def from_config(cls, cfg) -> "InterestScorer":
        b, m = cfg.backbone, cfg.memory
        backbone = Backbone(b.weights, b.input_size, b.keep_aspect, b.layer)
        c, h, w = backbone.feature_shape()
        memory = VisualMemory(m.size, c, h, w, gamma_w=m.gamma_w, gamma_v=m.gamma_v, seed=m.seed,
                              init_std=m.init_std)
        return cls(backbone, memory, cfg.filter.smoothing)

    def score(self, bgr: np.ndarray) -> ScoredFrame:
        """Read (how novel is it?) then write (remember it), as the online method does."""
        x = self.backbone.encode(bgr)
        _, confidence = self.memory.read(x)
        self.memory.write(x)
        raw = 1.0 - float(confidence)
        return ScoredFrame(self.smooth(raw), raw, x)

    def learn_uninteresting(self, features: torch.Tensor, writes: int = 1) -> None:
        """Operator feedback: write a scene into memory so similar scenes stop scoring high."""
        for _ in range(max(1, writes)):
            self.memory.write(features)

    def prefill(self, images) -> int:
        """Short-term learning: write known-uninteresting frames first; returns how many."""
        n = 0
        for img in images:
            self.memory.write(self.backbone.encode(img))
            n += 1
        return n
