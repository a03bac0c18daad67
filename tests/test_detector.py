"""The detector's parts: cosine last layer, growth, model id, checkpoint round trip."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from shared.detection.model import (UNUSED_LOGIT, CosineBoxPredictor, DetectorConfig, build_detector, detect,
                             freeze_all_but_last_layer, last_layer, load_checkpoint, model_id, save_checkpoint)

torch.set_num_threads(1)
SMALL = DetectorConfig(input_size=128, rpn_post_nms_test=50, rpn_post_nms_train=64)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build_detector(["a", "b"], novel_capacity=2, config=SMALL, backbone_weights=None).eval()


def test_cosine_logits_are_scaled_cosines_and_unused_slots_never_win():
    torch.manual_seed(0)
    p = CosineBoxPredictor(8, ["a", "b"], novel_capacity=3, scale=20.0)
    x = torch.randn(5, 8)
    logits, deltas = p(x)
    cos = F.normalize(x, dim=1) @ F.normalize(p.cls_weight, dim=1).t()
    assert torch.allclose(logits[:, :3], 20 * cos[:, :3], atol=1e-5)
    assert (logits[:, 3:] == UNUSED_LOGIT).all()
    assert deltas.shape == (5, 6 * 4)
    # even a feature identical to an unused slot's weight does not pick it
    x2 = p.cls_weight[4:5].detach().clone()
    assert p(x2)[0].argmax(1).item() != 4
    assert F.softmax(p(x2)[0], 1)[0, 3:].max().item() == 0.0


def test_add_class_fills_free_slots_then_grows():
    p = CosineBoxPredictor(8, ["a"], novel_capacity=1)
    w_a = p.cls_weight[1].detach().clone()
    assert p.add_class("n1") == 2 and p.free_slots() == 0
    slot = p.add_class("n2")  # capacity used up: grows
    assert slot == 3 and p.num_slots > 3 and p.slot_names[:4] == ["__background__", "a", "n1", "n2"]
    assert torch.equal(p.cls_weight[1].detach(), w_a)  # existing weights kept
    assert p.add_class("n1") == 2  # idempotent
    logits, deltas = p(torch.randn(2, 8))
    assert logits.shape == (2, p.num_slots) and deltas.shape == (2, 4 * p.num_slots)
    assert p.class_names == ["a", "n1", "n2"]


def test_freeze_all_but_last_layer(tiny):
    freeze_all_but_last_layer(tiny)
    trainable = {n for n, p in tiny.named_parameters() if p.requires_grad}
    assert trainable and all(n.startswith("roi_heads.box_predictor.") for n in trainable)


def test_model_id_hashes_frozen_parts_only(tiny):
    mid = model_id(tiny)
    with torch.no_grad():
        last_layer(tiny).cls_weight.add_(1.0)
    assert model_id(tiny) == mid
    with torch.no_grad():
        tiny.backbone.reduce[0].bias.add_(1.0)
    assert model_id(tiny) != mid
    with torch.no_grad():
        tiny.backbone.reduce[0].bias.sub_(1.0)


def test_checkpoint_round_trip_keeps_id_and_outputs(tiny, tmp_path):
    path = save_checkpoint(tiny, tmp_path / "m.pt", dtype=torch.float32)
    back = load_checkpoint(path, backbone_weights=tiny.backbone.features)
    assert model_id(back) == model_id(tiny)
    assert last_layer(back).slot_names == last_layer(tiny).slot_names
    img = (np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)
    a = detect(tiny, img, 0.0)
    b = detect(back, img, 0.0)
    assert [d.label for d in a] == [d.label for d in b]


def test_tuned_backbone_blocks_travel_in_the_checkpoint(tiny, tmp_path):
    """Base training's second stage tunes the last MobileNetV2 stage: those blocks are stored (the
    earlier ones still come from the ImageNet weights), loaded over them and hashed into the id."""
    import copy

    imagenet = copy.deepcopy(tiny.backbone.features)       # what a fresh load would fetch
    model = copy.deepcopy(tiny)
    with torch.no_grad():
        model.backbone.features[14].conv[0][0].weight.mul_(1.5)
        model.backbone.features[3].conv[0][0].weight.mul_(1.5)   # below the tuned blocks: not stored
    model.tuned_from = 14
    path = save_checkpoint(model, tmp_path / "tuned.pt", dtype=torch.float32)
    stored = torch.load(path, weights_only=True)["state"]
    assert any(k.startswith("backbone.features.14.") for k in stored)
    assert any(k.startswith("backbone.features.18.") for k in stored)
    assert not any(k.startswith("backbone.features.13.") or k.startswith("backbone.features.3.") for k in stored)
    back = load_checkpoint(path, backbone_weights=copy.deepcopy(imagenet))
    assert back.tuned_from == 14
    assert torch.equal(back.backbone.features[14].conv[0][0].weight, model.backbone.features[14].conv[0][0].weight)
    assert torch.equal(back.backbone.features[3].conv[0][0].weight, imagenet[3].conv[0][0].weight)
    assert model_id(back) != model_id(tiny)
    # a file that says it holds tuned blocks but lacks one is refused, not silently ImageNet
    blob = torch.load(path, weights_only=True)
    blob["state"] = {k: v for k, v in blob["state"].items() if not k.startswith("backbone.features.15.")}
    torch.save(blob, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match="does not fit"):
        load_checkpoint(tmp_path / "broken.pt", backbone_weights=copy.deepcopy(imagenet))


def test_fp16_checkpoint_is_small(tiny, tmp_path):
    path = save_checkpoint(tiny, tmp_path / "m16.pt")
    n_params = sum(v.numel() for k, v in tiny.state_dict().items() if not k.startswith("backbone.features."))
    assert path.stat().st_size < n_params * 2 + 200_000


def test_committed_checkpoint_matches_its_model_card():
    import hashlib
    import re

    from shared.paths import base_checkpoint
    from shared.vision.weights import weights_path

    ckpt = base_checkpoint()
    card = ckpt.with_suffix(".md")
    if not ckpt.exists() or not weights_path().exists():
        pytest.skip("no committed checkpoint or no ImageNet weights in the cache")
    assert ckpt.stat().st_size <= 30 * 1024 * 1024
    text = card.read_text()
    assert hashlib.sha256(ckpt.read_bytes()).hexdigest() in text
    model = load_checkpoint(ckpt)
    assert f"`{model_id(model)}`" in text
    assert last_layer(model).class_names == ["fish", "jellyfish", "penguin", "shark"]
    assert re.search(r"mean \*\*\d+\.\d / \d+\.\d\*\*", text)


def test_train_base_writes_a_loadable_checkpoint_and_card(tmp_path):
    """A few iterations on a few photos: the real training path end to end (checkpoint, card, AP)."""
    import hashlib

    from shared.paths import aquarium_dir
    from shared.vision.weights import weights_path
    from cli.main import main as airint

    def train_base(argv):
        return airint(["train-base", *argv])

    if not weights_path().exists() or not (aquarium_dir() / "train").is_dir():
        pytest.skip("needs the ImageNet weights (make setup) and the aquarium data set")
    out = tmp_path / "m.pt"
    assert train_base(["--max-images", "4", "--iters", "3", "--batch", "2", "--input-size", "128",
                       "--out", str(out)]) == 0
    model = load_checkpoint(out)
    assert last_layer(model).class_names == ["fish", "jellyfish", "penguin", "shark"]
    card = (tmp_path / "m.md").read_text()
    assert hashlib.sha256(out.read_bytes()).hexdigest() in card and f"`{model_id(model)}`" in card
    assert "adamw" in card
    # the second stage: the last MobileNetV2 stage trains too, starting from the first stage's model
    out2 = tmp_path / "m2.pt"
    assert train_base(["--max-images", "4", "--iters", "2", "--batch", "2", "--init", str(out), "--tune-from", "14",
                       "--schedule", "cosine", "--lr", "1e-4", "--out", str(out2), "--card", str(tmp_path / "M2.md")]) == 0
    tuned = load_checkpoint(out2)
    assert tuned.tuned_from == 14 and model_id(tuned) != model_id(model)
    assert not torch.equal(tuned.backbone.features[14].conv[0][0].weight, model.backbone.features[14].conv[0][0].weight)
    assert torch.equal(tuned.backbone.features[13].conv[0][0].weight, model.backbone.features[13].conv[0][0].weight)
    # the second stage keeps the first's 1x1 reduction and trains the heads
    assert all(torch.equal(a, b) for a, b in zip(tuned.backbone.reduce.parameters(), model.backbone.reduce.parameters()))
    assert not torch.equal(tuned.roi_heads.box_head.fc6.weight, model.roi_heads.box_head.fc6.weight)
    card2 = (tmp_path / "M2.md").read_text()
    assert "two stages" in card2 and hashlib.sha256(out.read_bytes()).hexdigest()[:16] in card2
    with pytest.raises(SystemExit, match="--init"):
        train_base(["--max-images", "4", "--iters", "2", "--tune-from", "14", "--out", str(tmp_path / "x.pt")])
    assert "their images stay as background" in card
    # four photos are not the Makefile's recipe: both stages' commands say so, and no make target is claimed
    assert "make base-model-single" not in card2 and card2.split("Reproduce:")[1].count("--max-images 4") == 2
    # --other-images drop: the card says so and gives the commands, not the Makefile's recipe
    assert train_base(["--max-images", "4", "--iters", "2", "--batch", "2", "--input-size", "128", "--no-eval",
                       "--other-images", "drop", "--out", str(tmp_path / "d.pt"), "--card", str(tmp_path / "D.md")]) == 0
    card3 = (tmp_path / "D.md").read_text()
    assert "were left out (`--other-images drop`)" in card3 and "make base-model" not in card3
    assert "--other-images drop" in card3


def test_a_cards_reproduce_line_names_a_make_target_only_for_the_default_data():
    """A two-stage card says `make TARGET` only where the Makefile's recipe trains it: the default data set, base
    classes, splits, every photo, seed 0. Any other run gets both stages' commands with the flags that chose
    its data (a card for another split once said `make base-model`, which trains the default one)."""
    from shared.paths import DEFAULT_BASE_CLASSES, aquarium_dir
    from training.base import two_stages

    s1 = {"iters": 2400, "batch": 4, "optimizer": "adamw", "lr": 0.001, "reduce": "pca", "threads": 2,
          "sha256": "0" * 64, "base_classes": DEFAULT_BASE_CLASSES.split(","), "dataset": str(aquarium_dir()),
          "train_splits": "train", "max_images": 0, "seed": 0, "other_images": "background"}
    r = {**s1, "tune_from": 14, "schedule": "cosine", "iters": 1500, "lr": 0.0001}
    _, reproduce = two_stages(s1, r, "", "", "base-model-single")
    assert reproduce.startswith("`make base-model-single` (= `airint train-base --iters 2400")
    for change, flag in [({"base_classes": ["fish", "shark"]}, "--base fish,shark"), ({"seed": 3}, "--seed 3"),
                         ({"base_classes": ["fish", "traffic light"]}, "--base 'fish,traffic light'"),
                         ({"dataset": "/elsewhere/data"}, "--dataset /elsewhere/data"),
                         ({"train_splits": "train,valid"}, "--train-splits train,valid"),
                         ({"max_images": 4}, "--max-images 4"), ({"other_images": "drop"}, "--other-images drop")]:
        _, reproduce = two_stages({**s1, **change}, {**r, **change}, "", "", "base-model-single")
        assert "make" not in reproduce and reproduce.count(flag) == 2, change


def test_base_training_can_leave_out_the_photos_of_other_classes():
    """--other-images drop: no training photo shows a class outside the base ones; background keeps them all."""
    from shared.detection.data import load_split
    from shared.paths import aquarium_dir
    from training.base import training_photos

    if not (aquarium_dir() / "train").is_dir():
        pytest.skip("needs the aquarium data set")
    base = ["fish", "jellyfish", "penguin", "shark"]
    everything, _ = load_split(str(aquarium_dir()), ["train"])
    kept, _ = training_photos(str(aquarium_dir()), ["train"], base, "background")
    dropped, _ = training_photos(str(aquarium_dir()), ["train"], base, "drop")
    assert len(kept) == len(everything) and all(set(im.labels) <= set(base) for im in kept)
    showing_other = {im.path for im in everything if set(im.labels) - set(base)}
    assert showing_other and {im.path for im in dropped} == {im.path for im in everything} - showing_other
    # the base boxes of the photos that stay are all there
    by_path = {im.path: im for im in everything}
    assert all(len(im.labels) == len(by_path[im.path].labels) for im in dropped)
    with pytest.raises(ValueError, match="other_images"):
        training_photos(str(aquarium_dir()), ["train"], base, "keep")


def test_base_training_refuses_a_data_set_with_no_photo_left(tmp_path):
    """Every photo shows a non-base class: --other-images drop says so instead of training on nothing."""
    import cv2

    from cli.main import main as airint

    def train_base(argv):
        return airint(["train-base", *argv])

    (tmp_path / "data.yaml").write_text("names: ['crab', 'eel']\n")
    (tmp_path / "train" / "images").mkdir(parents=True)
    (tmp_path / "train" / "labels").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "train" / "images" / "a.jpg"), np.full((64, 64, 3), 128, np.uint8))
    (tmp_path / "train" / "labels" / "a.txt").write_text("0 0.5 0.5 0.2 0.2\n1 0.3 0.3 0.2 0.2\n")
    with pytest.raises(SystemExit, match="no training photos"):
        train_base(["--dataset", str(tmp_path), "--base", "crab", "--other-images", "drop", "--out",
                    str(tmp_path / "m.pt")])


def test_folded_batchnorms_give_the_same_boxes_and_keep_the_model_id(tmp_path):
    """The robot's detector folds the frozen features' BatchNorms into their convs: same detections
    (to float rounding), same model id (heads trained at the base still apply), no saving."""
    import copy

    from services.robot.detector import OnboardDetector
    from shared.detection.model import fold_batchnorm, save_checkpoint
    from shared.detection.headsync import apply_head, head_message

    torch.manual_seed(0)
    model = build_detector(["a", "b"], novel_capacity=2, config=SMALL, backbone_weights=None).eval()
    g = torch.Generator().manual_seed(1)
    bns = [m for m in model.backbone.features.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():  # statistics that are not the identity, so folding has work to do
        for bn in bns:
            bn.running_mean.copy_(torch.randn(bn.num_features, generator=g) * 0.1)
            bn.running_var.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
            bn.weight.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
            bn.bias.copy_(torch.randn(bn.num_features, generator=g) * 0.1)
    img = (np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)
    before, ident = detect(model, img, 0.0), model_id(model)
    folded = copy.deepcopy(model)
    assert fold_batchnorm(folded) == len(bns) > 0
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.backbone.features.modules())
    assert fold_batchnorm(folded) == 0                      # once is enough
    after = detect(folded, img, 0.0)
    assert len(after) == len(before) > 0
    for a, b in zip(before, after):
        assert a.label == b.label and abs(a.score - b.score) < 1e-4
        assert np.allclose(a.box, b.box, atol=1e-2)
    assert model_id(folded) == ident
    apply_head(folded, head_message(model.roi_heads.box_predictor, 1, ident), ident, 0)  # accepted
    with pytest.raises(ValueError, match="inference only"):
        save_checkpoint(folded, tmp_path / "x.pt")
    robot = OnboardDetector(copy.deepcopy(model), "r1", 0.0)
    assert robot.model_id == ident
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in robot.model.backbone.features.modules())


def test_robot_side_proposals_change_the_rpn_not_the_model_id():
    from services.robot.detector import OnboardDetector

    torch.manual_seed(0)
    model = build_detector(["a", "b"], novel_capacity=2, config=SMALL, backbone_weights=None).eval()
    before = model_id(model)
    kept = OnboardDetector(model, "r1", 0.0)
    assert kept.proposals == SMALL.rpn_post_nms_test
    more = OnboardDetector(model, "r1", 0.0, proposals=120)
    assert more.proposals == 120 and model.rpn._post_nms_top_n["testing"] == 120
    assert model.rpn._pre_nms_top_n["testing"] >= 240
    assert more.model_id == before              # heads trained at the base still apply
    assert more.counters()["proposals"] == 120
    img = (np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)
    detect(model, img, 0.0)                     # runs with the new number
    for bad in (-1, 2.5, True, "600"):
        with pytest.raises(ValueError, match="proposals must be a whole number"):
            OnboardDetector(model, "r1", 0.5, proposals=bad)
