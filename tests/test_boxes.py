"""The one "box on an instance" rule that the bench, eval fsod, the mission report and the live test share."""
import pytest

from shared.detection.boxes import ON_INSTANCE_IOU, iou, on_instance, truth_of


def test_iou_of_equal_disjoint_and_half_overlapping_boxes():
    assert iou([0, 0, 10, 10], [0, 0, 10, 10]) == 1.0
    assert iou([0, 0, 10, 10], [20, 20, 30, 30]) == 0.0
    assert iou([0, 0, 10, 10], [5, 0, 15, 10]) == pytest.approx(50 / 150)
    assert iou([0, 0, 0, 0], [0, 0, 0, 0]) == 0.0  # empty boxes never match


def test_on_instance_needs_coco_ap50_overlap_with_a_truth_box():
    truth = [[0, 0, 10, 10], [100, 100, 120, 120]]
    assert ON_INSTANCE_IOU == 0.5
    assert on_instance([101, 101, 121, 121], truth)
    assert not on_instance([5, 0, 15, 10], truth)          # IoU 1/3: a box beside the object
    assert on_instance([5, 0, 15, 10], truth, thresh=0.3)
    assert not on_instance([0, 0, 10, 10], [])              # no instance in the frame: never a detection


def test_truth_of_picks_one_class():
    boxes = [[0, 0, 1, 1], [2, 2, 3, 3], [4, 4, 5, 5]]
    assert truth_of(boxes, ["fish", "starfish", "starfish"], "starfish") == [[2.0, 2.0, 3.0, 3.0], [4.0, 4.0, 5.0, 5.0]]
    assert truth_of(boxes, ["fish", "fish", "fish"], "starfish") == []
