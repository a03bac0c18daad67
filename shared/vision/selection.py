"""Which scores are worth a human's attention: smoothing and send thresholds (pure, no I/O)."""
from __future__ import annotations

import collections

import numpy as np


class MovingAverage:
    """Mean of the last ``window`` scores (``window=1`` passes scores through)."""

    def __init__(self, window: int = 1):
        if window < 1:
            raise ValueError(f"smoothing window must be >= 1, got {window}")
        self._values: collections.deque = collections.deque(maxlen=window)

    def __call__(self, score: float) -> float:
        self._values.append(float(score))
        return float(np.mean(self._values))


class FixedThreshold:
    """Send every frame whose score reaches ``threshold``."""

    def __init__(self, threshold: float):
        self.threshold = float(threshold)

    def __call__(self, score: float) -> bool:
        return score >= self.threshold


class AdaptiveThreshold:
    """Keep a target send ratio: send a score if it is in the top ``target_ratio`` of the window.

    The threshold is the (1 - target_ratio) quantile of the previous ``window`` scores, so it
    follows the scene: a long tunnel of similar frames lowers it, a busy stretch raises it.
    The first ``warmup`` scores are neither sent nor remembered: the memory starts random, so
    every early frame scores high and would hold the threshold up for a whole window.
    """

    def __init__(self, target_ratio: float = 0.1, window: int = 100, warmup: int = 10):
        if not 0.0 < target_ratio <= 1.0:
            raise ValueError(f"target_ratio must be in (0, 1], got {target_ratio}")
        if window < 2 or warmup < 0:
            raise ValueError("window must be >= 2 and warmup >= 0")
        self.target_ratio = float(target_ratio)
        self.warmup = int(warmup)
        self._seen = 0
        self._scores: collections.deque = collections.deque(maxlen=int(window))
        self.threshold = float("inf")

    def __call__(self, score: float) -> bool:
        self._seen += 1
        if self._seen <= self.warmup:
            return False
        if self._scores:
            self.threshold = float(np.quantile(np.asarray(self._scores), 1.0 - self.target_ratio))
        self._scores.append(float(score))
        return len(self._scores) > 1 and score >= self.threshold


def make_selector(mode: str, threshold: float, target_ratio: float, window: int, warmup: int):
    if mode == "fixed":
        return FixedThreshold(threshold)
    if mode == "adaptive":
        return AdaptiveThreshold(target_ratio, window, warmup)
    raise ValueError(f"threshold_mode must be fixed or adaptive, got {mode!r}")
