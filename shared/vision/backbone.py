"""The frame encoder: ImageNet MobileNetV2 features of a BGR uint8 frame.

At 320 px the output is a 320x10x10 feature cube (the last inverted-residual block, ``block17``)
or 1280x10x10 (``last``: after the final 1x1 expansion conv): the x that the visual memory
stores. ``block17`` is the default: the expansion is a per-pixel linear map of it, yet it makes
the memory's work (bound by memory bandwidth over the cached spectra) 4x larger; on the default
mission replay ``block17`` scored a similar or better AUC-OP (docs/design.md).
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from shared.vision.weights import load_imagenet_features

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def set_threads(n: int = 1) -> None:
    """One torch thread per service by default: two 2-thread processes on 2 cores run 6-14x slower."""
    torch.set_num_threads(max(1, int(n)))


def preprocess(bgr: np.ndarray, input_size: int = 320, keep_aspect: bool = False) -> torch.Tensor:
    """BGR uint8 (H, W, 3) -> normalised RGB float tensor (1, 3, h, w)."""
    if not isinstance(bgr, np.ndarray) or bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        desc = f"{bgr.dtype} {bgr.shape}" if isinstance(bgr, np.ndarray) else type(bgr).__name__
        raise ValueError(f"expected a BGR uint8 image of shape (H, W, 3), got {desc}")
    h, w = bgr.shape[:2]
    if keep_aspect:
        scale = input_size / min(h, w)
        size = (max(32, round(w * scale)), max(32, round(h * scale)))
    else:
        size = (input_size, input_size)
    img = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR)
    rgb = img[:, :, ::-1].astype(np.float32) / 255.0
    rgb = (rgb - IMAGENET_MEAN) / IMAGENET_STD
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))[None]


FEATURE_LAYERS = {"block17": (18, 320), "last": (19, 1280)}  # name -> (modules of features kept, channels)


class Backbone:
    """MobileNetV2 ``features`` in eval mode; ``encode(bgr)`` gives the (C, H, W) cube."""

    stride = 32

    def __init__(self, weights: str = "local", input_size: int = 320, keep_aspect: bool = False,
                 layer: str = "block17"):
        if layer not in FEATURE_LAYERS:
            raise ValueError(f"backbone layer must be one of {sorted(FEATURE_LAYERS)}, got {layer!r}")
        depth, self.channels = FEATURE_LAYERS[layer]
        self.input_size = int(input_size)
        self.keep_aspect = bool(keep_aspect)
        self.net = load_imagenet_features(weights)[:depth].eval()
        for p in self.net.parameters():
            p.requires_grad_(False)

    def feature_shape(self, frame_hw: tuple[int, int] | None = None) -> tuple[int, int, int]:
        """The cube shape for a frame (square input: independent of the frame)."""
        if not self.keep_aspect or frame_hw is None:
            s = -(-self.input_size // self.stride)
            return (self.channels, s, s)
        x = preprocess(np.zeros((*frame_hw, 3), np.uint8), self.input_size, True)
        return (self.channels, -(-x.shape[2] // self.stride), -(-x.shape[3] // self.stride))

    @torch.inference_mode()
    def encode(self, bgr: np.ndarray) -> torch.Tensor:
        return self.net(preprocess(bgr, self.input_size, self.keep_aspect))[0]
