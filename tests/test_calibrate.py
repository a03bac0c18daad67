"""A threshold per taught class, calibrated on base photos and carried by the head (shared.detection.calibrate)."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
import torch

from shared.detection.calibrate import Calibration, detector_rows, photo_scores, threshold_at
from shared.detection.headsync import HeadRejected, apply_head, head_checksum, head_message
from shared.detection.model import detect, last_layer
from shared.wire.protocol import HeadUpdate, decode
from tests.tiny_detector import tiny as tiny_detector

torch.set_num_threads(1)


def tiny():
    return tiny_detector(novel_capacity=2)


def photos(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = (rng.random((96, 128, 3)) * 80).astype(np.uint8)
        x, y = rng.integers(0, 60, 2)
        img[y:y + 30, x:x + 40] = rng.integers(100, 255, 3)
        out.append(img)
    return out


def test_threshold_at_lets_at_most_the_share_of_photos_through():
    s = torch.tensor([0.9, 0.2, 0.5, 0.7, 0.3, 0.1, 0.6, 0.4, 0.8, 0.05])
    for q, allowed in [(0.0, 0), (0.1, 1), (0.25, 2), (0.5, 5)]:
        t = threshold_at(s, q, floor=0.0)
        assert int((s >= t).sum()) == allowed
    assert threshold_at(s, 0.5, floor=0.65) == 0.65          # never below the floor
    assert threshold_at(torch.tensor([1.0, 1.0]), 0.0, 0.1) == 1.0  # never above 1
    assert threshold_at(s, 0.99, floor=0.1) == 0.1           # every photo may: the floor


def test_the_calibrated_threshold_boxes_the_class_on_at_most_its_share_of_the_photos():
    """photo_scores is what the detector scores: at the calibrated threshold detect() boxes the class
    on at most false_alarms of the calibration photos themselves; none before min_images photos."""
    model = tiny()
    pred = last_layer(model)
    pred.add_class("ray", torch.randn(pred.in_features))
    cal = Calibration(false_alarms=0.25, floor=0.0, min_images=4)
    imgs = photos(8)
    for img in imgs[:3]:
        cal.add(detector_rows(model, img))
    assert not cal.ready and cal.thresholds(pred, ["ray"]) == {}
    for img in imgs[3:]:
        cal.add(detector_rows(model, img))
    scores = photo_scores(pred, cal.photos, [pred.slot_of("ray")])[:, 0]
    best = [max([d.score for d in detect(model, img, 0.0, calibrated=False) if d.label == "ray"], default=0.0)
            for img in imgs]
    # the detector's best box of the class per photo (its postprocess drops scores under 0.05)
    assert np.allclose([s if s >= 0.05 else 0.0 for s in scores.tolist()], best, atol=1e-4)
    thr = cal.thresholds(pred, ["ray", "unknown"])
    assert set(thr) == {"ray"}
    pred.score_thresholds = thr
    boxed = sum(any(d.label == "ray" for d in detect(model, img, 0.0)) for img in imgs)
    assert boxed <= 2  # 25 % of 8


def test_detect_uses_a_classs_own_threshold():
    model = tiny()
    pred = last_layer(model)
    pred.add_class("ray", torch.randn(pred.in_features))
    img = photos(1)[0]
    every = detect(model, img, 0.0)
    assert any(d.label == "ray" for d in every)
    pred.score_thresholds = {"ray": 1.0}
    assert not any(d.label == "ray" for d in detect(model, img, 0.0))
    assert [d.label for d in detect(model, img, 0.0) if d.label != "ray"] == [d.label for d in every if d.label != "ray"]
    assert any(d.label == "ray" for d in detect(model, img, 0.0, calibrated=False))


def _head(pred, version=1):
    ref = last_layer(tiny())
    return head_message(pred, version, "m" * 16, "float32", reference=ref), ref


def test_thresholds_travel_with_the_head_and_a_bad_one_is_refused():
    model = tiny()
    pred = last_layer(model)
    pred.add_class("ray", torch.randn(pred.in_features))
    pred.score_thresholds = {"ray": 0.27, "gone": 0.5}
    msg, ref = _head(pred)
    robot = tiny()
    applied = apply_head(robot, decode(HeadUpdate, msg.encode()), "m" * 16, 0, ref)
    assert applied.score_thresholds == pytest.approx({"ray": 0.27})
    pred.score_thresholds = {}
    plain, _ = _head(pred)
    assert "thresholds" not in plain.tensors
    assert apply_head(tiny(), plain, "m" * 16, 0, ref).score_thresholds == {}

    def tampered(**spec):
        t = dict(msg.tensors["thresholds"], **spec)
        tensors = dict(msg.tensors, thresholds=t)
        return HeadUpdate(msg.version, msg.model_id, msg.slot_names, msg.scale, tensors,
                          head_checksum(msg.version, msg.model_id, msg.slot_names, msg.scale, tensors), msg.stamp)

    n = len(msg.slot_names)
    bad = {r"outside \[0, 1\]": tampered(data=np.full(n, 1.5, np.float32).tobytes()),
           "one per slot": tampered(shape=[n - 1], data=np.zeros(n - 1, np.float32).tobytes()),
           "expected floats": tampered(dtype="bool", data=np.zeros(n, np.bool_).tobytes())}
    for why, head in bad.items():
        with pytest.raises(HeadRejected, match=why):
            apply_head(tiny(), decode(HeadUpdate, head.encode()), "m" * 16, 0, ref)
    # the checksum covers them: a changed threshold under the old checksum is refused
    forged = HeadUpdate(msg.version, msg.model_id, msg.slot_names, msg.scale,
                        dict(msg.tensors, thresholds=dict(msg.tensors["thresholds"],
                                                          data=np.zeros(n, np.float32).tobytes())),
                        msg.checksum, msg.stamp)
    with pytest.raises(HeadRejected, match="checksum"):
        apply_head(tiny(), forged, "m" * 16, 0, ref)


def test_bad_calibration_settings_are_refused():
    with pytest.raises(ValueError, match="false_alarms"):
        Calibration(false_alarms=1.0)
    with pytest.raises(ValueError, match="floor"):
        Calibration(floor=-0.1)
