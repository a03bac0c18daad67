"""``airint train-base``: train the base detector (TFA stage 1) on the base classes of a data set.

Two stages, each on cached features (the CPU cannot afford whole forward passes per iteration):

1. The ImageNet MobileNetV2 features are frozen, so each training image's feature cube (and that
   of its mirror image) is computed once; every iteration trains the RPN, the box head and the
   cosine last layer on the cached cubes (the 1x1 reduction is a fixed PCA, or learned).
2. ``--init STAGE1.pt --tune-from 14``: the input of block 14 is cached instead, and the last
   MobileNetV2 stage (blocks 14-18) trains with the heads, starting from stage 1's model. Those
   blocks then go into the checkpoint. Base AP50 7.3 -> 12.0 (docs/detector.md).

Boxes of classes that are not base classes are removed; their images stay, as background, or
with ``--other-images drop`` are left out (docs/detector.md, "Base training without the new
classes' photos").
"""
from __future__ import annotations

import hashlib
import json
import logging
import random
import shlex
import time
from pathlib import Path

import numpy as np
import torch

from shared.detection.data import (ProgressBar, build_eval_cache, coco_ap, dummy_image_list, load_split,
                            predict_from_cache, transformed_input)
from shared.detection.model import (MAX_CROP, MAX_SEMANTIC, MIN_CROP, DetectorConfig, add_crop, add_semantic,
                             build_detector, guide_crops, last_layer, load_checkpoint, model_id, read_bgr,
                             run_blocks, save_checkpoint, set_pca_reduction, stored_key)
from shared.paths import DEFAULT_BASE_CLASSES, aquarium_dir
from training.loop import lr_schedule, take_step

log = logging.getLogger("airint.train_base")


def training_photos(dataset: str, splits: list[str], base: list[str], other_images: str = "background"):
    """The base-training photos with the base classes' boxes only, and the data set's class names.

    ``other_images="background"`` keeps a photo showing another class, with those boxes removed,
    so the RPN and the box head learn such objects as background; ``"drop"`` leaves it out,
    so the classes an operator may teach later are not trained into the background
    (docs/detector.md, "Base training without the new classes' photos").
    """
    if other_images not in ("background", "drop"):
        raise ValueError(f"other_images must be 'background' or 'drop', not {other_images!r}")
    photos, names = load_split(dataset, splits, keep=base)
    if other_images == "drop":
        everything, _ = load_split(dataset, splits)
        shows_other = {im.path for im in everything if set(im.labels) - set(base)}
        photos = [im for im in photos if im.path not in shows_other]
        log.info("--other-images drop: %d training photos show a class outside %s and are left out",
                 len(shows_other), base)
    return photos, names


def build_feature_cache(model, images, flip: bool = True, log_file=None, upto: int | None = None):
    """Per (image, flip): the frozen ImageNet cube (fp16) and its boxes in transformed pixels.

    ``upto``: cache the input of block ``upto`` instead (the blocks from it on are tuned), and the
    skip tap's output if the tap lies before it.
    """
    entries = []
    bar = ProgressBar(len(images) * (2 if flip else 1), "feature cache", log=log_file)
    for im in images:
        bgr = read_bgr(im.path)
        for fl in ((False, True) if flip else (False,)):
            x, boxes, _ = transformed_input(model, bgr, im.boxes, flip=fl)
            with torch.inference_mode():
                if upto:
                    cube, mid = run_blocks(model.backbone.features, x, 0, upto)
                    cube = (cube[0].to(torch.float16), None if mid is None else mid[0].to(torch.float16))
                else:
                    cube = model.backbone.features(x)[0].to(torch.float16)
            entries.append((cube, boxes.clone(), list(im.labels)))
            bar.update()
    bar.close()
    return entries


def tuned_features(model, batch: list) -> torch.Tensor:
    """The feature map of cached block inputs through the blocks being tuned (with the skip join)."""
    f = model.backbone.features
    x = torch.stack([c[0] for c in batch]).float()
    mid = torch.stack([c[1] for c in batch]).float() if batch[0][1] is not None else None
    x, mid = run_blocks(f, x, model.tuned_from, len(f), mid)
    return torch.cat([mid, x], 1) if getattr(f, "tap", None) is not None else x


def round_to_stored_precision(model, dtype=torch.float16) -> None:
    with torch.no_grad():
        for k, v in model.state_dict().items():
            if v.is_floating_point() and stored_key(model, k):
                v.copy_(v.to(dtype).to(v.dtype))


def train(args) -> dict:
    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    random.seed(args.seed)
    np.random.seed(args.seed)
    base = [c.strip() for c in args.base.split(",") if c.strip()]
    dataset = args.dataset or str(aquarium_dir())
    log_file = open(args.log_file, "a") if args.log_file else None
    train_imgs, all_names = training_photos(dataset, args.train_splits.split(","), base, args.other_images)
    if args.max_images:
        train_imgs = train_imgs[: args.max_images]
    if not train_imgs:
        raise SystemExit(f"no training photos in {dataset} ({args.train_splits}) with --other-images {args.other_images}")
    if args.semantic is None:  # on by default where it can be: the pyramid route
        args.semantic = 1 if args.neck == "fpn" else 0
    if not 0 <= args.semantic <= MAX_SEMANTIC:  # refused now, not after the training it would follow
        raise SystemExit(f"--semantic must be 0 (off) or a RoIAlign size 1..{MAX_SEMANTIC}, got {args.semantic}")
    if args.crop and not (args.semantic and MIN_CROP <= args.crop <= MAX_CROP and args.crop_top >= 1
                          and 0 <= args.crop_context <= 1 and 0 <= args.crop_guide <= args.crop_top):
        raise SystemExit(f"--crop needs --semantic, a size {MIN_CROP}..{MAX_CROP}, --crop-top >= 1, --crop-context "
                         f"in [0, 1] and --crop-guide in 0..--crop-top (got --crop {args.crop} --crop-top {args.crop_top} "
                         f"--crop-context {args.crop_context} --crop-guide {args.crop_guide})")
    if args.crop_guide and not args.crop:
        raise SystemExit("--crop-guide needs --crop")
    if args.neck == "fpn":
        if args.reduce != "pca" or args.joint:
            raise SystemExit("--neck fpn has no 1x1 reduction: no --reduce or --joint")
        if args.tune_from and not args.init:
            raise SystemExit("--tune-from is a second stage: give the trained pyramid model with --init")
        if args.tune_from and args.semantic and not args.crop:
            # --semantic alone reads ImageNet's last layer off the frame's stride-32 map, which the
            # tuned blocks change; crops are embedded by a frozen copy of ImageNet's blocks instead
            raise SystemExit("--tune-from with --semantic needs --crop (the ImageNet part must not read tuned blocks)")
        from training.fpn import train_fpn

        model, result = train_fpn(args, base, dataset, train_imgs, log_file)
        round_to_stored_precision(model)
        if args.semantic:  # nothing trained reads it: added after training (its base rows are zero)
            model = add_semantic(model, args.semantic)
            result["semantic"] = args.semantic
        if args.crop:  # where that feature comes from: crops of the input (no parameters either)
            model = add_crop(model, args.crop, args.crop_top, args.crop_context)
            result.update(crop=args.crop, crop_top=args.crop_top, crop_context=args.crop_context)
            if args.crop_guide:
                model = guide_crops(model, args.crop_guide)
                result["crop_guide"] = args.crop_guide
        result.update(_run_facts(args, base, dataset, train_imgs, all_names))
        return finish(model, result, args, dataset, base, log_file)
    if args.resume or args.scales or args.semantic or args.crop:
        raise SystemExit("--resume, --scales, --semantic and --crop are for --neck fpn")
    if args.tune_from and not args.init:
        raise SystemExit("--tune-from is a second stage: give the first stage's checkpoint with --init")
    if args.init:
        # Second stage: start from a trained base model; its 1x1 reduction stays as it is.
        model = load_checkpoint(args.init)
        cfg = model.config
        if last_layer(model).class_names != base:
            raise SystemExit(f"--init {args.init} has the base classes {last_layer(model).class_names}, not {base}")
    else:
        cfg = DetectorConfig(input_size=args.input_size)
        model = build_detector(base, args.novel_capacity, cfg, "local")
    features = model.backbone.features
    n_blocks = len(features)
    if args.tune_from and not 1 <= args.tune_from < n_blocks:
        raise SystemExit(f"--tune-from must be in 1..{n_blocks - 1}")
    model.tuned_from = args.tune_from or getattr(model, "tuned_from", 0)
    # What this stage trains; everything else is frozen. Both stages train the RPN and the RoI
    # heads; the first also learns (or PCA-sets, below) the 1x1 reduction, the second keeps it and
    # tunes the MobileNetV2 blocks from --tune-from on.
    trains = [model.rpn, model.roi_heads] + [features[i] for i in range(args.tune_from or n_blocks, n_blocks)]
    if not args.init:
        trains.append(model.backbone.reduce)
    for p in model.parameters():
        p.requires_grad_(False)
    for part in trains:
        for p in part.parameters():
            p.requires_grad_(True)
    features.eval()  # BatchNorm keeps the ImageNet statistics (batches of a few images)
    t0 = time.monotonic()
    cache = build_feature_cache(model, train_imgs, log_file=log_file, upto=args.tune_from or None)
    t_cache = time.monotonic() - t0
    pca_kept = None
    if args.reduce == "pca" and not args.init:  # a second stage keeps the first stage's reduction
        pca_kept = set_pca_reduction(model.backbone.reduce, [c[0] for c in cache])
        for p in model.backbone.reduce.parameters():
            p.requires_grad_(False)
        log.info("1x1 reduction = whitened PCA of the ImageNet features (%.0f %% of their variance)", 100 * pca_kept)
    slot = {n: i for i, n in enumerate(last_layer(model).slot_names) if n}

    params = [p for p in model.parameters() if p.requires_grad]
    # AdamW: the heads start from scratch on frozen features, and on this short CPU schedule SGD
    # (lr 0.01, momentum 0.9) left the RPN near its anchors (proposal recall@0.5 on training
    # photos 11 % vs 59 % with AdamW after the same 600 iterations; docs/detector.md).
    if args.optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=args.lr, momentum=0.9, weight_decay=1e-4)
    else:
        opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4)
    lr_at = lr_schedule(args)
    model.train()
    features.eval()
    S = cfg.input_size
    bar = ProgressBar(args.iters, "train-base", log=log_file)
    order: list[int] = []
    t1 = time.monotonic()
    ema = None
    for it in range(args.iters):
        for g in opt.param_groups:
            g["lr"] = lr_at(it)
        if len(order) < args.batch:
            order += random.sample(range(len(cache)), len(cache))
        idx, order = order[: args.batch], order[args.batch:]
        if args.tune_from:
            cubes = tuned_features(model, [cache[i][0] for i in idx])
        else:
            cubes = torch.stack([cache[i][0] for i in idx]).float()
        targets = [{"boxes": cache[i][1], "labels": torch.tensor([slot[l] for l in cache[i][2]], dtype=torch.int64)}
                   for i in idx]
        fm = {"0": model.backbone.reduce(cubes)}
        il = dummy_image_list(len(idx), S)
        proposals, rpn_losses = model.rpn(il, fm, targets)
        # A learned reduction: the box head reads a detached map unless --joint, since RoIAlign's
        # backward is single-threaded on the CPU (56 % of an iteration). With --reduce pca nothing
        # below RoIAlign trains, so there is no such backward either way.
        # With tuned blocks the box head's loss trains them too (that backward is the price).
        box_fm = fm if args.joint or args.tune_from else {"0": fm["0"].detach()}
        _, det_losses = model.roi_heads(box_fm, proposals, il.image_sizes, targets)
        losses = {**rpn_losses, **det_losses}
        ema = take_step(opt, losses, it, ema)
        bar.update(postfix=f"loss {ema:.3f} lr {lr_at(it):.4f}")
    bar.close()
    t_train = time.monotonic() - t1
    model.eval()
    round_to_stored_precision(model)  # evaluate and hash exactly what the checkpoint holds

    result = {**_run_facts(args, base, dataset, train_imgs, all_names), "iters": args.iters, "batch": args.batch,
              "lr": args.lr, "optimizer": args.optimizer,
              "joint": bool(args.joint), "reduce": args.reduce,
              "pca_variance_kept": None if pca_kept is None else round(pca_kept, 3), "input_size": S,
              "cache_seconds": round(t_cache, 1), "train_seconds": round(t_train, 1), "final_loss": ema,
              "schedule": args.schedule, "tune_from": args.tune_from}
    if args.init:
        # the first stage's record, so the card and the checkpoint describe the whole recipe
        result["stage1"] = {k: v for k, v in getattr(model, "meta", {}).items() if k != "stage1"}
        result["stage1"]["sha256"] = hashlib.sha256(Path(args.init).read_bytes()).hexdigest()
        result["reduce"] = result["stage1"].get("reduce", args.reduce)
        result["pca_variance_kept"] = result["stage1"].get("pca_variance_kept")
        if result["stage1"].get("other_images", "background") != args.other_images:
            log.warning("the first stage ran with --other-images %s, this one with %s",
                        result["stage1"].get("other_images", "background"), args.other_images)
    return finish(model, result, args, dataset, base, log_file)


def _run_facts(args, base, dataset, train_imgs, all_names) -> dict:
    """What every run records of its data and machine, whichever detector it trains."""
    return {"base_classes": base, "dataset": str(dataset), "train_images": len(train_imgs),
            "train_boxes": int(sum(len(i.labels) for i in train_imgs)), "train_splits": args.train_splits,
            "max_images": args.max_images, "seed": args.seed, "threads": args.threads,
            "other_images": args.other_images, "other_classes": sorted(set(all_names) - set(base))}


def finish(model, result: dict, args, dataset, base, log_file) -> dict:
    """Base AP on the eval splits, then the checkpoint and its model card."""
    if not args.no_eval:
        eval_imgs, _ = load_split(dataset, args.eval_splits.split(","), keep=base)
        if args.max_images:
            eval_imgs = eval_imgs[: args.max_images]
        ec = build_eval_cache(model, eval_imgs)
        ap = coco_ap(eval_imgs, predict_from_cache(model, ec), last_layer(model).slot_names, base)
        result["eval_splits"] = args.eval_splits
        result["eval_images"] = len(eval_imgs)
        result["base_ap"] = ap
    result["model_id"] = model_id(model)
    out = save_checkpoint(model, args.out, meta=result)
    result["sha256"] = hashlib.sha256(out.read_bytes()).hexdigest()
    result["bytes"] = out.stat().st_size
    card = Path(args.card) if args.card else out.with_suffix(".md")
    write_model_card(card, out, result, args)
    if log_file:
        print(json.dumps(result), file=log_file, flush=True)
    return result


def on_default_data(r: dict) -> bool:
    """Whether a run's record names the default data set (``aquarium_dir``), or none."""
    return not r.get("dataset") or Path(r["dataset"]).resolve() == aquarium_dir().resolve()


def data_flags(r: dict) -> str:
    """The flags that chose a run's data and seed where they are not train-base's defaults (the Makefile's
    recipes use those): a card's commands must say which split they trained, or they reproduce the default one."""
    flags = ""
    if not on_default_data(r):
        flags += f" --dataset {shlex.quote(str(r['dataset']))}"
    if r.get("base_classes") and list(r["base_classes"]) != DEFAULT_BASE_CLASSES.split(","):
        flags += f" --base {shlex.quote(','.join(r['base_classes']))}"  # COCO names have spaces
    if r.get("train_splits", "train") != "train":
        flags += f" --train-splits {shlex.quote(r['train_splits'])}"
    if r.get("other_images") == "drop":
        flags += " --other-images drop"
    if r.get("max_images"):
        flags += f" --max-images {r['max_images']}"
    if r.get("seed"):
        flags += f" --seed {r['seed']}"
    return flags


def stage_command(r: dict) -> str:
    data = data_flags(r)
    if r.get("neck") == "fpn":
        second = f" --init STAGE1.pt --tune-from {r['tune_from']}" if r.get("tune_from") else ""
        return (f"airint train-base --neck fpn{second} --input-size {r['input_size']} --max-size {r['max_size']} "
                f"--fpn-channels {r['fpn_channels']} --scales {' '.join(map(str, r['scales']))} "
                f"--color-jitter {r['color_jitter']} --iters {r['iters']} --batch {r['batch']} "
                f"--optimizer {r['optimizer']} --lr {r['lr']} --schedule {r['schedule']}{data}"
                f"{' --semantic %d' % r['semantic'] if r.get('semantic') else ''}"
                f"{' --crop %d --crop-top %d --crop-context %g' % (r['crop'], r['crop_top'], r['crop_context']) if r.get('crop') else ''}"
                f"{' --crop-guide %d' % r['crop_guide'] if r.get('crop_guide') else ''}"
                f" --threads {r['threads']}")
    if r.get("tune_from"):
        return (f"airint train-base --init STAGE1.pt --tune-from {r['tune_from']} --schedule {r['schedule']} "
                f"--iters {r['iters']} --batch {r['batch']} --optimizer {r['optimizer']} --lr {r['lr']}{data} "
                f"--threads {r['threads']}")
    return (f"airint train-base --iters {r['iters']} --batch {r['batch']} --optimizer {r['optimizer']} --lr {r['lr']} "
            f"--reduce {r['reduce']}{' --joint' if r.get('joint') else ''}{data} --threads {r['threads']}")


def frozen_stage_text(r: dict) -> str:
    opt_text = "AdamW (adamw)" if r["optimizer"] == "adamw" else "SGD (sgd) momentum 0.9"
    if r["reduce"] == "pca":
        grad_text = (f"the 1x1 reduction is a fixed whitened PCA of the ImageNet features of the training photos "
                     f"({100 * r['pca_variance_kept']:.0f} % of their variance; 128 components and their negatives)")
    elif r.get("joint"):
        grad_text = "the box head's loss also trains the 1x1 reduction"
    else:
        grad_text = "the 1x1 reduction learns from the RPN's loss only (the box head reads it detached)"
    return (f"{r['iters']} iterations, batch {r['batch']} images, {opt_text}, weight decay 1e-4,\n"
            f"  lr {r['lr']} (linear warm-up, x0.1 at 70 % and 90 %), horizontal-flip augmentation; {grad_text}; ImageNet\n"
            f"  features frozen and cached ({r['cache_seconds']} s), training {r['train_seconds']} s on {r['threads']} CPU thread(s).\n"
            f"  Seed {r['seed']}.")


def fpn_schedule_text(r: dict) -> str:
    return (f"{r['iters']} iterations, batch {r['batch']} photos, {'AdamW' if r['optimizer'] == 'adamw' else 'SGD'} "
            f"lr {r['lr']} ({r['schedule']} schedule), weight decay 1e-4; the {'inputs' if r.get('tune_from') else 'frozen maps'} of\n"
            f"  {r['cache_copies']} training copies cached ({r['cache_seconds']} s: short sides {r['scales']}, each "
            f"plain and mirrored, all but the first colour-jittered by {r['color_jitter']}),\n"
            f"  training {r['train_seconds']} s on {r['threads']} CPU thread(s)"
            f"{' (resumed at iteration %d)' % r['resumed_at'] if r.get('resumed_at') else ''}. Seed {r['seed']}.")


def semantic_text(r: dict) -> str:
    if not r.get("semantic"):
        return ""
    return (f"\nThe last layer also reads each RoI's ImageNet feature (`--semantic {r['semantic']}`: MobileNetV2's own\n"
            f"1280-channel last layer on the stride-32 map, RoIAligned {r['semantic']}x{r['semantic']} and averaged; "
            f"each part L2-normalised\non its own). Nothing was trained on it: the background and base rows are zero "
            f"there, so they score\nas the pyramid model alone; the classes learnt later use it."
            + (f"\nThat feature is read from crops (`--crop {r['crop']} --crop-top {r['crop_top']} --crop-context "
               f"{r['crop_context']:g}`): each of the RPN's\nbest {r['crop_top']} proposals of a frame, grown by "
               f"{100 * r['crop_context']:.0f} % on each side, is cut out of the input, resized to {r['crop']}x{r['crop']} px "
               f"and embedded by all of\nImageNet MobileNetV2 (average-pooled); the other proposals get zeros there. The "
               f"robot crops only while\na taught class reads the part." if r.get("crop") else "")
            + (f"\nWhich proposals are cropped follows the taught classes (`--crop-guide {r['crop_guide']}`): "
               + ("all of them are" if r["crop_guide"] >= r["crop_top"] else f"{r['crop_guide']} of the {r['crop_top']} are")
               + " the ones\nthe taught classes score highest on the box head's part alone"
               + ("" if r["crop_guide"] >= r["crop_top"] else ", the rest the RPN's best") + "."
               if r.get("crop_guide") else ""))


def converted_text(r: dict) -> str:
    """A file converted after training (new config, the same weights: ``bench/crop_guide/convert.py``)."""
    if not r.get("converted_from"):
        return ""
    return (f"\nThis file is the trained one (model id `{r['converted_from']}`) with `--crop-guide {r['crop_guide']}` "
            f"added afterwards\n(`bench/crop_guide/convert.py`: the same weights; the crops change, the base detections do not).")


def two_stages(s1: dict, r: dict, first: str, second: str, target: str) -> tuple[str, str]:
    """A two-stage card's schedule (stage 1's command, file and AP, then ``first`` and ``second``) and its
    reproduce line (``make target`` where the Makefile's recipe is it)."""
    ap1 = s1.get("base_ap", {})
    schedule = (f"two stages.\n  1. `{stage_command(s1)}` (sha256 of its output `{s1['sha256'][:16]}...`, base AP "
                f"{ap1.get('AP', float('nan')):.1f} / AP50 {ap1.get('AP50', float('nan')):.1f}):\n     "
                + first.replace("\n  ", "\n     ") + "\n  2. " + second)
    reproduce = f"`{stage_command(s1)} --out STAGE1.pt`, then\n`{stage_command(r)}`"
    if not data_flags(s1) and not data_flags(r):  # the Makefile's recipe: the default data, split and seed
        reproduce = f"`make {target}` (= {reproduce})"
    return schedule, reproduce


def write_model_card(card: Path, ckpt: Path, r: dict, args) -> None:
    ap = r.get("base_ap", {})
    s1 = r.get("stage1")
    if r.get("neck") == "fpn":
        schedule_text = fpn_schedule_text(r)
        reproduce = f"`{stage_command(r)}`"
        frozen_text = "(frozen, not in this file: fetched at setup by `make setup`)"
        if s1:
            t = r["tune_from"]
            schedule_text, reproduce = two_stages(
                s1, r, fpn_schedule_text(s1),
                f"From that model, MobileNetV2 blocks {t}-17 also train, with the pyramid, the RPN, the box head and\n"
                f"     the last layer (BatchNorm statistics kept; the inputs of block {t} cached): "
                + fpn_schedule_text(r).replace("\n  ", "\n     ") + "\n"
                f"     The tuned blocks are in this file (fp16); the crops are still embedded by ImageNet's own blocks.",
                "base-model")
            frozen_text = (f"(blocks 0-{t - 1} frozen; blocks {t}-17 tuned and in this file; all 19 ImageNet blocks, "
                           f"fetched at setup by `make setup`, embed the crops)" if t else frozen_text)
    elif s1:
        schedule_text, reproduce = two_stages(
            s1, r, frozen_stage_text(s1),
            f"From that model, MobileNetV2 blocks {r['tune_from']}-18{' (the last stage)' if r['tune_from'] == 14 else ''} also train, with the RPN, the box head\n"
            f"     and the last layer (the 1x1 reduction stays): {r['iters']} iterations, batch {r['batch']}, {'AdamW' if r['optimizer'] == 'adamw' else 'SGD'} lr {r['lr']}\n"
            f"     ({r['schedule']} schedule), weight decay 1e-4, BatchNorm statistics kept; the inputs of block\n"
            f"     {r['tune_from']} cached ({r['cache_seconds']} s), training {r['train_seconds']} s on {r['threads']} CPU thread(s). "
            f"The tuned blocks are in\n     this file (fp16); the earlier ones are the ImageNet weights.",
            "base-model-single")
        frozen_text = (f"(blocks 0-{r['tune_from'] - 1} frozen, not in this file: fetched at setup by `make setup`; "
                       f"blocks {r['tune_from']}-18 tuned)")
    else:
        schedule_text = frozen_stage_text(r)
        reproduce = f"`{stage_command(r)}`"
        frozen_text = "(frozen, not in this file: fetched at setup by `make setup`)"
    cfg = DetectorConfig()
    skip_text = (f" with block {cfg.skip_block - 1}'s output (96 ch) joined to the last map (1280 ch)"
                 if cfg.skip_block else "")
    others = ", ".join(r.get("other_classes") or []) or "none"
    if r.get("other_images") == "drop":
        other_text = f"Photos showing any other class ({others}) were left out (`--other-images drop`)."
    else:
        other_text = f"Boxes of every other class ({others}) were removed; their images stay as background."
    rows = "\n".join(f"| {c} | {v['AP']:.1f} | {v['AP50']:.1f} |" for c, v in ap.get("per_class", {}).items())
    source = " (Roboflow Aquarium Combined, CC BY 4.0, downscaled to 512 px)" if on_default_data(r) else ""
    if r.get("neck") == "fpn":
        arch = f"""Faster R-CNN (torchvision, TFA architecture) on the offline ImageNet MobileNetV2 features
{frozen_text}: the outputs of blocks 6, 13 and 17 (strides 8, 16, 32) feed a feature pyramid
({r['fpn_channels']} channels, plus a max-pooled level), an RPN with one anchor size a level (16, 32, 64, 128) x ratios
{list(DetectorConfig().aspect_ratios)}, RoIs pooled from the level their size fits, a two-layer box head (512-d) and
TFA's cosine last layer (scale 20) with slots for background, the base classes and {args.novel_capacity} novel slots.
Input: short side {r['input_size']} px, long side at most {r['max_size']} (aspect kept).{semantic_text(r)}"""
    else:
        arch = f"""Faster R-CNN (torchvision, TFA architecture) on the offline ImageNet MobileNetV2 features
{frozen_text}{skip_text}, a 1x1 conv to 256, an RPN
(anchors {list(DetectorConfig().anchor_sizes)} x ratios {list(DetectorConfig().aspect_ratios)} on the stride-{DetectorConfig().backbone_stride} map; the last MobileNetV2 stage dilated),
a two-layer box head (512-d) and TFA's cosine last layer (scale 20) with slots for background,
the base classes and {args.novel_capacity} novel slots. Input {r['input_size']}x{r['input_size']} (square resize)."""
    text = f"""# Base detector: `{ckpt.name}`

{arch}
Stored in fp16; loaded as fp32 by `shared.detection.model.load_checkpoint`.

- **Data**: `{Path(r['dataset']).name}`{source},
  split `{args.train_splits}`: {r['train_images']} images, {r['train_boxes']} boxes of the base classes.
  {other_text}
- **Base classes** (slot order): {', '.join(r['base_classes'])}
- **Schedule**: {schedule_text}
- **Base AP** (pycocotools, COCO AP 0.5:0.95 / AP50, on `{r.get('eval_splits', '-')}`, {r.get('eval_images', 0)} images):
  mean **{ap.get('AP', float('nan')):.1f} / {ap.get('AP50', float('nan')):.1f}**

| class | AP | AP50 |
|---|---|---|
{rows}

- **Model id** (hash of everything frozen): `{r['model_id']}`
- **File**: {r['bytes']} bytes, sha256 `{r['sha256']}`

Reproduce: {reproduce}.{converted_text(r)}
"""
    card.parent.mkdir(parents=True, exist_ok=True)
    card.write_text(text)
