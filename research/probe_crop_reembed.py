"""Research probe: would re-embedding the proposals as crops teach a new class better from 1-3 boxes?

Not part of the product (docs/detector.md, "Novel classes that keep what ImageNet knows"). It led
to the crop models ("Crops"), the default since 2026-12-20, whose last layer reads crops itself;
it compared against the 2026-12-18 default (``git show 1ee8fe2:models/base/aquarium-mnv2-fpn.pt``,
``--checkpoint``), whose last layer reads each RoI's box-head feature
and its ImageNet feature RoI-averaged on the frame's stride-32 map; on oracle boxes a crop of the
box re-embedded on its own by the same ImageNet MobileNetV2 ranks a new class better
(docs/detector.md). This probe measures that on the detector's own proposals, so the choice is
made on what the robot would see:

* ``last_layer``: what the default model's last layer reads (box head and ImageNet parts, each
  unit length),
* ``crop``: every proposal cropped from the photo (``--context`` on each side), resized to
  ``--crop-size`` square, embedded by ImageNet MobileNetV2 (all 19 blocks, average-pooled, 1280-d),
* ``last_layer+crop``: both, each part unit length,

each over all the RPN's test proposals and over only its ``--top`` best, and as a cascade: only
the ``--cascade`` proposals the last layer ranks best for a novel class re-scored with the crops
(what a robot re-embedding a few candidates a frame would see). For each it imprints the novel classes from the K-shot boxes,
centred on the shot photos' background proposals, against one background prototype (no
fine-tuning, no box regression), scores every proposal by the softmax of the scaled cosines and
reports novel AP50 of the proposal boxes and, per class, the share of eval photos showing the
class with a proposal on an instance (IoU >= 0.5) scoring above what 5 % of the photos without the
class reach (the robot-side "other objects at <= 5 % false alarms" figure), with its ceiling.

    .venv/bin/python -m research.probe_crop_reembed --seeds 3 --shots 1 3 --json out.json

It also reports what the crops cost: milliseconds per crop on this thread, so a robot-side
budget (``--top`` crops a frame) can be read off against the detector's frame time.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torchvision.ops import box_iou

from research.probe_representation import BG_IOU, FALSE_ALARMS, SCALE, prototypes, score_proposals
from shared.detection.data import coco_ap, load_split, read_bgr, transformed_sample
from shared.detection.fewshot import k_shot_images
from shared.detection.model import feature_maps, imagenet_features, last_layer, load_checkpoint
from shared.paths import aquarium_dir, base_checkpoint

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


class CropEmbedder:
    """ImageNet MobileNetV2 (every block, average-pooled) on square crops of the photo."""

    def __init__(self, features: torch.nn.Module, size: int, context: float, batch: int = 32):
        self.features, self.size, self.context, self.batch = features.eval(), int(size), float(context), int(batch)
        self.seconds, self.crops = 0.0, 0

    def crops_of(self, bgr: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        h, w = bgr.shape[:2]
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        out = np.empty((len(boxes), self.size, self.size, 3), np.float32)
        for i, (x0, y0, x1, y1) in enumerate(boxes):
            cw, ch = (x1 - x0) * self.context, (y1 - y0) * self.context
            a, b = int(max(0, np.floor(x0 - cw))), int(max(0, np.floor(y0 - ch)))
            c, d = int(min(w, np.ceil(x1 + cw))), int(min(h, np.ceil(y1 + ch)))
            c, d = max(c, a + 1), max(d, b + 1)
            out[i] = cv2.resize(rgb[b:d, a:c], (self.size, self.size), interpolation=cv2.INTER_LINEAR)
        return (out / 255.0 - MEAN) / STD

    @torch.inference_mode()
    def __call__(self, bgr: np.ndarray, boxes: np.ndarray) -> torch.Tensor:
        t0 = time.perf_counter()
        x = torch.from_numpy(self.crops_of(bgr, boxes)).permute(0, 3, 1, 2)
        parts = [self.features(x[i:i + self.batch].contiguous(memory_format=torch.channels_last)).mean((2, 3))
                 for i in range(0, len(x), self.batch)]
        self.seconds += time.perf_counter() - t0
        self.crops += len(boxes)
        return torch.cat(parts) if parts else torch.zeros(0, 1280)


@torch.inference_mode()
def representations(model, embed: CropEmbedder, im, with_gt: bool):
    """(kinds -> (P [+ G], D), boxes in the photo's pixels, P, G boxes in the photo's pixels)."""
    bgr = read_bgr(im.path)
    il, _ = transformed_sample(model, bgr)
    fm = feature_maps(model, il.tensors)
    props = model.rpn(il, fm)[0][0]
    ih, iw = il.image_sizes[0]
    h, w = bgr.shape[:2]
    scale = torch.tensor([w / iw, h / ih, w / iw, h / ih])
    gt = torch.as_tensor(np.asarray(im.boxes, np.float32)).reshape(-1, 4) if with_gt else torch.zeros(0, 4)
    boxes = torch.cat([props * scale, gt])                     # the photo's pixels
    rh = model.roi_heads
    head = rh.box_head(rh.box_roi_pool(fm, [boxes / scale], il.image_sizes))
    ll = last_layer(model).normalized(head)
    crop = F.normalize(embed(bgr, boxes.numpy()), dim=1)
    return {"last_layer": ll, "crop": crop, "last_layer+crop": torch.cat([ll, crop], 1)}, boxes, len(props), gt


def score(ev_reps, kind, W, novel, eval_imgs, top: int, cascade: tuple | None = None):
    """(detections per photo for coco_ap, per-class photo-level hit rates) over the first ``top``
    proposals, or with ``cascade = (kind0, W0, m)``: the ``m`` proposals that ``kind0`` scores
    highest for any novel class, re-scored by ``kind`` (what a robot re-embedding only its best
    candidates would see)."""
    def photos():
        for (rep, boxes, P, _), im in zip(ev_reps, eval_imgs):
            if cascade:
                kind0, W0, m = cascade
                first = (SCALE * F.normalize(rep[kind0][:P], dim=1) @ W0.T).softmax(1)[:, 1:].max(1)[0]
                idx = first.topk(min(m, P))[1]
            else:
                idx = torch.arange(min(P, top) if top else P)
            yield (SCALE * F.normalize(rep[kind][idx], dim=1) @ W.T).softmax(1)[:, 1:], boxes[idx], im
    return score_proposals(photos(), novel)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m research.probe_crop_reembed", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="", help="a pyramid model with the semantic part (default: the committed one)")
    ap.add_argument("--dataset", default="", help="YOLO data set (default ../shared/data/aquarium)")
    ap.add_argument("--novel", default="puffin,starfish,stingray")
    ap.add_argument("--shots", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--seeds", type=int, default=3, help="K-shot draws per shot count (seeds 0..N-1)")
    ap.add_argument("--top", type=int, default=30, help="also score only the RPN's best N proposals (0: only all)")
    ap.add_argument("--cascade", type=int, default=5,
                    help="also re-score only the N proposals the last layer ranks best (0: no cascade)")
    ap.add_argument("--crop-size", type=int, default=128)
    ap.add_argument("--context", type=float, default=0.1, help="context added on each side, a share of the box")
    ap.add_argument("--max-eval-images", type=int, default=0, help="the first N valid+test photos (0 = all)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 beside other torch work)")
    ap.add_argument("--json", default="", help="also write every run's numbers here")
    args = ap.parse_args(argv)
    if args.seeds < 1 or not args.shots or min(args.shots) < 1 or args.max_eval_images < 0 or args.top < 0 or args.cascade < 0:
        ap.error("--seeds and --shots must be >= 1, --max-eval-images, --top and --cascade >= 0")
    if args.crop_size < 32 or not 0 <= args.context <= 1 or args.threads < 1:
        ap.error("--crop-size must be >= 32, --context in [0, 1], --threads >= 1")
    torch.set_num_threads(args.threads)
    novel = [c.strip() for c in args.novel.split(",") if c.strip()]
    dataset = args.dataset or str(aquarium_dir())
    model = load_checkpoint(base_checkpoint(args.checkpoint)).eval()
    if not getattr(model.backbone, "semantic", False):
        ap.error("the checkpoint has no semantic part: this probe compares against the default model's last layer")
    embed = CropEmbedder(imagenet_features(model), args.crop_size, args.context)  # ImageNet's, if tuned
    train, _ = load_split(dataset, ["train"])
    eval_imgs, _ = load_split(dataset, ["valid", "test"], keep=novel)
    if args.max_eval_images:
        eval_imgs = eval_imgs[: args.max_eval_images]
    t0 = time.time()
    ev_reps = [representations(model, embed, im, False) for im in eval_imgs]
    ms_crop = 1000 * embed.seconds / max(1, embed.crops)
    print(f"probe: {len(eval_imgs)} eval photos in {time.time() - t0:.0f} s; {ms_crop:.1f} ms a crop "
          f"({args.crop_size} px, {args.threads} thread(s))", file=sys.stderr)
    kinds = list(ev_reps[0][0])
    tops = [0] + ([args.top] if args.top else [])
    cells = [(kd, top, False) for kd in kinds for top in tops]
    if args.cascade:
        cells += [(kd, 0, True) for kd in kinds if kd != "last_layer"]

    def label(top, casc):
        return f"the last layer's best {args.cascade}" if casc else (f"the RPN's best {top}" if top else "all")
    runs = []
    for seed in range(args.seeds):
        for k in args.shots:
            shots = {c: {"fg": {kd: [] for kd in kinds}, "bg": {kd: [] for kd in kinds}} for c in novel}
            for c in novel:
                for i, idx in k_shot_images(train, c, k, seed):
                    rep, boxes, P, gt = representations(model, embed, train[i], True)
                    far = box_iou(boxes[:P], gt).max(1)[0] < BG_IOU if len(gt) else torch.ones(P, dtype=torch.bool)
                    for kd in kinds:
                        shots[c]["fg"][kd].append(rep[kd][P + torch.as_tensor(idx)])
                        shots[c]["bg"][kd].append(rep[kd][:P][far])
            W = {kd: prototypes(shots, kd, novel) for kd in kinds}
            for kd, top, casc in cells:
                cascade = ("last_layer", W["last_layer"], args.cascade) if casc else None
                dets, hits = score(ev_reps, kd, W[kd], novel, eval_imgs, top, cascade)
                ap50 = coco_ap(eval_imgs, dets, ["bg"] + novel, novel)
                runs.append({"seed": seed, "shots": k, "kind": kd, "top": top, "cascade": casc, "AP50": ap50["AP50"],
                             "per_class_AP50": {c: ap50["per_class"][c]["AP50"] for c in novel}, "images": hits})
                print(f"probe: seed {seed} {k}-shot {kd} {label(top, casc)}: AP50 {ap50['AP50']:.2f}", file=sys.stderr)
    print("| shots | representation | proposals | novel AP50 (proposal boxes) | "
          + " | ".join(f"{c}: photos hit at {FALSE_ALARMS:.0%} false alarms (ceiling)" for c in novel) + " |")
    print("|---|---|---|---|" + "---|" * len(novel))
    for k in args.shots:
        for kd, top, casc in cells:
            rs = [r for r in runs if r["shots"] == k and r["kind"] == kd and r["top"] == top and r["cascade"] == casc]
            a = [r["AP50"] for r in rs]
            out = []
            for c in novel:
                h = [r["images"][c]["hit"] * 100 for r in rs]
                out.append(f"{np.mean(h):.0f} % ({rs[0]['images'][c]['ceiling'] * 100:.0f} %)"
                           if rs[0]["images"][c]["photos"] else "no photos")
            print(f"| {k} | {kd} | {label(top, casc)} | {np.mean(a):.2f} ± {np.std(a):.2f} | " + " | ".join(out) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"command": " ".join(["python -m research.probe_crop_reembed"] + [
            str(a) for a in (sys.argv[1:] if argv is None else argv)]), "checkpoint": str(base_checkpoint(args.checkpoint)),
            "eval_images": len(eval_imgs), "ms_per_crop": ms_crop, "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
