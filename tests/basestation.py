"""Helpers of the base-station tests (inbox, UI API, Zenoh, browser): scenes and a fake bus."""
from __future__ import annotations

import time

import cv2
import numpy as np

from shared.config import load_config
from shared.wire.protocol import Annotation, Feedback, Scene


def make_jpeg(width: int = 320, height: int = 240, seed: int = 0) -> bytes:
    """A small underwater-looking picture: a blue gradient with a few coloured blobs."""
    rng = np.random.default_rng(seed)
    y = np.linspace(0, 1, height, dtype=np.float32)[:, None]
    img = np.zeros((height, width, 3), np.uint8)
    img[..., 0] = (150 + 80 * y).astype(np.uint8)          # blue
    img[..., 1] = (90 + 40 * y).astype(np.uint8)           # green
    img[..., 2] = (20 + 10 * y).astype(np.uint8)           # red
    for _ in range(4):
        cx, cy = int(rng.integers(0, width)), int(rng.integers(0, height))
        r = int(rng.integers(8, max(9, min(width, height) // 6)))
        color = [int(c) for c in rng.integers(60, 255, 3)]
        cv2.circle(img, (cx, cy), r, color, -1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return buf.tobytes()


def make_scene(robot: str = "robot1", seq: int = 1, score: float = 0.5, width: int = 320, height: int = 240,
               stamp: float | None = None, boxes: list | None = None, seed: int | None = None) -> Scene:
    return Scene(robot, seq, time.time() if stamp is None else stamp, score,
                 make_jpeg(width, height, seq if seed is None else seed), width, height,
                 boxes=boxes or [], frame_seq=seq * 10)


def base_cfg(tmp_path, endpoint: str | None = None, **ui):
    """The default config with the base store under ``tmp_path`` (and a router to connect to)."""
    cfg = load_config(env={})
    values = {("base", "data_dir"): str(tmp_path / "base"), ("runtime", "log_level"): "WARNING"}
    if endpoint:
        values[("zenoh", "connect")] = [endpoint]
    values.update({("ui", k): v for k, v in ui.items()})
    return cfg.override(values)


class RecordingPublisher:
    """The UI's publisher dependency for API tests: records instead of putting on Zenoh."""

    def __init__(self, fail: bool = False, connected: bool = True):
        self.feedback_sent: list[Feedback] = []
        self.annotations_sent: list[Annotation] = []
        self.fail, self._connected = fail, connected

    def feedback(self, message: Feedback) -> None:
        if self.fail:
            raise RuntimeError("bus down")
        message.encode()  # what the real publisher would put on the wire must be valid
        self.feedback_sent.append(message)

    def annotation(self, message: Annotation) -> None:
        if self.fail:
            raise RuntimeError("bus down")
        message.encode()
        self.annotations_sent.append(message)

    def connected(self) -> bool:
        return self._connected
