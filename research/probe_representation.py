"""Research probe: which frozen RoI representation tells the novel classes apart from 1-3 boxes.

Not part of the product (docs/detector.md, "Where a new class is lost"). For each
representation of the base checkpoint's RPN proposals it imprints the novel classes from the
K-shot boxes (centred, as the trainer does) against one background prototype, scores every
eval proposal by the softmax of the scaled cosines, and reports

* novel AP50 of the proposal boxes (no box regression, so lower than the detector's own AP),
* per class, the share of eval photos showing the class that get a proposal on one of its
  instances (IoU >= 0.5) scoring above the score that 5 % of the photos without it exceed,
* the ceiling of that share: photos with any proposal on an instance.

Representations: ``box_head`` (what the last layer sees, 512-d), ``pca`` (the fixed 1x1
reduction, RoI-averaged), ``tuned`` (the backbone's 1376 channels with base training's tuned
last stage, RoI-averaged), ``imagenet`` (the same channels from untouched ImageNet weights) and
``box_head+tuned`` (both, each L2-normalised).

    .venv/bin/python -m research.probe_representation --seeds 3 --shots 1 3 --json out.json

``--max-eval-images N`` (the first N valid+test photos), ``--seeds 1 --shots 1`` make a quick run.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torchvision.models.detection.image_list import ImageList
from torchvision.ops import batched_nms, box_iou, roi_align

from shared.detection.boxes import ON_INSTANCE_IOU
from shared.detection.data import coco_ap, load_split, read_bgr, transformed_input
from shared.detection.fewshot import k_shot_images
from shared.detection.model import build_detector, load_checkpoint
from shared.paths import REPO_ROOT, aquarium_dir

#: The model this probe measured (docs/detector.md, "Where a new class is lost"): the single-map one.
SINGLE_MAP = REPO_ROOT / "models" / "base" / "aquarium-mnv2-single.pt"

KINDS = ("box_head", "pca", "tuned", "imagenet", "box_head+tuned")
SCALE = 20.0       # the detector's cosine scale
BG_IOU = 0.3       # proposals below this IoU with every box of the shot image are background
FALSE_ALARMS = 0.05


@torch.inference_mode()
def representations(model, imagenet_features, im, with_gt: bool):
    """Every representation of the image's proposals (and its boxes): (dict, boxes, n proposals, gt, hw)."""
    x, gt, hw = transformed_input(model, read_bgr(im.path), im.boxes if with_gt else None)
    tuned = model.backbone.features(x)
    fm = {"0": model.backbone.reduce(tuned)}
    il = ImageList(x, [tuple(x.shape[-2:])])
    props = model.rpn(il, fm)[0][0]
    boxes = torch.cat([props, gt]) if with_gt else props
    rh = model.roi_heads
    pooled = rh.box_roi_pool(fm, [boxes], il.image_sizes)
    stride = x.shape[-1] / tuned.shape[-1]
    avg = lambda cube: roi_align(cube, [boxes], rh.box_roi_pool.output_size, 1 / stride, 2).mean((2, 3))  # noqa: E731
    out = {"box_head": rh.box_head(pooled), "pca": pooled.mean((2, 3)), "tuned": avg(tuned),
           "imagenet": avg(imagenet_features(x))}
    out["box_head+tuned"] = torch.cat([F.normalize(out["box_head"], dim=1), F.normalize(out["tuned"], dim=1)], 1)
    return out, boxes, len(props), gt, hw


def prototypes(shots: dict, kind: str, novel) -> torch.Tensor:
    """Rows: background, then each novel class imprinted centred on its own shot images' background."""
    bg_all = torch.cat([f for c in novel for f in shots[c]["bg"][kind]])
    rows = [F.normalize(F.normalize(bg_all, dim=1).mean(0), dim=0)]
    for c in novel:
        fg = torch.cat(shots[c]["fg"][kind])
        bg = torch.cat(shots[c]["bg"][kind])
        rows.append(F.normalize(F.normalize(fg, dim=1).mean(0) - F.normalize(bg, dim=1).mean(0), dim=0))
    return torch.stack(rows)


def score(ev_reps, kind, W, novel, eval_imgs, size):
    """(detections per image for coco_ap, per-class image-level hit rates)."""
    def photos():
        for (rep, boxes, P, _, hw), im in zip(ev_reps, eval_imgs):
            prob = (SCALE * F.normalize(rep[kind][:P], dim=1) @ W.T).softmax(1)[:, 1:]
            sy, sx = hw[0] / size, hw[1] / size
            yield prob, boxes[:P] * torch.tensor([sx, sy, sx, sy]), im
    return score_proposals(photos(), novel)


def score_proposals(photos, novel):
    """``photos``: per photo (novel-class probabilities (P, n), the proposals in its pixels (P, 4),
    the photo): (detections per photo for coco_ap, :func:`photo_hits`)."""
    dets, best_pos, best_neg, reach = [], {c: [] for c in novel}, {c: [] for c in novel}, {c: [] for c in novel}
    n = len(novel)
    for prob, orig, im in photos:
        P = len(orig)
        bx = orig.repeat_interleave(n, 0)
        sc = prob.reshape(-1)
        lb = torch.arange(1, n + 1).repeat(P)
        keep = sc > 0.01
        kk = batched_nms(bx[keep], sc[keep], lb[keep], 0.5)[:50]
        dets.append({"boxes": bx[keep][kk], "scores": sc[keep][kk], "labels": lb[keep][kk]})
        for ci, c in enumerate(novel):
            inst = [b for b, lab in zip(im.boxes, im.labels) if lab == c]
            if inst:
                on = box_iou(orig, torch.as_tensor(np.asarray(inst, np.float32))).max(1)[0] >= ON_INSTANCE_IOU
                reach[c].append(bool(on.any()))
                best_pos[c].append(float(prob[on, ci].max()) if on.any() else 0.0)
            else:
                best_neg[c].append(float(prob[:, ci].max()) if P else 0.0)
    return dets, photo_hits(best_pos, best_neg, reach, novel)


def photo_hits(best_pos: dict, best_neg: dict, reach: dict, novel) -> dict:
    """Per class: the share of photos showing it whose best on-instance score beats what
    ``FALSE_ALARMS`` of the photos without it reach, that share's ceiling, and the photos."""
    hits = {}
    for c in novel:
        t = float(np.quantile(best_neg[c], 1 - FALSE_ALARMS)) if best_neg[c] else 1.0
        hits[c] = {"hit": float(np.mean(np.asarray(best_pos[c]) > t)) if best_pos[c] else 0.0,
                   "ceiling": float(np.mean(reach[c])) if reach[c] else 0.0, "photos": len(best_pos[c])}
    return hits


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m research.probe_representation", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=str(SINGLE_MAP),
                    help="a single-map model (the representations are that model's parts; default: the one measured)")
    ap.add_argument("--dataset", default="", help="YOLO data set (default ../shared/data/aquarium)")
    ap.add_argument("--novel", default="puffin,starfish,stingray")
    ap.add_argument("--shots", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--seeds", type=int, default=3, help="K-shot draws per shot count (seeds 0..N-1)")
    ap.add_argument("--max-eval-images", type=int, default=0, help="the first N valid+test photos (0 = all)")
    ap.add_argument("--json", default="", help="also write every run's numbers here")
    args = ap.parse_args(argv)
    if args.seeds < 1 or not args.shots or min(args.shots) < 1 or args.max_eval_images < 0:
        ap.error("--seeds and --shots must be >= 1, --max-eval-images >= 0")
    torch.set_num_threads(1)
    novel = [c.strip() for c in args.novel.split(",") if c.strip()]
    dataset = args.dataset or str(aquarium_dir())
    model = load_checkpoint(args.checkpoint).eval()
    if model.config.neck != "single":
        ap.error(f"{args.checkpoint}: a {model.config.neck!r} model; this probe reads a single-map model's parts "
                 f"(its PCA reduction and tuned blocks)")
    imagenet = build_detector(["x"], config=model.config).backbone.features.eval()
    train, _ = load_split(dataset, ["train"])
    eval_imgs, _ = load_split(dataset, ["valid", "test"], keep=novel)
    if args.max_eval_images:
        eval_imgs = eval_imgs[: args.max_eval_images]
    t0 = time.time()
    ev_reps = [representations(model, imagenet, im, False) for im in eval_imgs]
    print(f"probe: {len(eval_imgs)} eval photos in {time.time() - t0:.0f} s", file=sys.stderr)
    runs = []
    for seed in range(args.seeds):
        for k in args.shots:
            shots = {c: {"fg": {kd: [] for kd in KINDS}, "bg": {kd: [] for kd in KINDS}} for c in novel}
            for c in novel:
                for i, idx in k_shot_images(train, c, k, seed):
                    rep, boxes, P, gt, _ = representations(model, imagenet, train[i], True)
                    far = box_iou(boxes[:P], gt).max(1)[0] < BG_IOU if len(gt) else torch.ones(P, dtype=torch.bool)
                    for kd in KINDS:
                        shots[c]["fg"][kd].append(rep[kd][P + torch.as_tensor(idx)])
                        shots[c]["bg"][kd].append(rep[kd][:P][far])
            for kd in KINDS:
                dets, hits = score(ev_reps, kd, prototypes(shots, kd, novel), novel, eval_imgs, model.config.input_size)
                ap50 = coco_ap(eval_imgs, dets, ["bg"] + novel, novel)
                runs.append({"seed": seed, "shots": k, "kind": kd, "AP50": ap50["AP50"],
                             "per_class_AP50": {c: ap50["per_class"][c]["AP50"] for c in novel}, "images": hits})
                print(f"probe: seed {seed} {k}-shot {kd}: AP50 {ap50['AP50']:.2f}", file=sys.stderr)
    print("| shots | representation | novel AP50 (proposal boxes) | "
          + " | ".join(f"{c}: photos hit at {FALSE_ALARMS:.0%} false alarms (ceiling)" for c in novel) + " |")
    print("|---|---|---|" + "---|" * len(novel))
    for k in args.shots:
        for kd in KINDS:
            rs = [r for r in runs if r["shots"] == k and r["kind"] == kd]
            a = [r["AP50"] for r in rs]
            cells = []
            for c in novel:
                h = [r["images"][c]["hit"] * 100 for r in rs]
                cells.append(f"{np.mean(h):.0f} % ({rs[0]['images'][c]['ceiling'] * 100:.0f} %)"
                             if rs[0]["images"][c]["photos"] else "no photos")
            print(f"| {k} | {kd} | {np.mean(a):.2f} ± {np.std(a):.2f} | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"command": " ".join(["python -m research.probe_representation"] + [
            str(a) for a in (sys.argv[1:] if argv is None else argv)]), "checkpoint": args.checkpoint,
                                               "eval_images": len(eval_imgs), "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
