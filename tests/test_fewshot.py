"""Few-shot maths: cached-feature fine-tuning, samplers, imprinting, head sync."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import collections
import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from shared.detection.model import CosineBoxPredictor, DetectorConfig, build_detector, detect, last_layer, model_id
from shared.detection.fewshot import (FineTuner, TFASampler, WeightedMixtureSampler, cache_image, full_forward_loss, imprint,
                            imprint_weight, k_shot_images, labels_for, last_layer_loss, sample_rois)
from shared.detection.headsync import HeadRejected, apply_head, head_message, predictor_from_head
from shared.wire.protocol import HeadUpdate, ProtocolError, decode

torch.set_num_threads(1)
SMALL = DetectorConfig(input_size=128, rpn_post_nms_test=50, rpn_post_nms_train=64)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build_detector(["a", "b"], novel_capacity=2, config=SMALL, backbone_weights=None).eval()


def _image(seed=0, h=120, w=160):
    rng = np.random.default_rng(seed)
    img = (rng.random((h, w, 3)) * 60).astype(np.uint8)
    img[30:80, 40:100] = (200, 40, 40)
    return img


def test_cached_feature_loss_equals_full_forward_loss(tiny):
    img = _image()
    boxes = np.array([[40, 30, 100, 80]], np.float32)
    c = cache_image(tiny, img, boxes, ["a"], key="x", kind="base")
    lab = labels_for(c, last_layer(tiny))
    assert (lab > 0).any() and (lab == 0).any()
    idx = sample_rois(lab, 32, 0.25, torch.Generator().manual_seed(0))
    cached = sum(last_layer_loss(last_layer(tiny), c.features[idx], lab[idx], c.reg_targets[idx])).item()
    full = sum(full_forward_loss(tiny, img, c, idx)).item()
    assert abs(cached - full) < 2e-3 * max(1.0, abs(full))


def test_fine_tuning_on_cache_lowers_the_loss(tiny):
    pred = CosineBoxPredictor(last_layer(tiny).in_features, ["a", "b"], novel_capacity=2)
    ft = FineTuner(pred, lr=0.05, seed=0)
    c = cache_image(tiny, _image(1), np.array([[40, 30, 100, 80]], np.float32), ["a"], key="1")
    # a random backbone gives every RoI nearly the same feature; distinct ones make the loss learnable
    c.features = torch.randn(c.features.shape, generator=torch.Generator().manual_seed(0))
    ft.add(c)
    first = np.mean([ft.step(["1"]) for _ in range(3)])
    for _ in range(60):
        ft.step(["1"])
    assert np.mean([ft.step(["1"]) for _ in range(3)]) < first


def test_weighted_mixture_draws_novel_images_r_times_as_often():
    s = WeightedMixtureSampler(ratio=3, seed=0)
    for i in range(8):
        s.add(f"b{i}", "base")
    for i in range(2):
        s.add(f"n{i}", "novel")
    s.add("n0", "novel")  # no duplicates: the ratio comes from weights, not from copies
    assert abs(s.probability_novel() - 6 / 14) < 1e-9
    draws = collections.Counter(s.sample(56_000))
    per_novel = (draws["n0"] + draws["n1"]) / 2
    per_base = sum(draws[f"b{i}"] for i in range(8)) / 8
    assert abs(per_novel / per_base - 3.0) < 0.15


def test_tfa_sampler_is_uniform_over_the_fixed_set():
    s = TFASampler([f"k{i}" for i in range(5)], seed=1)
    draws = collections.Counter(s.sample(500))
    assert set(draws.values()) == {100}


def test_imprinting_sets_the_normalised_mean_and_detects_the_box_class():
    torch.manual_seed(0)
    p = CosineBoxPredictor(16, ["a"], novel_capacity=1)
    feats = torch.randn(3, 16)
    w = imprint_weight(feats)
    assert torch.allclose(w, F.normalize(F.normalize(feats, dim=1).mean(0), dim=0))
    slot = imprint(p, "new", feats)
    assert p.slot_names[slot] == "new" and p.active[slot]
    assert p(feats.mean(0, keepdim=True))[0].argmax(1).item() == slot
    slot2 = imprint(p, "newer", torch.randn(1, 16))  # capacity used up: grows
    assert slot2 == 3 and p.num_slots >= 4


def test_centred_imprint_separates_the_object_from_positive_background():
    # ReLU features: all positive, so a plain imprint has a high cosine with every RoI
    gen = torch.Generator().manual_seed(0)
    common = torch.rand(64, generator=gen) + 0.5
    bg = (common + 0.3 * torch.rand(200, 64, generator=gen)).relu()
    obj_dir = torch.zeros(64)
    obj_dir[:8] = 3.0
    obj = (common + obj_dir + 0.3 * torch.rand(3, 64, generator=gen)).relu()
    plain, centred = imprint_weight(obj), imprint_weight(obj, bg)
    assert torch.allclose(centred, F.normalize(F.normalize(obj, dim=1).mean(0) - F.normalize(bg, dim=1).mean(0), dim=0))
    cos = lambda w, x: F.normalize(x, dim=1) @ w  # noqa: E731
    assert cos(plain, bg).mean() > 0.7  # the plain weight "sees" the class everywhere
    assert cos(centred, bg).max() < cos(centred, obj).min()
    assert cos(centred, bg).mean() < 0.2
    assert torch.allclose(imprint_weight(obj, bg[:0]), plain)  # no background RoIs: the plain mean


def test_fixed_slots_stay_put_while_the_others_learn(tiny):
    pred = CosineBoxPredictor(last_layer(tiny).in_features, ["a", "b"], novel_capacity=2)
    c = cache_image(tiny, _image(1), np.array([[40, 30, 100, 80]], np.float32), ["n"], key="1")
    c.features = torch.randn(c.features.shape, generator=torch.Generator().manual_seed(0))
    imprint(pred, "n", c.gt_features("n"), c.background_features())
    before = {k: v.clone() for k, v in pred.state_dict().items()}
    ft = FineTuner(pred, lr=0.05, seed=0, fixed_slots=[0, 1, 2])
    ft.add(c)
    for _ in range(20):
        ft.step(["1"])
    w, bw = pred.cls_weight.data, pred.bbox_pred.weight.data.view(pred.num_slots, 4, -1)
    assert torch.equal(w[:3], before["cls_weight"][:3])  # background, a, b: momentum and decay too
    assert torch.equal(bw[:3], before["bbox_pred.weight"].view(pred.num_slots, 4, -1)[:3])
    assert torch.equal(pred.bbox_pred.bias.data.view(-1, 4)[:3], before["bbox_pred.bias"].view(-1, 4)[:3])
    assert not torch.equal(w[3], before["cls_weight"][3])  # the novel class trains


def test_without_regression_training_a_new_class_keeps_the_base_mean_regression(tiny):
    pred = CosineBoxPredictor(last_layer(tiny).in_features, ["a", "b"], novel_capacity=2)
    with torch.no_grad():  # distinct base regressions, so their mean is not the init
        pred.bbox_pred.weight.normal_(0, 0.1, generator=torch.Generator().manual_seed(1))
    c = cache_image(tiny, _image(1), np.array([[40, 30, 100, 80]], np.float32), ["n"], key="1")
    c.features = torch.randn(c.features.shape, generator=torch.Generator().manual_seed(0))
    slot = imprint(pred, "n", c.gt_features("n"), c.background_features())
    bw = lambda: pred.bbox_pred.weight.data.view(pred.num_slots, 4, -1)  # noqa: E731
    assert torch.allclose(bw()[slot], bw()[1:3].mean(0))
    before = {k: v.clone() for k, v in pred.state_dict().items()}
    ft = FineTuner(pred, lr=0.05, seed=0, fixed_slots=[0, 1, 2], train_regression=False)
    ft.add(c)
    for _ in range(20):
        ft.step(["1"])
    assert torch.equal(pred.bbox_pred.weight.data, before["bbox_pred.weight"])  # weight decay and momentum too
    assert torch.equal(pred.bbox_pred.bias.data, before["bbox_pred.bias"])
    assert not torch.equal(pred.cls_weight.data[slot], before["cls_weight"][slot])  # the classifier trains
    # with it (TFA's recipe) the new class's regression moves
    ft2 = FineTuner(pred, lr=0.05, seed=0, fixed_slots=[0, 1, 2])
    ft2.add(c)
    for _ in range(5):
        ft2.step(["1"])
    assert not torch.equal(bw()[slot], before["bbox_pred.weight"].view(pred.num_slots, 4, -1)[slot])


def test_imprint_gt_features_come_from_the_cache(tiny):
    c = cache_image(tiny, _image(2), np.array([[40, 30, 100, 80], [0, 0, 30, 30]], np.float32), ["n", "a"], key="k")
    assert c.gt_features().shape[0] == 2 and c.gt_features("n").shape[0] == 1


def test_head_round_trip_and_size(tiny):
    pred = CosineBoxPredictor(512, [f"c{i}" for i in range(20)], novel_capacity=4)
    msg = head_message(pred, version=3, model_id="abc123", dtype="float16")
    payload = msg.encode()
    assert len(payload) <= 1_000_000
    back = decode(HeadUpdate, payload)
    p2 = predictor_from_head(back, pred)
    assert p2.slot_names == pred.slot_names
    assert torch.allclose(p2.cls_weight, pred.cls_weight.half().float())
    assert torch.equal(p2.active, pred.active)
    m32 = head_message(pred, version=4, model_id="abc123", dtype="float32")
    assert torch.equal(predictor_from_head(decode(HeadUpdate, m32.encode()), pred).cls_weight, pred.cls_weight)


def test_head_of_another_model_or_older_version_is_refused(tiny):
    mid = model_id(tiny)
    pred = last_layer(tiny)
    before = tiny.roi_heads.box_predictor
    with pytest.raises(HeadRejected, match="model id"):
        apply_head(tiny, head_message(pred, 2, "0000000000000000"), mid, current_version=1)
    with pytest.raises(HeadRejected, match="not newer"):
        apply_head(tiny, head_message(pred, 1, mid), mid, current_version=1)
    assert tiny.roi_heads.box_predictor is before
    new = apply_head(tiny, head_message(pred, 2, mid), mid, current_version=1)
    assert tiny.roi_heads.box_predictor is new
    tiny.roi_heads.box_predictor = before


def test_tampered_or_malformed_head_is_refused():
    pred = CosineBoxPredictor(8, ["a"], novel_capacity=1)
    msg = head_message(pred, 1, "m1")
    bad = dict(msg.tensors)
    data = bytearray(bad["cls_weight"]["data"])
    data[0] ^= 0xFF
    bad["cls_weight"] = dict(bad["cls_weight"], data=bytes(data))
    with pytest.raises(HeadRejected, match="checksum"):
        predictor_from_head(HeadUpdate(**{**msg.__dict__, "tensors": bad}), pred)
    wire = msg.to_wire()
    wire["tensors"]["cls_weight"]["shape"] = [99, 8]
    import msgpack
    with pytest.raises(ProtocolError, match="cls_weight.data"):
        decode(HeadUpdate, msgpack.packb(wire, use_bin_type=True))


def test_k_shot_sets_have_k_instances():
    class Im:
        def __init__(self, labels):
            self.labels = labels
    ims = [Im(["x"]), Im(["x", "x"]), Im(["y", "x"]), Im(["x", "x", "x", "x"]), Im(["y"])]
    for k in (1, 2, 3):
        for seed in range(4):
            shots = k_shot_images(ims, "x", k, seed)
            assert sum(len(b) for _, b in shots) == k
            assert all(ims[i].labels[j] == "x" for i, b in shots for j in b)


def test_a_head_with_bad_row_masks_is_refused_with_the_reason():
    """The masks of a head that carries only some rows (carried, carried_box) are checked like its
    tensors: bools, one per slot, as many rows as they mark, active slots the model lacks carried."""
    from shared.detection.headsync import head_checksum

    ref = CosineBoxPredictor(8, ["a"], novel_capacity=1)
    taught = copy.deepcopy(ref)
    taught.add_class("n", torch.randn(8))
    msg = head_message(taught, 1, "m1", reference=ref)
    assert predictor_from_head(msg, ref).slot_names == ["__background__", "a", "n"]

    def with_tensors(**changes):
        t = {**msg.tensors, **changes}
        t = {k: v for k, v in t.items() if v is not None}
        return HeadUpdate(**{**msg.__dict__, "tensors": t,
                             "checksum": head_checksum(1, "m1", msg.slot_names, msg.scale, t)})

    bools = lambda *v: {"dtype": "bool", "shape": [len(v)], "data": bytes(v)}  # noqa: E731
    cases = {"carried: expected 3 bools": with_tensors(carried=bools(0, 1)),
             "carried_box: expected 3 bools": with_tensors(carried_box={"dtype": "float16", "shape": [3],
                                                                         "data": bytes(6)}),
             "do not fit 3 slots": with_tensors(carried=bools(0, 1, 1)),
             "optionally carried": with_tensors(extra=bools(1))}
    for why, bad in cases.items():
        with pytest.raises(HeadRejected, match=why):
            predictor_from_head(bad, ref)
    small = CosineBoxPredictor(8, ["a"], novel_capacity=0)   # a model with 2 slots: "n" would be beyond it
    no_rows = with_tensors(carried=bools(0, 0, 0), cls_weight={"dtype": "float16", "shape": [0, 8], "data": b""})
    with pytest.raises(HeadRejected, match="beyond this model's last layer"):
        predictor_from_head(no_rows, small)
