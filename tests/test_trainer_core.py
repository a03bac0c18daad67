"""The trainer's logic without Zenoh: idempotent annotations, instant class, durable pool and version."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import time

import cv2
import numpy as np
import pytest
import torch

from shared.detection.model import last_layer, model_id
from shared.detection.headsync import apply_head
from shared.wire.protocol import Annotation, HeadUpdate, TrainerStatus, decode
from services.base.trainer import TrainerCore
from tests.tiny_detector import tiny

torch.set_num_threads(1)


@pytest.fixture
def scene(tmp_path):
    img = (np.random.default_rng(0).random((120, 160, 3)) * 60).astype(np.uint8)
    img[30:80, 40:100] = (200, 40, 40)
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "s1.jpg"), img)
    return tmp_path


def ann(i, label):
    return Annotation(f"a{i}", "r1", i, "images/s1.jpg", 160, 120,
                      [{"box": [40.0, 30.0, 100.0, 80.0], "label": label, "score": 1.0}], time.time()).encode()


def test_new_class_is_imprinted_once_and_the_pool_survives_a_restart(scene):
    core = TrainerCore(tiny(), scene / "state", scene, idle_after_iters=5)
    assert core.on_annotation("k", ann(1, "ray")) == ["ray"]
    assert core.on_annotation("k", ann(1, "ray")) is None  # same id: applied once
    assert core.on_annotation("k", ann(2, "ray")) == []  # known class: no new imprint
    assert core.on_annotation("k", ann(3, "crab")) == ["crab"]  # capacity 1 used up: the layer grew
    head = decode(HeadUpdate, core.next_head())
    assert head.version == 1 and head.slot_names[:5] == ["__background__", "a", "b", "ray", "crab"]
    assert core.train(5.0) == 5 and not core.wants_training()
    assert decode(HeadUpdate, core.next_head()).version == 2
    st = decode(TrainerStatus, core.status().encode())
    assert st.classes == {"ray": 2.0, "crab": 1.0} and st.head_version == 2 and st.iteration == 5
    # the robot's mirror (same frozen weights) takes the head
    robot = tiny()
    apply_head(robot, head, model_id(robot), 0)
    assert last_layer(robot).slot_names == head.slot_names

    again = TrainerCore(tiny(), scene / "state", scene)
    assert again.version == 2 and again.restore() == 3
    assert again.shots == {"ray": 2, "crab": 1}
    assert decode(HeadUpdate, again.next_head()).version == 3


def test_bad_annotation_or_missing_image_is_counted_not_fatal(scene):
    core = TrainerCore(tiny(), None, scene)
    assert core.on_annotation("k", b"garbage") is None
    bad = Annotation("x", "r1", 1, "images/none.jpg", 160, 120,
                     [{"box": [1.0, 1.0, 9.0, 9.0], "label": "ray", "score": 1.0}], 0.0).encode()
    assert core.on_annotation("k", bad) is None
    assert core.rejected == 2 and not core.wants_training()


def test_a_new_class_keeps_the_base_mean_regression_unless_told_to_train_it(scene):
    from shared.config import ConfigError

    reg = lambda core: core.predictor.bbox_pred.weight.detach().clone()  # noqa: E731
    core = TrainerCore(tiny(), None, scene, idle_after_iters=20)
    core.on_annotation("k", ann(1, "ray"))
    before = reg(core)
    assert core.train(5.0) == 20 and torch.equal(reg(core), before)
    tfa_like = TrainerCore(tiny(), None, scene, idle_after_iters=20, regression="train")
    tfa_like.on_annotation("k", ann(1, "ray"))
    before = reg(tfa_like)
    assert tfa_like.train(5.0) == 20 and not torch.equal(reg(tfa_like), before)
    with pytest.raises(ConfigError, match="trainer.regression"):
        TrainerCore(tiny(), None, scene, regression="free")


def test_a_head_carries_only_the_slots_that_differ_from_the_checkpoint(scene):
    """Heads cross a radio link: background and base rows (fixed by fine-tuning) and unused slots
    stay home, the robot takes them from its own copy of the checkpoint, and gets the same layer."""
    from shared.detection.headsync import BOX_ATOL, head_message

    core = TrainerCore(tiny(), None, scene, idle_after_iters=30, head_dtype="float32")
    core.on_annotation("k", ann(1, "ray"))
    core.on_annotation("k", ann(2, "crab"))   # capacity 1 used up: the layer grew past the checkpoint's slots
    assert core.train(5.0) == 30
    head = decode(HeadUpdate, core.next_head())
    carried = np.frombuffer(head.tensors["carried"]["data"], dtype=np.bool_)
    assert [n for n, c in zip(head.slot_names, carried) if c] == ["ray", "crab"]
    assert head.tensors["cls_weight"]["shape"] == [2, core.predictor.in_features]
    # regression = "base-mean": the new classes' boxes are the checkpoint's class mean, which the robot computes
    assert not np.frombuffer(head.tensors["carried_box"]["data"], dtype=np.bool_).any()
    assert head.tensors["bbox_weight"]["shape"] == [0, core.predictor.reg_features]
    whole = head_message(core.predictor, 1, core.model_id, "float32").encode()
    assert len(core.next_head()) < len(whole) / 2
    robot = tiny()
    reference = last_layer(robot)
    applied = apply_head(robot, head, model_id(robot), 0, reference)
    assert torch.equal(applied.active, core.predictor.active) and applied.slot_names == core.predictor.slot_names

    def same_active_rows(p, q):  # inactive slots never score and their boxes are never read
        a, a4 = p.active, p.active.repeat_interleave(4)
        return (torch.equal(p.cls_weight[a], q.cls_weight[a])
                and torch.allclose(p.bbox_pred.weight[a4], q.bbox_pred.weight[a4], rtol=0, atol=BOX_ATOL)
                and torch.allclose(p.bbox_pred.bias[a4], q.bbox_pred.bias[a4], rtol=0, atol=BOX_ATOL))

    assert same_active_rows(applied, core.predictor)
    x = torch.randn(5, core.predictor.in_features)
    (logits, boxes), (want_logits, want_boxes) = applied(x), core.predictor.eval()(x)
    a4 = applied.active.repeat_interleave(4)
    assert torch.allclose(logits, want_logits) and torch.allclose(boxes[:, a4], want_boxes[:, a4], atol=1e-5)
    # the next head is relative to the checkpoint, not to the head applied before it
    core.on_annotation("k", ann(3, "eel"))
    core.train(5.0)
    nxt = decode(HeadUpdate, core.next_head())
    assert same_active_rows(apply_head(robot, nxt, model_id(robot), head.version, reference), core.predictor)


def test_a_trained_box_regression_travels_with_its_class(scene):
    """regression = "train" (TFA): the new class's box rows leave the class mean, so they are carried."""
    core = TrainerCore(tiny(), None, scene, idle_after_iters=20, head_dtype="float32", regression="train")
    core.on_annotation("k", ann(1, "ray"))
    assert core.train(5.0) == 20
    head = decode(HeadUpdate, core.next_head())
    box = np.frombuffer(head.tensors["carried_box"]["data"], dtype=np.bool_)
    assert [n for n, c in zip(head.slot_names, box) if c] == ["ray"]
    robot = tiny()
    applied = apply_head(robot, head, model_id(robot), 0, last_layer(robot))
    assert torch.equal(applied.bbox_pred.weight[applied.active.repeat_interleave(4)],
                       core.predictor.bbox_pred.weight[core.predictor.active.repeat_interleave(4)])


def test_the_base_pool_is_cached_one_image_at_a_time_and_a_missing_one_is_skipped(scene):
    """queue_base_images: the trainer serves annotations while its (large) base pool is cached."""
    from shared.detection.data import LabelledImage

    box = np.array([[40, 30, 100, 80]], np.float32)
    images = [LabelledImage(str(scene / "images" / "s1.jpg"), 160, 120, box, ["a"]),
              LabelledImage(str(scene / "images" / "gone.jpg"), 160, 120, box, ["a"]),
              LabelledImage(str(scene / "images" / "s1.jpg"), 160, 120, box, ["b"])]
    core = TrainerCore(tiny(), None, scene)
    assert core.queue_base_images(images, shots=2) == 3 and len(core.ft.pool) == 0
    assert core.on_annotation("k", ann(1, "ray")) == ["ray"]  # served before any base image is cached
    cached = []
    while core.cache_base_image():
        cached.append(len(core.ft.pool))
    # one image a call (the pool already holds the annotation's); the unreadable one is left out
    assert len(cached) == 3 and cached[-1] == 3 and all(b - a in (0, 1) for a, b in zip([1] + cached, cached))
    assert sorted(k for k, c in core.ft.pool.items() if c.kind == "base") == ["base:0:a", "base:2:b"]
    assert sorted(core.sampler.base) == ["base:0:a", "base:2:b"] and core.rejected == 0
    assert core.train(5.0, max_iters=3) == 3
    # add_base_images caches the whole set at once (eval and probes)
    again = TrainerCore(tiny(), None, scene)
    assert again.add_base_images(images, shots=2) == 3 and not again.base_pending and len(again.ft.pool) == 2


def test_heads_carry_thresholds_calibrated_on_base_photos_outside_the_pool(scene):
    """queue_calibration_images: photos with base boxes, none of the pool's, cached after the pool; the
    heads carry the taught classes' thresholds once min_images photos are in (shared.detection.calibrate)."""
    from shared.detection.data import LabelledImage

    rng = np.random.default_rng(1)
    paths = []
    for i in range(4):
        img = (rng.random((120, 160, 3)) * 80).astype(np.uint8)
        cv2.imwrite(str(scene / "images" / f"c{i}.jpg"), img)
        paths.append(str(scene / "images" / f"c{i}.jpg"))
    box = np.array([[40, 30, 100, 80]], np.float32)
    pool_image = LabelledImage(str(scene / "images" / "s1.jpg"), 160, 120, box, ["a"])
    images = [pool_image, *(LabelledImage(p, 160, 120, box, ["b"]) for p in paths[:3]),
              LabelledImage(paths[3], 160, 120, box[:0], []),        # no base box: not a calibration photo
              LabelledImage(str(scene / "images" / "gone.jpg"), 160, 120, box, ["a"])]
    core = TrainerCore(tiny(), None, scene, calibration_false_alarms=0.0, calibration_min_images=3)
    assert core.queue_base_images(images[:1], shots=1) == 1
    assert core.queue_calibration_images(images, 10) == 4  # the pool's image and the box-less photo left out
    assert str(scene / "images" / "s1.jpg") not in {im.path for im in core.calibration_pending}
    assert core.on_annotation("k", ann(1, "ray")) == ["ray"]
    assert "thresholds" not in decode(HeadUpdate, core.next_head()).tensors  # nothing calibrated yet
    assert core.calibration_coming()  # enough queued: a restarted service holds its first heads back meanwhile
    assert core.cache_base_image() and len(core.ft.pool) == 2 and not core.calibration.photos  # the pool first
    while core.cache_base_image():
        pass
    assert len(core.calibration.photos) == 3 and not core.caching and core.rejected == 0  # gone.jpg skipped
    assert not core.calibration_coming()  # ready
    few = TrainerCore(tiny(), None, scene, calibration_min_images=5)
    assert few.queue_calibration_images(images, 10) == 5 and few.calibration_coming()
    few.calibration_pending.pop()   # 4 left of the 5 it needs: no thresholds will come, nothing waits for them
    assert not few.calibration_coming()
    assert core.calibration_news()  # the last head had none: the loop publishes one now, trained on or not
    core.train(5.0, max_iters=3)
    head = decode(HeadUpdate, core.next_head())
    assert not core.calibration_news()
    thr = core.predictor.score_thresholds
    assert set(thr) == {"ray"} and 0.1 <= thr["ray"] <= 1.0
    robot = tiny()
    assert apply_head(robot, head, model_id(robot), 0, last_layer(tiny())).score_thresholds == pytest.approx(thr)
    st = decode(TrainerStatus, core.status().encode())
    assert st.calibration_images == 3 and st.thresholds == pytest.approx(thr)
    with pytest.raises(Exception, match="calibration"):
        TrainerCore(tiny(), None, scene, calibration_false_alarms=1.5)
