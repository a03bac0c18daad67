"""The filter fuses the onboard detector: a confident human-informed class makes a frame interesting."""
import time

import cv2
import numpy as np
import pytest

from shared.vision.backbone import Backbone
from shared.config import load_config
from shared.vision.interest import InterestScorer
from shared.vision.memory import VisualMemory
from shared.wire.protocol import Detections, Frame
from services.robot.filter import RobotFilter
from services.robot.outbox import Outbox


@pytest.fixture(scope="module")
def backbone():
    import torch

    torch.set_num_threads(1)
    return Backbone("local", 320)


def test_detection_of_an_informed_class_sends_the_frame_with_its_boxes(backbone, tmp_path):
    cfg = load_config(env={}).override({("filter", "threshold_mode"): "fixed", ("filter", "threshold"): 2.0,
                                        ("bus", "robot_id"): "r1"})  # memory alone never selects
    memory = VisualMemory(20, *backbone.feature_shape(), seed=0)
    core = RobotFilter(cfg, InterestScorer(backbone, memory), Outbox(tmp_path / "o.sqlite"))
    jpeg = cv2.imencode(".jpg", np.full((240, 320, 3), 90, np.uint8))[1].tobytes()
    frame = lambda seq: Frame("r1", seq, time.time(), jpeg, 320, 240).encode()
    assert core.on_frame("k", frame(1)) is None
    # a base-class box, however confident, does not count; the informed class does
    boxes = [{"box": [1, 1, 50, 50], "label": "fish", "score": 0.99},
             {"box": [10, 10, 90, 80], "label": "stingray", "score": 0.8}]
    core.on_detections("k", Detections("r1", 2, time.time(), boxes, 7, "m", 320, 240, 0.1, ["stingray"]).encode())
    seq = core.on_frame("k", frame(3))
    assert seq is not None
    scene = core.scenes_to_send()[0]
    assert scene.source == "detector" and scene.head_version == 7
    assert abs(scene.score - max(0.8, core.last_score)) < 1e-6 and [b["label"] for b in scene.boxes] == ["stingray"]
    core.on_detections("k", Detections("r1", 4, time.time(), boxes[:1], 7, "m", 320, 240, 0.1, ["stingray"]).encode())
    assert core.on_frame("k", frame(5)) is None  # the latest detections (frame 4) show no informed class
    assert core.on_frame("k", frame(40)) is None  # too old detections are not fused


def test_a_box_at_its_classs_calibrated_threshold_counts_below_fuse_thresh(backbone, tmp_path):
    """The detector boxes a taught class at its calibrated threshold (shared.detection.calibrate); such a
    box makes the frame interesting though it scores below detector.fuse_thresh, another class's does not."""
    cfg = load_config(env={}).override({("filter", "threshold_mode"): "fixed", ("filter", "threshold"): 2.0,
                                        ("bus", "robot_id"): "r1"})
    memory = VisualMemory(20, *backbone.feature_shape(), seed=0)
    core = RobotFilter(cfg, InterestScorer(backbone, memory), Outbox(tmp_path / "o.sqlite"))
    jpeg = cv2.imencode(".jpg", np.full((240, 320, 3), 90, np.uint8))[1].tobytes()
    frame = lambda seq: Frame("r1", seq, time.time(), jpeg, 320, 240).encode()
    low = [{"box": [10, 10, 90, 80], "label": "stingray", "score": 0.3}]
    informed = ["stingray", "puffin"]
    core.on_detections("k", Detections("r1", 1, time.time(), low, 2, "m", 320, 240, 0.1, informed,
                                       {"puffin": 0.2}).encode())
    assert core.on_frame("k", frame(2)) is None  # stingray has no calibrated threshold: 0.3 < fuse_thresh 0.5
    core.on_detections("k", Detections("r1", 3, time.time(), low, 2, "m", 320, 240, 0.1, informed,
                                       {"stingray": 0.25}).encode())
    assert core.on_frame("k", frame(4)) is not None
