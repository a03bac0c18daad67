"""``airint train-base --neck fpn``: the multi-scale base detector, trained on cached frozen features.

The ImageNet MobileNetV2 stays frozen, so the maps the pyramid reads (strides 8/16/32,
:meth:`shared.detection.model.FPNBackbone.taps`) are computed once per training copy of a photo
(each scale of ``--scales``, plain and mirrored; every copy but the first colour-jittered) and
kept in memory as fp16. Each iteration then trains the FPN neck, the RPN, the box head and the
last layer on a batch of those, padded per level. That keeps what ImageNet knows intact (the
few-shot work reads those features) and costs about 1.5 s an iteration of 4 photos on two CPU
threads instead of several seconds for whole forward and backward passes.

A run survives an interruption: every ``--checkpoint-every`` iterations (and on Ctrl-C) the
trainable weights, the optimizer, the sampling order and the random states go to
``OUT.resume`` (written whole, then renamed); ``--resume`` continues from there with the same
settings, and the finished run deletes it. The cache is rebuilt on resume (the same seed gives
the same copies).
"""
from __future__ import annotations

import random
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torchvision.models.detection.image_list import ImageList

from shared.detection.data import ProgressBar, transformed_sample
from shared.detection.model import FPN_TAPS, DetectorConfig, build_detector, last_layer, read_bgr
from training.loop import lr_schedule, take_step

#: Stride of each tapped level (FPN_TAPS' names): what a padded batch's input size follows from.
STRIDES = {"0": 8, "1": 16, "2": 32}
#: The settings a resumed run must share with the run it continues.
RESUME_SETTINGS = ("base", "iters", "batch", "lr", "optimizer", "schedule", "input_size", "max_size", "fpn_channels",
                   "scales", "color_jitter", "seed", "train_splits", "other_images", "max_images", "dataset")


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


def build_tap_cache(model, images, scales: list[int], color: float, seed: int, log_file=None) -> list[tuple]:
    """Per training copy of each photo: ``(maps {level: fp16 (C, h, w)}, (H, W) input size, boxes, labels)``."""
    rng = np.random.default_rng(seed)
    entries = []
    bar = ProgressBar(len(images) * len(scales) * 2, "feature cache", log=log_file)
    with torch.inference_mode():
        for im in images:
            bgr = read_bgr(im.path)
            for k, (side, flip) in enumerate((s, f) for s in scales for f in (False, True)):
                img = color_jitter(bgr, rng, color) if color and k else bgr
                il, boxes = transformed_sample(model, img, np.asarray(im.boxes, np.float32).reshape(-1, 4), flip, side)
                maps = {name: m[0].to(torch.float16) for name, m in model.backbone.taps(il.tensors).items()}
                entries.append((maps, il.image_sizes[0], boxes.clone(), list(im.labels)))
                bar.update()
    bar.close()
    return entries


def batch_maps(entries: list[tuple]) -> tuple[dict[str, torch.Tensor], ImageList]:
    """The cached maps of a batch, zero-padded per level to the largest, and the ImageList of their inputs."""
    maps = {}
    for name in FPN_TAPS.values():
        h = max(e[0][name].shape[1] for e in entries)
        w = max(e[0][name].shape[2] for e in entries)
        out = torch.zeros(len(entries), entries[0][0][name].shape[0], h, w)
        for i, e in enumerate(entries):
            m = e[0][name]
            out[i, :, : m.shape[1], : m.shape[2]] = m.float()
        maps[name] = out
    H, W = maps["0"].shape[2] * STRIDES["0"], maps["0"].shape[3] * STRIDES["0"]
    # the RPN reads only the tensor's size and the images' sizes: no pixels are needed
    return maps, ImageList(torch.zeros(1, 1, 1, 1).expand(len(entries), 3, H, W), [e[1] for e in entries])


def _resume_path(args) -> Path:
    return Path(args.out).with_name(Path(args.out).name + ".resume")


def _settings(args, base: list[str], dataset: str) -> dict:
    d = {k: getattr(args, k, None) for k in RESUME_SETTINGS}
    d.update(base=list(base), dataset=str(dataset))
    return d


def _save_resume(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".partial")
    torch.save(state, tmp)
    tmp.replace(path)


def train_fpn(args, base: list[str], dataset: str, train_imgs, log_file=None):
    """Train the FPN detector; returns ``(model in eval mode, the run's record)``."""
    scales = sorted(set(args.scales or [args.input_size]))
    lr_at = lr_schedule(args)
    model = build_detector(base, args.novel_capacity, fpn_config(args), "local")
    features = model.backbone.features
    trains = [model.backbone.fpn, model.rpn, model.roi_heads]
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
    cache = build_tap_cache(model, train_imgs, scales, args.color_jitter, args.seed, log_file)
    t_cache = time.monotonic() - t0
    slot = {n: i for i, n in enumerate(last_layer(model).slot_names) if n}

    def save_state(it: int) -> None:
        _save_resume(resume, {"settings": settings, "iteration": it, "order": order, "ema": ema,
                              "train_seconds": trained_s + time.monotonic() - t1,
                              "trainable": {k: v for k, v in model.state_dict().items()
                                            if not k.startswith("backbone.features.")},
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
            maps, il = batch_maps(batch)
            targets = [{"boxes": e[2], "labels": torch.tensor([slot[lb] for lb in e[3]], dtype=torch.int64)}
                       for e in batch]
            fm = model.backbone.fpn(maps)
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
              "schedule": args.schedule, "input_size": args.input_size, "max_size": model.config.max_size,
              "fpn_channels": args.fpn_channels, "scales": scales, "color_jitter": args.color_jitter,
              "cache_copies": len(cache), "cache_seconds": round(t_cache, 1), "train_seconds": round(t_train, 1),
              "final_loss": ema, "resumed_at": start or None}
    return model, result


def log_line(log_file, text: str) -> None:
    print(text, flush=True)
    if log_file:
        print(text, file=log_file, flush=True)
