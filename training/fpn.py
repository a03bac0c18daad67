"""``airint train-base --neck fpn``: the multi-scale base detector, trained on cached frozen features.

The ImageNet MobileNetV2 stays frozen, so the maps the pyramid reads (strides 8/16/32,
:meth:`shared.detection.model.FPNBackbone.taps`) are computed once per training copy of a photo
(each scale of ``--scales``, plain and mirrored; every copy but the first colour-jittered) and
kept in memory as fp16. Each iteration then trains the FPN neck, the RPN, the box head and the
last layer on a batch of those, padded per level. That keeps what ImageNet knows intact (the
few-shot work reads those features) and costs about 1.5 s an iteration of 4 photos on two CPU
threads instead of several seconds for whole forward and backward passes.

``--init MODEL.pt --tune-from BLOCK`` is a second stage: it starts from a trained pyramid model
and also tunes MobileNetV2 blocks BLOCK-17 (what the frame's pyramid reads), caching the input
of block BLOCK instead of the taps. The crops a crop model embeds keep ImageNet's own blocks
(:func:`shared.detection.model.keep_imagenet`), so what the new classes are learnt from is not
erased; the tuned blocks go into the checkpoint.

A run survives an interruption: every ``--checkpoint-every`` iterations (and on Ctrl-C) the
trainable weights, the optimizer, the sampling order and the random states go to
``OUT.resume`` (written whole, then renamed); ``--resume`` continues from there with the same
settings, and the finished run deletes it. The cache is rebuilt on resume (the same seed gives
the same copies).
"""
from __future__ import annotations

import hashlib
import random
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torchvision.models.detection.image_list import ImageList

from shared.detection.data import ProgressBar, transformed_sample
from shared.detection.model import (FPN_TAPS, CosineBoxPredictor, DetectorConfig, FPNBackbone, build_detector,
                                    imagenet_features, keep_imagenet, last_layer, load_checkpoint, read_bgr,
                                    stored_key)
from training.loop import lr_schedule, take_step

#: Key of a tuning run's cached map: the input of the first tuned block.
TUNED_INPUT = "in"
#: The settings a resumed run must share with the run it continues.
RESUME_SETTINGS = ("base", "iters", "batch", "lr", "optimizer", "schedule", "input_size", "max_size", "fpn_channels",
                   "scales", "color_jitter", "seed", "train_splits", "other_images", "max_images", "dataset",
                   "init", "tune_from")


def fpn_config(args) -> DetectorConfig:
    """The detector ``--neck fpn`` trains: aspect kept (short side ``--input-size``), one anchor size a level."""
    return DetectorConfig(neck="fpn", backbone_stride=32, skip_block=0, input_size=args.input_size,
                          max_size=args.max_size or round(args.input_size * 4 / 3), fpn_channels=args.fpn_channels,
                          anchor_sizes=(16, 32, 64, 128))


def color_jitter(bgr: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Brightness, contrast and saturation each scaled by a factor in [1 - strength, 1 + strength]."""
    b, c, s = rng.uniform(1 - strength, 1 + strength, 3)
    img = bgr.astype(np.float32) * b
    img = (img - img.mean()) * c + img.mean()
    grey = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_BGR2GRAY).astype(np.float32)[..., None]
    img = grey + (img - grey) * s
    return np.clip(img, 0, 255).astype(np.uint8)


def cached_maps(features, x: torch.Tensor, upto: int = 0) -> "dict[str, torch.Tensor]":
    """What a training copy keeps: the pyramid's taps (``upto = 0``), or with blocks ``upto`` on being
    tuned, the input of block ``upto`` (:data:`TUNED_INPUT`) and the taps before it."""
    if not upto:
        return FPNBackbone._taps(features, x)
    out = {}
    for i in range(upto):
        x = features[i](x)
        if i in FPN_TAPS:
            out[FPN_TAPS[i]] = x
    out[TUNED_INPUT] = x
    return out


def tuned_taps(features, maps: "dict[str, torch.Tensor]", upto: int) -> "dict[str, torch.Tensor]":
    """The pyramid's taps of a batch: those before block ``upto`` as cached, the rest through the tuned blocks."""
    taps = {k: v for k, v in maps.items() if k != TUNED_INPUT}
    x = maps[TUNED_INPUT]
    for i in range(upto, max(FPN_TAPS) + 1):
        x = features[i](x)
        if i in FPN_TAPS:
            taps[FPN_TAPS[i]] = x
    return {name: taps[name] for name in FPN_TAPS.values()}  # level order, as the pyramid expects


def map_strides(features, upto: int = 0) -> "dict[str, int]":
    """The stride of each cached map (what a padded batch's input size follows from)."""
    with torch.no_grad():
        maps = cached_maps(features.eval(), torch.zeros(1, 3, 64, 64), upto)
    return {k: 64 // v.shape[-1] for k, v in maps.items()}


def build_tap_cache(model, images, scales: list[int], color: float, seed: int, log_file=None,
                    upto: int = 0) -> list[tuple]:
    """Per training copy of each photo: ``(maps {name: fp16 (C, h, w)}, (H, W) input size, boxes, labels)``;
    the maps are :func:`cached_maps` (the taps, or with ``upto`` the tuned blocks' input)."""
    rng = np.random.default_rng(seed)
    entries = []
    bar = ProgressBar(len(images) * len(scales) * 2, "feature cache", log=log_file)
    with torch.inference_mode():
        for im in images:
            bgr = read_bgr(im.path)
            for k, (side, flip) in enumerate((s, f) for s in scales for f in (False, True)):
                img = color_jitter(bgr, rng, color) if color and k else bgr
                il, boxes = transformed_sample(model, img, np.asarray(im.boxes, np.float32).reshape(-1, 4), flip, side)
                maps = {name: m[0].to(torch.float16)
                        for name, m in cached_maps(model.backbone.features, il.tensors, upto).items()}
                entries.append((maps, il.image_sizes[0], boxes.clone(), list(im.labels)))
                bar.update()
    bar.close()
    return entries


def batch_maps(entries: list[tuple], strides: "dict[str, int]") -> tuple[dict[str, torch.Tensor], ImageList]:
    """The cached maps of a batch, zero-padded per map to the largest, and the ImageList of their inputs."""
    maps = {}
    for name in entries[0][0]:
        h = max(e[0][name].shape[1] for e in entries)
        w = max(e[0][name].shape[2] for e in entries)
        out = torch.zeros(len(entries), entries[0][0][name].shape[0], h, w)
        for i, e in enumerate(entries):
            m = e[0][name]
            out[i, :, : m.shape[1], : m.shape[2]] = m.float()
        maps[name] = out
    first = next(iter(maps))
    H, W = maps[first].shape[2] * strides[first], maps[first].shape[3] * strides[first]
    # the RPN reads only the tensor's size and the images' sizes: no pixels are needed
    return maps, ImageList(torch.zeros(1, 1, 1, 1).expand(len(entries), 3, H, W), [e[1] for e in entries])


def _resume_path(args) -> Path:
    return Path(args.out).with_name(Path(args.out).name + ".resume")


def _settings(args, base: list[str], dataset: str) -> dict:
    d = {k: getattr(args, k, None) for k in RESUME_SETTINGS}
    d.update(base=list(base), dataset=str(dataset), tune_from=int(getattr(args, "tune_from", 0) or 0))
    if d["init"]:  # the starting model by content, not by path
        d["init"] = hashlib.sha256(Path(d["init"]).read_bytes()).hexdigest()
    return d


def pyramid_from(init, base: list[str], novel_capacity: int):
    """A trained pyramid model (``--init``) as the plain pyramid that base training trains: its
    neck, RPN, box head and background/base rows of the last layer (box head part), without the
    ImageNet part a semantic or crop model adds after training (and adds again at the end)."""
    if init.config.neck != "fpn":
        raise SystemExit(f"--init: a --neck fpn run starts from a pyramid model, this one has neck {init.config.neck!r}")
    old = last_layer(init)
    if old.class_names != list(base):
        raise SystemExit(f"--init has the base classes {old.class_names}, not {list(base)}")
    cfg = replace(init.config, **{k: DetectorConfig.LATER_FIELDS[k]  # the values of a model without that part
                                  for k in ("semantic", "crop", "crop_top", "crop_context", "crop_nms",
                                            "crop_guide")})
    model = build_detector(base, novel_capacity, cfg, backbone_weights=init.backbone.features,
                           imagenet=imagenet_features(init))
    state = {k: v for k, v in init.state_dict().items() if not k.startswith("roi_heads.box_predictor.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("roi_heads.box_predictor.")]
    if missing or unexpected:  # a crop or semantic part has no parameters, so only the last layer differs
        raise SystemExit(f"--init: the model does not fit a plain pyramid (missing {missing[:3]}, unexpected {unexpected[:3]})")
    pred: CosineBoxPredictor = last_layer(model)
    used = 1 + len(base)  # background and the base classes, in the same slots
    with torch.no_grad():
        pred.cls_weight[:used] = old.cls_weight[:used, : pred.in_features]
        pred.bbox_pred.weight[: 4 * used] = old.bbox_pred.weight[: 4 * used]
        pred.bbox_pred.bias[: 4 * used] = old.bbox_pred.bias[: 4 * used]
    model.tuned_from = int(getattr(init, "tuned_from", 0))
    model.meta = dict(getattr(init, "meta", {}))
    return model


def _save_resume(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".partial")
    torch.save(state, tmp)
    tmp.replace(path)


def train_fpn(args, base: list[str], dataset: str, train_imgs, log_file=None):
    """Train the FPN detector; returns ``(model in eval mode, the run's record)``."""
    scales = sorted(set(args.scales or [args.input_size]))
    lr_at = lr_schedule(args)
    tune = int(getattr(args, "tune_from", 0) or 0)
    if getattr(args, "init", None):
        model = pyramid_from(load_checkpoint(args.init), base, args.novel_capacity)
    else:
        model = build_detector(base, args.novel_capacity, fpn_config(args), "local")
    features = model.backbone.features
    if tune:
        if not 1 <= tune <= max(FPN_TAPS):
            raise SystemExit(f"--tune-from must be in 1..{max(FPN_TAPS)} (the blocks the pyramid reads)")
        if not getattr(model, "_imagenet", None):
            keep_imagenet(model)  # while the blocks are still ImageNet's
        model.tuned_from = min(tune, getattr(model, "tuned_from", 0) or tune)  # an --init tuned before keeps its blocks
    trains = [model.backbone.fpn, model.rpn, model.roi_heads] + [features[i] for i in range(tune or len(features),
                                                                                           max(FPN_TAPS) + 1)]
    for p in model.parameters():
        p.requires_grad_(False)
    for part in trains:
        for p in part.parameters():
            p.requires_grad_(True)
    features.eval()  # frozen, BatchNorm statistics of ImageNet
    params = [p for p in model.parameters() if p.requires_grad]
    opt = (torch.optim.SGD(params, lr=args.lr, momentum=0.9, weight_decay=1e-4) if args.optimizer == "sgd"
           else torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4))
    settings = _settings(args, base, dataset)
    resume = _resume_path(args)
    start, order, ema, trained_s = 0, [], None, 0.0
    if args.resume:
        if not resume.exists():
            raise SystemExit(f"--resume: no interrupted run at {resume}")
        try:
            state = torch.load(resume, map_location="cpu", weights_only=False)
        except Exception as e:  # a torn or foreign file: torch raises several types
            raise SystemExit(f"--resume: {resume} is not a resumable run ({type(e).__name__}: {e})") from None
        if not isinstance(state, dict) or state.get("settings") != settings:
            theirs = state.get("settings", {}) if isinstance(state, dict) else {}
            diff = sorted(k for k in settings if theirs.get(k) != settings[k])
            raise SystemExit(f"--resume: {resume} was made with other settings ({', '.join(diff)}); "
                             f"rerun with the same flags, or delete it to start over")
        model.load_state_dict(state["trainable"], strict=False)
        opt.load_state_dict(state["optimizer"])
        start, order, ema, trained_s = state["iteration"], state["order"], state["ema"], state["train_seconds"]
        random.setstate(state["random"])
        torch.set_rng_state(state["torch_random"])
        log_line(log_file, f"resuming at iteration {start} of {args.iters} from {resume}")
    t0 = time.monotonic()
    cache = build_tap_cache(model, train_imgs, scales, args.color_jitter, args.seed, log_file, upto=tune)
    t_cache = time.monotonic() - t0
    strides = map_strides(features, tune)
    slot = {n: i for i, n in enumerate(last_layer(model).slot_names) if n}

    def save_state(it: int) -> None:
        _save_resume(resume, {"settings": settings, "iteration": it, "order": order, "ema": ema,
                              "train_seconds": trained_s + time.monotonic() - t1,
                              "trainable": {k: v for k, v in model.state_dict().items() if stored_key(model, k)},
                              "optimizer": opt.state_dict(), "random": random.getstate(),
                              "torch_random": torch.get_rng_state()})

    model.train()
    features.eval()
    bar = ProgressBar(args.iters, "train-base fpn", log=log_file)
    bar.update(start)
    t1 = time.monotonic()
    it = start
    try:
        for it in range(start, args.iters):
            for g in opt.param_groups:
                g["lr"] = lr_at(it)
            if len(order) < args.batch:
                order += random.sample(range(len(cache)), len(cache))
            batch = [cache[i] for i in order[: args.batch]]  # taken off the order once the step is done
            maps, il = batch_maps(batch, strides)
            targets = [{"boxes": e[2], "labels": torch.tensor([slot[lb] for lb in e[3]], dtype=torch.int64)}
                       for e in batch]
            fm = model.backbone.fpn(tuned_taps(features, maps, tune) if tune else maps)
            proposals, rpn_losses = model.rpn(il, fm, targets)
            _, det_losses = model.roi_heads(fm, proposals, il.image_sizes, targets)
            ema = take_step(opt, {**rpn_losses, **det_losses}, it, ema)
            order = order[args.batch:]
            bar.update(postfix=f"loss {ema:.3f} lr {lr_at(it):.5f}")
            if args.checkpoint_every and (it + 1) % args.checkpoint_every == 0 and it + 1 < args.iters:
                save_state(it + 1)
    except KeyboardInterrupt:
        save_state(it)
        bar.close()
        raise SystemExit(f"interrupted at iteration {it}; continue with the same flags and --resume ({resume})")
    bar.close()
    t_train = trained_s + time.monotonic() - t1
    model.eval()
    resume.unlink(missing_ok=True)
    result = {"neck": "fpn", "iters": args.iters, "batch": args.batch, "lr": args.lr, "optimizer": args.optimizer,
              "schedule": args.schedule, "input_size": model.config.input_size, "max_size": model.config.max_size,
              "fpn_channels": model.config.fpn_channels, "scales": scales, "color_jitter": args.color_jitter,
              "cache_copies": len(cache), "cache_seconds": round(t_cache, 1), "train_seconds": round(t_train, 1),
              "final_loss": ema, "resumed_at": start or None, "tune_from": tune}
    if getattr(args, "init", None):  # the first stage's record, so the card and checkpoint tell the whole recipe
        result["stage1"] = {k: v for k, v in getattr(model, "meta", {}).items() if k != "stage1"}
        result["stage1"]["sha256"] = settings["init"]  # _settings hashed the starting file
    return model, result


def log_line(log_file, text: str) -> None:
    print(text, flush=True)
    if log_file:
        print(text, file=log_file, flush=True)
