"""Research probe: the share of novel-class objects the RPN proposes, and what more proposals cost.

Not part of the product (docs/detector.md, "More proposals"). For each number of RPN proposals
per frame (``detector.proposals`` on the robot) it reports the share of the novel classes'
instances in the valid+test photos that some proposal covers at IoU >= 0.5 (the base RPN never
learnt their objectness, and no last layer can box an object with no proposal on it), and the
base checkpoint's whole inference time per photo on one thread.

    .venv/bin/python -m research.probe_proposals --proposals 150 300 600 1000

``--max-images N`` (the first N photos showing a novel class) and ``--timing-images`` make a
quick run.

``--crop-top N ... --crop-nms T ...`` adds a second table for a crop model's rows: of the
model's own test proposals, the share of novel instances covered by the N proposals it would crop,
chosen as the best N after a further non-maximum suppression at IoU T (1.0 = none: the RPN's best N,
what ``CropRoIPool`` takes today). A lower T spreads the crops over more objects of a crowded photo.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torchvision.models.detection.image_list import ImageList
from torchvision.ops import box_iou, nms

from shared.detection.boxes import ON_INSTANCE_IOU
from shared.detection.data import load_split, read_bgr, transformed_input
from shared.detection.model import feature_maps, imagenet_rgb_tensor, load_checkpoint, set_test_proposals
from shared.paths import aquarium_dir, base_checkpoint


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m research.probe_proposals", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=str(base_checkpoint()))
    ap.add_argument("--dataset", default="", help="YOLO data set (default ../shared/data/aquarium)")
    ap.add_argument("--novel", default="puffin,starfish,stingray")
    ap.add_argument("--proposals", type=int, nargs="+", default=[150, 300, 600, 1000])
    ap.add_argument("--max-images", type=int, default=0, help="the first N photos showing a novel class (0 = all)")
    ap.add_argument("--timing-images", type=int, default=30, help="photos timed per setting (twice; the second pass counts)")
    ap.add_argument("--crop-top", type=int, nargs="*", default=[], help="crop rows per frame to measure")
    ap.add_argument("--crop-nms", type=float, nargs="*", default=[1.0], help="IoU of the NMS before the crop rows")
    args = ap.parse_args(argv)
    if args.timing_images < 1 or args.max_images < 0 or not args.proposals or min(args.proposals) < 1:
        ap.error("--timing-images and --proposals must be >= 1, --max-images >= 0")
    torch.set_num_threads(1)
    novel = [c.strip() for c in args.novel.split(",") if c.strip()]
    model = load_checkpoint(args.checkpoint).eval()
    photos, _ = load_split(args.dataset or str(aquarium_dir()), ["valid", "test"], keep=novel)
    photos = [im for im in photos if len(im.boxes)]
    if args.max_images:
        photos = photos[: args.max_images]
    covered = {n: {c: [0, 0] for c in novel} for n in args.proposals}
    rules = [(t, k) for t in args.crop_nms for k in args.crop_top]
    crop_cov = {r: {c: [0, 0] for c in novel} for r in rules}
    test_n = model.config.rpn_post_nms_test
    with torch.inference_mode():
        for im in photos:
            x, gt, _ = transformed_input(model, read_bgr(im.path), np.asarray(im.boxes, np.float32))
            fm = feature_maps(model, x)
            il = ImageList(x, [tuple(x.shape[-2:])])
            by_count = {}  # proposals per count, the RPN run once for each

            def proposals(n):
                if n not in by_count:
                    set_test_proposals(model, n)
                    by_count[n] = model.rpn(il, fm)[0][0]
                return by_count[n]

            if rules:
                props = proposals(test_n)
                # the RPN returns its proposals best first: a decreasing score keeps that order
                rank = torch.arange(len(props), 0, -1, dtype=torch.float32)
                for t, k in rules:
                    keep = (nms(props, rank, t) if t < 1 else torch.arange(len(props)))[:k]
                    best = box_iou(gt, props[keep]).max(1)[0] if len(keep) else torch.zeros(len(gt))
                    for j, c in enumerate(im.labels):
                        crop_cov[(t, k)][c][1] += 1
                        crop_cov[(t, k)][c][0] += int(best[j] >= ON_INSTANCE_IOU)
            for n in args.proposals:
                props = proposals(n)
                best = box_iou(gt, props).max(1)[0] if len(props) else torch.zeros(len(gt))
                for j, c in enumerate(im.labels):
                    covered[n][c][1] += 1
                    covered[n][c][0] += int(best[j] >= ON_INSTANCE_IOU)
        timed = [imagenet_rgb_tensor(read_bgr(im.path)) for im in photos[: args.timing_images]]
        ms = {}
        for n in args.proposals:
            set_test_proposals(model, n)
            for _ in range(2):  # the first pass warms up
                t0 = time.perf_counter()
                for t in timed:
                    model([t])
                ms[n] = (time.perf_counter() - t0) / len(timed) * 1000
    print(f"{len(photos)} valid+test photos with {', '.join(novel)}; inference timed on {len(timed)} of them, 1 thread")
    print("| proposals | " + " | ".join(f"{c} instances covered" for c in novel) + " | ms/photo | vs the first row |")
    print("|---:|" + "---:|" * (len(novel) + 2))
    for n in args.proposals:
        cells = [f"{a / b:.0%} of {b}" if b else "- of 0" for a, b in (covered[n][c] for c in novel)]
        print(f"| {n} | " + " | ".join(cells) + f" | {ms[n]:.0f} | {ms[n] / ms[args.proposals[0]]:.2f}x |")
    if rules:
        print(f"\ncrop rows among the model's {test_n} test proposals: novel instances covered at IoU >= {ON_INSTANCE_IOU}")
        print("| NMS IoU before the crop rows | crop rows | " + " | ".join(novel) + " | all |")
        print("|---:|---:|" + "---:|" * (len(novel) + 1))
        for t, k in rules:
            cc = crop_cov[(t, k)]
            tot = sum(a for a, _ in cc.values()), sum(b for _, b in cc.values())
            cells = [f"{a / b:.0%}" if b else "-" for a, b in (cc[c] for c in novel)]
            print(f"| {'none' if t >= 1 else t} | {k} | " + " | ".join(cells) + f" | {tot[0] / max(1, tot[1]):.0%} of {tot[1]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
