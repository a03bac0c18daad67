"""The multi-scale detector (``DetectorConfig(neck="fpn")``) and its base training route
(``airint train-base --neck fpn``: cached frozen maps, resumable)."""
from __future__ import annotations

import contextlib
import copy
import dataclasses

import numpy as np
import pytest
import torch

from shared.detection.model import (DetectorConfig, FPNBackbone, build_detector, detect, fold_batchnorm, last_layer,
                                    load_checkpoint, model_id, save_checkpoint)

FPN = DetectorConfig(neck="fpn", backbone_stride=32, skip_block=0, anchor_sizes=(16, 32, 64, 128), input_size=128,
                     max_size=192, fpn_channels=32, representation_size=64, box_score_thresh=0.0)


def _photo(h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    img = (rng.random((h, w, 3)) * 60).astype(np.uint8)
    img[30:80, 40:110] = (200, 120, 40)
    return img


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_older_configs_keep_their_model_id_fields():
    """The fields added with the pyramid are hashed only when they differ from the old architecture."""
    assert not {"neck", "fpn_channels", "max_size"} & DetectorConfig().to_dict().keys()
    assert {"neck", "fpn_channels", "max_size"} <= FPN.to_dict().keys()
    assert DetectorConfig.from_dict(FPN.to_dict()) == FPN
    assert DetectorConfig.from_dict(DetectorConfig().to_dict()) == DetectorConfig()


def test_fpn_detector_detects_keeps_aspect_and_round_trips(tmp_path):
    torch.manual_seed(0)
    model = build_detector(["a", "b"], 2, FPN, backbone_weights=None).eval()
    assert isinstance(model.backbone, FPNBackbone)
    maps = model.backbone(torch.zeros(1, 3, 128, 160))
    assert list(maps) == ["0", "1", "2", "pool"] and maps["0"].shape[-2:] == (16, 20)
    img = _photo()
    dets = detect(model, img, 0.0)
    assert dets and all(0 <= d.box[0] < d.box[2] <= 160 and 0 <= d.box[1] < d.box[3] <= 120 for d in dets)
    path = save_checkpoint(model, tmp_path / "fpn.pt")
    assert not (tmp_path / "fpn.pt.partial").exists()
    again = load_checkpoint(path, backbone_weights=None)
    assert again.config == FPN and isinstance(again.backbone, FPNBackbone)
    ident = model_id(again)
    assert fold_batchnorm(again) > 0 and model_id(again) == ident  # the robot's folded copy keeps the id
    assert last_layer(again).class_names == ["a", "b"]


def test_the_channels_last_pass_gives_the_maps_of_the_plain_layout():
    """The backbone runs channels-last for speed (FPNBackbone.forward); base training caches the
    taps in the plain layout, so both must give the same maps to float rounding, semantic map too."""
    torch.manual_seed(0)
    model = build_detector(["a"], 1, dataclasses.replace(FPN, semantic=1), backbone_weights=None).eval()
    x = torch.rand(1, 3, 128, 160)
    with torch.no_grad():
        fast = model.backbone(x)
        taps = model.backbone.taps(x)  # contiguous input: the plain layout all the way
        plain = model.backbone.fpn(taps)
        plain["semantic"] = model.backbone.features[-1](taps["2"])
    assert fast["0"].is_contiguous(memory_format=torch.channels_last) and taps["0"].is_contiguous()
    assert list(fast) == list(plain)
    for k in plain:
        assert torch.allclose(fast[k], plain[k], rtol=1e-4, atol=1e-5), k


def test_the_eval_cache_gives_the_boxes_the_model_gives(tmp_path):
    """Fine-tuning and evaluation read the frozen part once (the eval cache); with the aspect kept
    the per-image input sizes must carry through to the same boxes as a full forward pass."""
    import cv2

    from shared.detection.data import LabelledImage, build_eval_cache, predict_from_cache

    torch.manual_seed(1)
    model = build_detector(["a"], 1, FPN, backbone_weights=None).eval()
    paths = []
    for i, (h, w) in enumerate(((120, 160), (160, 100))):
        p = tmp_path / f"{i}.png"
        cv2.imwrite(str(p), _photo(h, w, i))
        paths.append(LabelledImage(p, w, h, np.zeros((0, 4), np.float32), []))
    cache = build_eval_cache(model, paths, progress=False)
    for im, det in zip(paths, predict_from_cache(model, cache)):
        with torch.inference_mode():
            full = model([torch.from_numpy(cv2.imread(str(im.path))[:, :, ::-1].copy()).permute(2, 0, 1).float() / 255])[0]
        assert torch.allclose(det["boxes"], full["boxes"], atol=1e-3) and torch.allclose(det["scores"], full["scores"], atol=1e-4)


def test_fpn_cached_features_feed_fine_tuning():
    from shared.detection.fewshot import cache_image

    model = build_detector(["a"], 1, FPN, backbone_weights=None).eval()
    c = cache_image(model, _photo(), np.array([[40, 30, 110, 80]], np.float32), ["a"])
    assert c.features.shape[1] == FPN.representation_size and c.n_gt == 1
    assert c.gt_features("a").shape == (1, FPN.representation_size)


def test_a_torn_or_foreign_checkpoint_is_refused_clearly(tmp_path):
    model = build_detector(["a"], 1, FPN, backbone_weights=None)
    good = save_checkpoint(model, tmp_path / "m.pt").read_bytes()
    (tmp_path / "torn.pt").write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "torn.pt", backbone_weights=None)
    blob = torch.load(tmp_path / "m.pt", weights_only=True)
    blob["config"]["fpn_channels"] = 64   # the weights of another architecture under this config
    torch.save(blob, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="does not fit its own config"):
        load_checkpoint(tmp_path / "other.pt", backbone_weights=None)
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="checkpoint format None"):
        load_checkpoint(tmp_path / "list.pt", backbone_weights=None)


@pytest.mark.parametrize("change, message", [
    (dict(skip_block=14), "skip_block 0"),
    (dict(backbone_stride=16), "backbone_stride 32"),
    (dict(anchor_sizes=(16, 32, 64, 128, 256)), "one anchor size per level"),
    (dict(max_size=100), "below input_size"),
    (dict(neck="bifpn"), "neck must be"),
])
def test_bad_fpn_configs_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        build_detector(["a"], 1, dataclasses.replace(FPN, **change), backbone_weights=None)


# ---------------------------------------------------------------------------------------------
# train-base --neck fpn on a few real photos
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def real_data():
    from shared.paths import aquarium_dir
    from shared.vision.weights import weights_path

    if not weights_path().exists() or not (aquarium_dir() / "train").is_dir():
        pytest.skip("needs the ImageNet weights (make setup) and the aquarium data set")


SMALL = ["train-base", "--neck", "fpn", "--max-images", "3", "--iters", "4", "--batch", "2", "--input-size", "128",
         "--checkpoint-every", "1", "--eval-splits", "valid"]


def _airint(argv):
    from cli.main import main

    return main([str(a) for a in argv])


@contextlib.contextmanager
def _interrupted_at_the_third_batch(monkeypatch):
    """Within: base training's third batch raises KeyboardInterrupt (Ctrl-C), as a user's interruption would."""
    import training.fpn as fpn

    real, calls = fpn.batch_maps, []

    def interrupt_third(*args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(fpn, "batch_maps", interrupt_third)
    try:
        yield
    finally:
        monkeypatch.setattr(fpn, "batch_maps", real)


def test_train_base_fpn_writes_a_checkpoint_and_card(real_data, tmp_path):
    out = tmp_path / "fpn.pt"
    assert _airint([*SMALL, "--scales", "112", "128", "--semantic", "2", "--crop", "48", "--crop-top", "7",
                    "--out", out]) == 0
    model = load_checkpoint(out)
    assert model.config.neck == "fpn" and model.config.max_size == round(128 * 4 / 3) and model.config.semantic == 2
    assert (model.config.crop, model.config.crop_top) == (48, 7)
    assert last_layer(model).class_names == ["fish", "jellyfish", "penguin", "shark"]
    assert not last_layer(model).cls_weight[:, last_layer(model).split:].any()  # nothing trained reads it
    card = (tmp_path / "fpn.md").read_text()
    assert f"`{model_id(model)}`" in card and "feature pyramid" in card and "--neck fpn" in card
    assert "--semantic 2" in card and "ImageNet feature" in card
    assert "--crop 48 --crop-top 7 --crop-context 0.1" in card and "read from crops" in card
    assert "12 training copies" in card  # 3 photos x 2 scales x (plain, mirrored)
    assert not list(tmp_path.glob("*.resume")) and not list(tmp_path.glob("*.partial"))


def test_an_interrupted_fpn_run_resumes_where_it_stopped(real_data, tmp_path, monkeypatch):
    out = tmp_path / "fpn.pt"
    with _interrupted_at_the_third_batch(monkeypatch), pytest.raises(SystemExit, match="interrupted at iteration 2"):
        _airint([*SMALL, "--no-eval", "--out", out])
    resume = tmp_path / "fpn.pt.resume"
    assert resume.exists() and not out.exists()
    assert torch.load(resume, weights_only=False)["iteration"] == 2
    with pytest.raises(SystemExit, match="other settings .*lr"):
        _airint([*SMALL, "--no-eval", "--lr", "0.002", "--resume", "--out", out])
    assert _airint([*SMALL, "--no-eval", "--resume", "--out", out]) == 0
    assert load_checkpoint(out).meta["resumed_at"] == 2 and not resume.exists()


def test_bad_semantic_flags_and_a_missing_or_torn_resume_state_are_refused(real_data, tmp_path):
    out = tmp_path / "fpn.pt"
    with pytest.raises(SystemExit, match="--semantic must be"):  # before any training, not after it
        _airint([*SMALL, "--no-eval", "--semantic", "99", "--out", out])
    with pytest.raises(SystemExit, match="--crop are for --neck fpn"):
        _airint(["train-base", "--semantic", "3", "--max-images", "2", "--out", out])
    with pytest.raises(SystemExit, match="--crop needs --semantic"):
        _airint([*SMALL, "--no-eval", "--semantic", "0", "--crop", "64", "--out", out])
    with pytest.raises(SystemExit, match="--crop needs"):
        _airint([*SMALL, "--no-eval", "--crop", "8", "--out", out])
    assert not out.exists()
    with pytest.raises(SystemExit, match="no interrupted run"):
        _airint([*SMALL, "--no-eval", "--resume", "--out", out])
    (tmp_path / "fpn.pt.resume").write_bytes(b"\x80\x02 torn")
    with pytest.raises(SystemExit, match="not a resumable run"):
        _airint([*SMALL, "--no-eval", "--resume", "--out", out])
    with pytest.raises(SystemExit, match="second stage"):
        _airint([*SMALL, "--no-eval", "--tune-from", "14", "--out", out])


def test_a_second_stage_tunes_the_pyramids_blocks_and_the_crops_keep_imagenets(real_data, tmp_path):
    """``--init M.pt --tune-from B``: blocks B-17 train and go into the checkpoint; the crops (what new
    classes are learnt from) are still embedded by ImageNet's own blocks, on the trainer and the robot."""
    from shared.detection.model import imagenet_features
    from shared.vision.weights import load_imagenet_features

    first, second = tmp_path / "first.pt", tmp_path / "second.pt"
    crop = ["--semantic", "1", "--crop", "48", "--crop-top", "5"]
    assert _airint([*SMALL, "--no-eval", *crop, "--out", first]) == 0
    m1 = load_checkpoint(first)
    assert _airint([*SMALL, *crop, "--init", first, "--tune-from", "11", "--lr", "0.01", "--out", second]) == 0
    m2 = load_checkpoint(second)
    imagenet = load_imagenet_features("local")
    assert m2.tuned_from == 11 and m2.config == m1.config
    f2, crops = m2.backbone.features, imagenet_features(m2)
    assert crops is not f2 and m2.roi_heads.box_roi_pool._features[0] is crops
    for i in (4, 10):  # before the tuned blocks: ImageNet's
        assert torch.equal(f2[i].conv[0][0].weight, imagenet[i].conv[0][0].weight)
    for i in (11, 17):
        assert not torch.allclose(f2[i].conv[0][0].weight, imagenet[i].conv[0][0].weight, atol=1e-3)
        assert torch.equal(crops[i].conv[0][0].weight, imagenet[i].conv[0][0].weight)
    assert model_id(m2) != model_id(m1) and model_id(load_checkpoint(second)) == model_id(m2)
    assert not last_layer(m2).cls_weight[:, last_layer(m2).split:].any()  # still nothing trained reads the crops
    card = (tmp_path / "second.md").read_text()
    assert "two stages" in card and "--init STAGE1.pt --tune-from 11" in card and "blocks 11-17 tuned" in card
    assert f"`{model_id(m2)}`" in card and "base AP" in card
    # folded for the robot: the same detections, and the crops keep ImageNet's (folded) blocks
    folded = copy.deepcopy(m2)
    fold_batchnorm(folded)
    assert imagenet_features(folded) is not folded.backbone.features
    x = torch.rand(1, 3, 96, 96)
    with torch.no_grad():
        assert torch.allclose(imagenet_features(folded)(x), imagenet.eval()(x), atol=1e-3)


def test_an_interrupted_second_stage_resumes_with_its_tuned_blocks(real_data, tmp_path, monkeypatch):
    first, out = tmp_path / "first.pt", tmp_path / "second.pt"
    assert _airint([*SMALL, "--no-eval", "--semantic", "0", "--out", first]) == 0
    second = [*SMALL, "--no-eval", "--semantic", "0", "--init", first, "--tune-from", "14", "--lr", "0.01",
              "--out", out]
    with _interrupted_at_the_third_batch(monkeypatch), pytest.raises(SystemExit, match="interrupted at iteration 2"):
        _airint(second)
    state = torch.load(tmp_path / "second.pt.resume", weights_only=False)
    assert any(k.startswith("backbone.features.14.") for k in state["trainable"])  # the tuned blocks resume too
    assert not any(k.startswith("backbone.features.13.") for k in state["trainable"])
    first.write_bytes(first.read_bytes() + b"\0")  # another starting model: not the run it continues
    with pytest.raises(SystemExit, match="other settings .*init"):
        _airint([*second, "--resume"])
    first.write_bytes(first.read_bytes()[:-1])
    assert _airint([*second, "--resume"]) == 0
    model = load_checkpoint(out)
    assert model.meta["resumed_at"] == 2 and model.tuned_from == 14


def test_a_second_stage_refuses_a_foreign_start_and_an_imagenet_part_on_tuned_blocks(real_data, tmp_path):
    out = tmp_path / "second.pt"
    single = tmp_path / "single.pt"
    save_checkpoint(build_detector(["fish", "jellyfish", "penguin", "shark"], config=DetectorConfig(input_size=128)),
                    single)
    with pytest.raises(SystemExit, match="starts from a pyramid model"):
        _airint([*SMALL, "--no-eval", "--semantic", "0", "--init", single, "--tune-from", "11", "--out", out])
    other = tmp_path / "other.pt"
    save_checkpoint(build_detector(["fish"], config=dataclasses.replace(FPN, input_size=128)), other)
    with pytest.raises(SystemExit, match="base classes"):
        _airint([*SMALL, "--no-eval", "--semantic", "0", "--init", other, "--tune-from", "11", "--out", out])
    with pytest.raises(SystemExit, match="needs --crop"):
        _airint([*SMALL, "--no-eval", "--semantic", "1", "--init", other, "--tune-from", "11", "--out", out])
    with pytest.raises(SystemExit, match="--tune-from must be in 1..17"):
        _airint([*SMALL, "--no-eval", "--semantic", "0", "--base", "fish", "--init", other, "--tune-from", "18",
                 "--out", out])
    assert not out.exists()


def test_committed_default_model_is_the_tuned_semantic_crop_pyramid_its_card_describes():
    """models/base/aquarium-mnv2-fpn.pt (`make base-model`), the default: loads on the CPU, is what its card says:
    stage 1 (committed beside it) with MobileNetV2 blocks 4-17 tuned, base AP50 >= 55 (the issue's target)."""
    import hashlib
    import re

    from shared.paths import REPO_ROOT
    from shared.vision.weights import weights_path

    ckpt = REPO_ROOT / "models" / "base" / "aquarium-mnv2-fpn.pt"
    if not weights_path().exists():
        pytest.skip("no ImageNet weights in the cache (make setup)")
    assert ckpt.stat().st_size <= 30 * 1024 * 1024
    card = ckpt.with_suffix(".md").read_text()
    assert hashlib.sha256(ckpt.read_bytes()).hexdigest() in card
    from shared.paths import base_checkpoint

    assert base_checkpoint() == ckpt
    model = load_checkpoint(ckpt)
    assert model.config.neck == "fpn" and model.config.semantic == 1 and f"`{model_id(model)}`" in card
    assert (model.config.crop, model.config.crop_top) == (96, 30)  # the ImageNet part read from crops
    assert model.config.crop_guide == 30 and "--crop-guide 30" in card  # ... where the taught classes look likeliest
    assert last_layer(model).class_names == ["fish", "jellyfish", "penguin", "shark"]
    assert model.tuned_from == 4 and "blocks 4-17 tuned" in card
    ap50 = float(re.search(r"mean \*\*\d+\.\d / (\d+\.\d)\*\*", card).group(1))
    assert ap50 >= 55.0
    stage1 = ckpt.with_name("aquarium-mnv2-fpn-stage1.pt")
    assert hashlib.sha256(stage1.read_bytes()).hexdigest()[:16] in card  # the card names the stage it started from
    first = load_checkpoint(stage1)
    assert first.tuned_from == 0 and first.config == dataclasses.replace(model.config, crop_guide=0)  # stage 2 guides
    ap50 = float(re.search(r"mean \*\*\d+\.\d / (\d+\.\d)\*\*", stage1.with_suffix(".md").read_text()).group(1))
    assert ap50 >= 45.0  # the frozen-backbone probe's 45.3, within its rounding


def test_the_trainer_and_the_robot_share_an_fpn_model_through_the_head(tmp_path):
    """The loop the product runs, on the multi-scale model: imprint + fine-tune at the base, the head
    synced, applied by the robot's detector (BatchNorms folded) and used on a frame."""
    import time

    import cv2

    from services.base.trainer import TrainerCore
    from services.robot.detector import OnboardDetector
    from shared.wire.protocol import Annotation, Frame

    def tiny():
        torch.manual_seed(0)
        return build_detector(["a"], 1, FPN, backbone_weights=None).eval()

    (tmp_path / "images").mkdir()
    img = _photo()
    cv2.imwrite(str(tmp_path / "images" / "s1.jpg"), img)
    core = TrainerCore(tiny(), tmp_path / "state", tmp_path, idle_after_iters=3)
    ann = Annotation("a1", "r1", 1, "images/s1.jpg", 160, 120,
                     [{"box": [40.0, 30.0, 110.0, 80.0], "label": "ray", "score": 1.0}], time.time())
    assert core.on_annotation("k", ann.encode()) == ["ray"]
    assert core.train(5.0) == 3
    robot = OnboardDetector(tiny(), "r1", score_thresh=0.0)
    assert robot.on_head("head", core.next_head())
    assert "ray" in robot.informed
    ok, jpeg = cv2.imencode(".jpg", img)
    dets = robot.on_frame("frame", Frame("r1", 7, time.time(), jpeg.tobytes(), 160, 120).encode())
    assert dets is not None and dets.seq == 7 and dets.model_id == model_id(tiny()) and dets.boxes


# ---------------------------------------------------------------------------------------------
# Semantic models: the last layer also sees each RoI's ImageNet feature (DetectorConfig.semantic)
# ---------------------------------------------------------------------------------------------
def test_add_semantic_keeps_the_base_detections_and_gets_its_own_id(tmp_path):
    from shared.detection.model import SemanticRoIPool, add_semantic

    torch.manual_seed(3)
    model = build_detector(["a", "b"], 2, FPN, backbone_weights=None).eval()
    sem = add_semantic(model, 2)
    assert sem.config.semantic == 2 and isinstance(sem.roi_heads.box_roi_pool, SemanticRoIPool)
    pred = last_layer(sem)
    assert pred.in_features == FPN.representation_size + 1280 and pred.reg_features == FPN.representation_size
    img = _photo()
    before, after = detect(model, img, 0.0), detect(sem, img, 0.0)
    assert before and len(before) == len(after)
    for x, y in zip(before, after):  # zero weights on the new part: the same boxes, labels and scores
        assert x.label == y.label and abs(x.score - y.score) < 1e-5 and np.allclose(x.box, y.box, atol=1e-3)
    assert model_id(sem) != model_id(model)
    again = load_checkpoint(save_checkpoint(sem, tmp_path / "sem.pt"), backbone_weights=None)
    assert again.config == sem.config and last_layer(again).split == FPN.representation_size
    ident = model_id(again)  # (random features here: the id is not the saved model's)
    assert fold_batchnorm(again) > 0 and model_id(again) == ident
    with pytest.raises(ValueError, match="already has semantic"):
        add_semantic(sem, 2)


def test_semantic_features_reach_the_cache_the_imprint_and_the_robot(tmp_path):
    """The fine-tuning cache carries both parts; the imprint weighs them alike however large the box
    head's outputs are; a head of the semantic model applies to the robot's semantic model only."""
    from shared.detection.fewshot import cache_image, imprint
    from shared.detection.headsync import HeadRejected, apply_head, head_message
    from shared.detection.model import add_semantic

    torch.manual_seed(4)
    plain = build_detector(["a"], 1, FPN, backbone_weights=None).eval()
    sem = add_semantic(plain, 2)
    c = cache_image(sem, _photo(), np.array([[40, 30, 110, 80]], np.float32), ["a"])
    rep = FPN.representation_size
    assert c.features.shape[1] == rep + 1280
    pred = last_layer(sem)
    feats = torch.cat([1000 * torch.rand(3, rep), torch.rand(3, 1280)], 1)
    slot = imprint(pred, "ray", feats, torch.cat([1000 * torch.rand(9, rep), torch.rand(9, 1280)], 1))
    w = pred.cls_weight[slot].detach()
    assert w[rep:].norm() > 0.2 * w[:rep].norm()  # the ImageNet part is not swamped by the box head's scale
    ident = model_id(sem)
    applied = apply_head(sem, head_message(pred, 2, ident), ident, current_version=1)
    assert applied.split == rep and "ray" in applied.class_names
    with pytest.raises(HeadRejected, match="do not fit"):
        apply_head(plain, head_message(pred, 2, model_id(plain)), model_id(plain), current_version=1)


@pytest.mark.parametrize("change, message", [
    (dict(semantic=15), "semantic must be"),
    (dict(neck="single", backbone_stride=16, skip_block=14, anchor_sizes=(16, 32, 64, 128, 256), max_size=0),
     "semantic features need neck 'fpn'"),
])
def test_bad_semantic_configs_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        build_detector(["a"], 1, dataclasses.replace(FPN, **{"semantic": 2, **change}), backbone_weights=None)


# ---------------------------------------------------------------------------------------------
# Crop models: the ImageNet part is each of the RPN's best proposals cropped and embedded alone
# (DetectorConfig.crop)
# ---------------------------------------------------------------------------------------------
def _crop_model(seed=5, top=4, size=32):
    from shared.detection.model import add_crop, add_semantic

    torch.manual_seed(seed)
    plain = build_detector(["a", "b"], 2, FPN, backbone_weights=None).eval()
    with torch.no_grad():  # a random MobileNetV2's embeddings are ~1e-9, below fp16 (the cache): lift them
        plain.backbone.features[-1][1].bias.add_(0.5)
    return plain, add_crop(add_semantic(plain, 1), size, top, 0.1)


def test_add_crop_keeps_the_base_detections_and_crops_only_the_best_proposals(tmp_path):
    from shared.detection.model import CropRoIPool, add_crop, sync_crop_need

    plain, crop = _crop_model()
    pool = crop.roi_heads.box_roi_pool
    assert isinstance(pool, CropRoIPool) and pool.top == 4 and crop.config.crop == 32
    img = _photo()
    before, after = detect(plain, img, 0.0), detect(crop, img, 0.0)
    assert before and len(before) == len(after)
    for x, y in zip(before, after):  # base rows are zero on the crop part: the same detections
        assert x.label == y.label and abs(x.score - y.score) < 1e-5 and np.allclose(x.box, y.box, atol=1e-3)
    assert len({model_id(plain), model_id(crop)}) == 2
    # the first `top` proposals get their crop's embedding, the others zeros; crop_rows picks rows
    x = torch.as_tensor(img[:, :, ::-1].copy()).permute(2, 0, 1).float() / 255
    il, _ = crop.transform([x])
    fm = crop.backbone(il.tensors)
    assert "image" in fm and "semantic" not in fm  # block 18 runs on the crops, not on the frame
    boxes = torch.tensor([[10., 10, 60, 50], [0, 0, 127, 127], [30, 40, 90, 100], [5, 5, 20, 30], [50, 20, 120, 90],
                          [60, 60, 100, 100]])
    _, sem = pool(fm, [boxes], il.image_sizes)
    assert (sem[:4].norm(dim=1) > 0).all() and (sem[4:] == 0).all()
    one = pool.embed(il.tensors[:1], boxes[2:3], il.image_sizes[0])
    assert torch.allclose(sem[2], one[0], atol=1e-5)  # each crop is embedded on its own
    _, picked = pool(fm, [boxes], il.image_sizes, crop_rows=[[5]])
    assert (picked[:5] == 0).all() and torch.allclose(picked[5], pool.embed(il.tensors[:1], boxes[5:6],
                                                                               il.image_sizes[0])[0], atol=1e-5)
    # nothing reads the part until a class is taught: the crops are skipped, the detections the same
    assert not sync_crop_need(crop)
    assert [d.score for d in detect(crop, img, 0.0)] == pytest.approx([d.score for d in after], abs=1e-6)
    again = load_checkpoint(save_checkpoint(crop, tmp_path / "crop.pt"), backbone_weights=None)
    assert again.config == crop.config and isinstance(again.roi_heads.box_roi_pool, CropRoIPool)
    with pytest.raises(ValueError, match="already reads crops"):
        add_crop(crop)
    with pytest.raises(ValueError, match="needs a model with semantic"):
        add_crop(plain)


def test_a_mirrored_shot_averages_each_box_with_the_same_box_in_the_mirrored_photo(tmp_path):
    """cache_image(mirror=True) (trainer.mirror_shots): a box's row is the mean of its own and that of the
    same box in the mirrored photo; every other row is the unmirrored cache's."""
    import time

    import cv2

    from services.base.trainer import TrainerCore
    from shared.detection.fewshot import cache_image, mirrored_boxes
    from shared.wire.protocol import Annotation

    assert mirrored_boxes(np.array([[10, 30, 60, 80], [0, 0, 160, 5]]), 160).tolist() == [[100, 30, 150, 80],
                                                                                         [0, 0, 160, 5]]
    _, crop = _crop_model(top=3)
    img = _photo()
    box = np.array([[10, 30, 60, 80]], np.float32)
    plain = cache_image(crop, img, box, ["ray"])
    mirrored = cache_image(crop, img, box, ["ray"], mirror=True)
    other = cache_image(crop, np.ascontiguousarray(img[:, ::-1]), mirrored_boxes(box, 160), ["ray"])
    assert mirrored.n_gt == 1 and torch.equal(mirrored.proposals, plain.proposals)
    assert torch.equal(mirrored.features[:-1], plain.features[:-1]) and torch.equal(mirrored.matched, plain.matched)
    assert torch.equal(mirrored.reg_targets, plain.reg_targets)
    want = (plain.gt_features().float() + other.gt_features().float()) / 2
    assert torch.allclose(mirrored.gt_features().float(), want, atol=1e-4)
    none = np.zeros((0, 4), np.float32)  # no box: nothing to mirror
    assert torch.equal(cache_image(crop, img, none, [], mirror=True).features, cache_image(crop, img, none, []).features)
    # the trainer caches an annotation so with trainer.mirror_shots (lossless file: the same pixels)
    cv2.imwrite(str(tmp_path / "s.png"), img)
    core = TrainerCore(crop, None, tmp_path, mirror_shots=True)
    ann = Annotation("m1", "r1", 1, "s.png", 160, 120, [{"box": box[0].tolist(), "label": "ray", "score": 1.0}],
                     time.time())
    assert core.on_annotation("k", ann.encode()) == ["ray"]
    assert torch.equal(core.ft.pool["ann:m1"].features, mirrored.features)


def test_a_published_head_gives_each_taught_row_a_share_of_its_imprint_in_the_imagenet_part(tmp_path):
    """trainer.imprint_blend: the head the robots get has each taught row's ImageNet part blended with the
    imprint of all the class's shots (its box-head part, the other rows and the box regression as fine-tuned);
    the fine-tuning goes on from its own rows; 0 publishes them unchanged; a model without the part is not blended."""
    import time

    import cv2
    import torch.nn.functional as F

    from services.base.trainer import TrainerCore
    from services.robot.detector import OnboardDetector
    from shared.config import ConfigError
    from shared.detection.fewshot import blend_imprint, class_imprints, imprint_weight
    from shared.wire.protocol import Annotation

    _, crop = _crop_model(top=3)
    for i, seed in enumerate((0, 1)):
        cv2.imwrite(str(tmp_path / f"s{i}.png"), _photo(seed=seed))
    core = TrainerCore(copy.deepcopy(crop), None, tmp_path, idle_after_iters=20, imprint_blend=0.3)
    for i, box in enumerate(([10, 30, 60, 80], [70, 20, 140, 90])):
        ann = Annotation(f"b{i}", "r1", 1, f"s{i}.png", 160, 120, [{"box": box, "label": "ray", "score": 1.0}],
                         time.time())
        assert core.on_annotation("k", ann.encode()) is not None
    assert core.train(30.0) == 20
    pred, slot, sp = core.predictor, core.predictor.slot_of("ray"), core.predictor.split
    with torch.no_grad():  # a row that fine-tuning turned away from its imprint (20 steps on this tiny model do not)
        pred.cls_weight[slot, sp:] = torch.randn(pred.in_features - sp, generator=torch.Generator().manual_seed(0))
    before = pred.cls_weight.detach().clone()
    head = core.head_predictor()
    assert torch.equal(pred.cls_weight, before)  # the fine-tuned rows stay the trainer's own
    shots = [c for c in core.ft.pool.values() if c.kind == "novel"]
    assert len(shots) == 2
    w = imprint_weight(torch.cat([c.gt_features("ray") for c in shots]),
                       torch.cat([c.background_features() for c in shots]), pred.normalized)
    assert torch.allclose(class_imprints(shots, ["ray", "eel"], pred)["ray"], w) and "eel" not in class_imprints(shots, ["eel"], pred)
    row = F.normalize(before[slot], dim=0)
    want = torch.cat([row[:sp], 0.7 * row[sp:] + 0.3 * w[sp:]])
    assert torch.allclose(F.normalize(head.cls_weight[slot].detach(), dim=0), F.normalize(want, dim=0), atol=1e-5)
    assert F.cosine_similarity(head.cls_weight[slot, sp:], before[slot, sp:], dim=0) < 0.99  # it did change
    others = [i for i in range(pred.num_slots) if i != slot]
    assert torch.equal(head.cls_weight[others], before[others])
    assert torch.equal(head.bbox_pred.weight, pred.bbox_pred.weight)
    # the robots get that head, its threshold calibrated for it
    robot = OnboardDetector(copy.deepcopy(crop), "r1", score_thresh=0.0)
    assert robot.on_head("head", core.next_head())
    got = last_layer(robot.model).cls_weight[last_layer(robot.model).slot_of("ray")].detach()
    assert torch.allclose(F.normalize(got, dim=0), F.normalize(want, dim=0), atol=2e-3)
    # 0: as fine-tuned; a model without an ImageNet part: nothing to blend
    assert torch.equal(blend_imprint(pred, {"ray": w}, 0.0).cls_weight, pred.cls_weight)
    plain = last_layer(build_detector(["a"], 1, FPN, backbone_weights=None))
    assert torch.equal(blend_imprint(plain, {"a": torch.ones(plain.in_features)}, 0.5).cls_weight, plain.cls_weight)
    with pytest.raises(ValueError, match="share"):
        blend_imprint(pred, {"ray": w}, 1.5)
    with pytest.raises(ConfigError, match="imprint_blend"):
        TrainerCore(copy.deepcopy(crop), None, tmp_path, imprint_blend=-0.1)


def test_a_taught_class_reads_the_crops_in_the_cache_the_eval_and_on_the_robot(tmp_path):
    """The fine-tuning cache crops the image's best proposals and its boxes; an imprinted class makes
    the detector embed crops again; the eval cache gives the full forward pass's detections."""
    import cv2

    from shared.detection.data import LabelledImage, build_eval_cache, predict_from_cache
    from shared.detection.fewshot import cache_image, imprint
    from shared.detection.model import sync_crop_need

    _, crop = _crop_model(top=3)
    img = _photo()
    c = cache_image(crop, img, np.array([[40, 30, 110, 80]], np.float32), ["ray"])
    rep = FPN.representation_size
    sem = c.features[:, rep:].float().norm(dim=1)
    assert (sem[:3] > 0).all() and (sem[3:-1] == 0).all() and sem[-1] > 0  # best 3 proposals + the box
    pred = last_layer(crop)
    imprint(pred, "ray", c.gt_features("ray"), c.background_features())
    assert sync_crop_need(crop) and "ray" in pred.class_names
    path = tmp_path / "p.png"
    cv2.imwrite(str(path), img)
    im = LabelledImage(path, 160, 120, np.zeros((0, 4), np.float32), [])
    det = predict_from_cache(crop, build_eval_cache(crop, [im], progress=False))[0]
    with torch.inference_mode():
        full = crop([torch.from_numpy(img[:, :, ::-1].copy()).permute(2, 0, 1).float() / 255])[0]
    ray = pred.slot_of("ray")
    assert (full["labels"] == ray).any()  # the imprinted class scores on its own image's crops
    assert torch.allclose(det["boxes"], full["boxes"], atol=1e-3) and torch.allclose(det["scores"], full["scores"], atol=1e-4)


def test_spread_first_puts_the_best_that_an_nms_keeps_first_and_keeps_every_box():
    from shared.detection.model import spread_first

    boxes = torch.tensor([[0., 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60], [2, 0, 12, 10], [80, 0, 90, 10]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6, 0.5])
    b, s = spread_first(boxes, scores, 0.5, 2)
    # boxes 1 and 3 overlap box 0 at IoU > 0.5: the two spread rows are boxes 0 and 2, the rest follow in order
    assert b.tolist() == boxes[[0, 2, 1, 3, 4]].tolist() and s.tolist() == scores[[0, 2, 1, 3, 4]].tolist()
    b, _ = spread_first(boxes, scores, 0.5, 10)  # fewer survivors than asked: they lead, nothing is lost
    assert b.tolist() == boxes[[0, 2, 4, 1, 3]].tolist()
    for iou, top in ((1.0, 2), (0.5, 0)):  # off
        assert spread_first(boxes, scores, iou, top)[0] is boxes


def _same_base_model(crop, converted, field: str) -> None:
    """A crop model converted to crop other rows: a new model id (a field that models from before lack, so
    they keep theirs) and, with no class taught, the same detections (base rows do not read the crops)."""
    assert model_id(converted) != model_id(crop) and field not in crop.config.to_dict()
    img = _photo()
    before, after = detect(crop, img, 0.0), detect(converted, img, 0.0)
    assert before and [(d.label, round(d.score, 5)) for d in before] == [(d.label, round(d.score, 5)) for d in after]


def test_spread_crops_crops_more_objects_with_the_same_proposals_and_base_detections(tmp_path):
    from torchvision.ops import box_iou

    from shared.detection.fewshot import frozen_forward
    from shared.detection.model import spread_crops

    _, crop = _crop_model(top=8)
    spread = spread_crops(crop, 0.3)
    assert spread.config.crop_nms == 0.3
    _same_base_model(crop, spread, "crop_nms")
    img = _photo()
    _, _, p0, _ = frozen_forward(crop, img)
    _, _, p1, _ = frozen_forward(spread, img)
    # the same proposals, reordered: the 8 cropped rows overlap each other at IoU <= 0.3 (the best 8 did not)
    assert sorted(map(tuple, p0.tolist())) == sorted(map(tuple, p1.tolist()))
    assert float(box_iou(p1[:8], p1[:8]).fill_diagonal_(0).max()) <= 0.3 + 1e-6
    assert float(box_iou(p0[:8], p0[:8]).fill_diagonal_(0).max()) > 0.3
    again = load_checkpoint(save_checkpoint(spread, tmp_path / "s.pt"), backbone_weights=None)
    assert again.config == spread.config and again.rpn.spread_iou == 0.3 and again.rpn.spread_top == 8
    with pytest.raises(ValueError, match="reads crops"):
        spread_crops(_crop_model()[0])
    with pytest.raises(ValueError, match="IoU"):
        spread_crops(crop, 0.0)


def test_guided_crop_rows_are_the_rpn_s_first_then_what_the_taught_classes_score_highest():
    from shared.detection.model import CosineBoxPredictor, crop_slots, guided_crop_rows

    pred = CosineBoxPredictor(8, ["a"], novel_capacity=2, split=4)
    head = torch.rand(10, 4) * 0.1
    head[:, 3] = 1.0                      # every proposal looks like the base class ...
    head[[5, 8], 0] = 3.0                 # ... but two look like the taught class
    with torch.no_grad():
        pred.cls_weight.zero_()
        pred.cls_weight[0, 2] = 1.0       # background
        pred.cls_weight[1, 3] = 1.0       # base class "a": zero on the ImageNet part
    assert guided_crop_rows(pred, head, 3, 2).tolist() == [0, 1, 2]  # nothing taught: the RPN's first
    pred.add_class("ray", torch.tensor([1.0, 0, 0, 0, 0.5, 0.5, 0, 0]))
    assert crop_slots(pred).tolist() == [pred.slot_of("ray")]
    assert guided_crop_rows(pred, head, 3, 2).tolist() == [0, 5, 8]
    every = guided_crop_rows(pred, head, 3, 3)  # all guided: the two and the next best, none by the RPN's order
    assert len(every) == 3 and {5, 8} <= set(every.tolist())
    assert guided_crop_rows(pred, head, 3, 0).tolist() == [0, 1, 2]
    assert guided_crop_rows(pred, head[:2], 3, 2).tolist() == [0, 1]  # fewer proposals than crops: all
    x = torch.cat([head, torch.zeros(10, 4)], 1)  # head_part_logits is forward on a zero ImageNet part
    assert torch.allclose(pred.head_part_logits(head), pred(x)[0], atol=1e-5)


def test_a_guided_model_crops_where_the_taught_class_is_and_every_cache_sees_what_the_robot_does(tmp_path):
    import cv2

    from shared.detection.calibrate import Calibration, detector_rows, photo_scores
    from shared.detection.data import LabelledImage, build_eval_cache, predict_from_cache
    from shared.detection.fewshot import cache_image, frozen_forward, imprint
    from shared.detection.model import PendingCrops, guide_crops, guided_crop_rows, robot_view, sync_crop_need

    _, crop = _crop_model(top=4)
    guided = guide_crops(crop, 3)
    assert guided.config.crop_guide == 3
    _same_base_model(crop, guided, "crop_guide")
    img = _photo()
    assert robot_view(crop) is None and robot_view(guided) is not None
    c = cache_image(guided, img, np.array([[40, 30, 110, 80]], np.float32), ["ray"])
    rep = FPN.representation_size
    sem = c.features[:, rep:].float().norm(dim=1)
    assert (sem[:4] > 0).all() and (sem[4:-1] == 0).all()  # a training image: the RPN's best 4 and its box
    pred = last_layer(guided)
    imprint(pred, "ray", c.gt_features("ray"), c.background_features())
    assert sync_crop_need(guided)
    # the robot: the pool's crops wait for the box head, then go where guided_crop_rows says
    fm, il, props, _ = frozen_forward(guided, img)
    pool, head = guided.roi_heads.box_roi_pool, guided.roi_heads.box_head
    pooled, pending = pool(fm, [props], il.image_sizes)
    assert isinstance(pending, PendingCrops)
    with torch.inference_mode():
        part = torch.nn.functional.relu(head.fc7(torch.nn.functional.relu(head.fc6(pooled.flatten(1)))))
        rows = guided_crop_rows(pred, part, 4, 3)
        sem = pending(part)
    assert len(props) > 4 and rows[0] == 0 and len(rows) == 4
    assert set(torch.where(sem.norm(dim=1) > 0)[0].tolist()) == set(rows.tolist())
    # the eval cache crops every row and predict_from_cache keeps the robot's: the same detections
    path = tmp_path / "p.png"
    cv2.imwrite(str(path), img)
    im = LabelledImage(path, 160, 120, np.zeros((0, 4), np.float32), [])
    det = predict_from_cache(guided, build_eval_cache(guided, [im], progress=False))[0]
    with torch.inference_mode():
        full = guided([torch.from_numpy(img[:, :, ::-1].copy()).permute(2, 0, 1).float() / 255])[0]
    assert (full["labels"] == pred.slot_of("ray")).any()
    assert torch.allclose(det["boxes"], full["boxes"], atol=1e-3) and torch.allclose(det["scores"], full["scores"], atol=1e-4)
    # the calibration photos too: their best score of the class is the robot's
    rows_all = detector_rows(guided, img)
    assert (rows_all[:, rep:].float().norm(dim=1) > 0).all()
    best = float(full["scores"][full["labels"] == pred.slot_of("ray")].max())
    assert float(photo_scores(pred, [rows_all], [pred.slot_of("ray")], robot_view(guided))[0, 0]) == pytest.approx(best, abs=1e-3)
    cal = Calibration(false_alarms=0.0, floor=0.0, min_images=1, view=robot_view(guided))
    cal.add(rows_all)
    assert cal.thresholds(pred, ["ray"])["ray"] == pytest.approx(min(1.0, best + 1e-4), abs=1e-3)
    again = load_checkpoint(save_checkpoint(guided, tmp_path / "g.pt"), backbone_weights=None)
    assert again.config == guided.config and again.roi_heads.box_roi_pool.guide == 3
    with pytest.raises(ValueError, match="reads crops"):
        guide_crops(_crop_model()[0], 2)
    with pytest.raises(ValueError, match="0..crop_top"):
        guide_crops(crop, 5)


@pytest.mark.parametrize("change, message", [
    (dict(crop=64, crop_nms=0.0), "crop needs"), (dict(crop=64, crop_nms=1.5), "crop needs"),
    (dict(crop=16), "crop needs"), (dict(crop=300), "crop needs"), (dict(crop=64, crop_top=0), "crop needs"),
    (dict(crop=64, crop_context=2.0), "crop needs"), (dict(crop=64, semantic=0), "crop needs"),
    (dict(crop=64, crop_top=4, crop_guide=5), "crop needs"), (dict(crop=64, crop_guide=-1), "crop needs"),
    (dict(crop_guide=2), "needs a crop model"),
])
def test_bad_crop_configs_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        build_detector(["a"], 1, dataclasses.replace(FPN, **{"semantic": 1, **change}), backbone_weights=None)


def test_the_robot_crops_once_a_head_teaches_a_class_and_says_so_in_its_status():
    from services.robot.detector import OnboardDetector
    from shared.detection.fewshot import cache_image, imprint
    from shared.detection.headsync import head_message
    from shared.wire.protocol import Status, decode, encode

    _, crop = _crop_model(top=3)
    robot = OnboardDetector(copy.deepcopy(crop), "r1", 0.0)
    assert robot.counters()["crops"] == 0 and not robot.model.roi_heads.box_roi_pool.wanted
    c = cache_image(crop, _photo(), np.array([[40, 30, 110, 80]], np.float32), ["ray"])
    pred = copy.deepcopy(last_layer(crop))
    imprint(pred, "ray", c.gt_features("ray"), c.background_features())
    assert robot.on_head("airint/model/head", encode(head_message(pred, 1, robot.model_id)))
    assert robot.counters()["crops"] == 1 and robot.model.roi_heads.box_roi_pool.wanted
    status = Status("r1", "detector", 1.0, 1.0, robot.counters())  # the counters go out as the service's status
    assert decode(Status, encode(status)).counters["crops"] == 1
