"""A small untrained detector (128-px input, no ImageNet weights) for tests of the last layer's logic."""
import torch

from shared.detection.model import DetectorConfig, build_detector

SMALL = DetectorConfig(input_size=128, rpn_post_nms_test=50, rpn_post_nms_train=64)


def tiny(novel_capacity: int = 1):
    """Base classes "a" and "b", seeded: two calls give the same frozen weights (the same model id)."""
    torch.manual_seed(0)
    return build_detector(["a", "b"], novel_capacity=novel_capacity, config=SMALL, backbone_weights=None).eval()
