"""Research probe: why ``make bench`` sees no robot box on a held-out instance after its annotation.

Not part of the product (docs/detector.md, "The bench's annotation, offline"). ``make bench``
(benchmarks/detector.py) annotates the first of three training photos of ``--novel`` (stingray) and
watches the robot's detector on six held-out photos of it for 60 s. This probe replays that
offline for each of the three photos in turn, through the real trainer
(:class:`services.base.trainer.TrainerCore`: its base pool and ``--calibration-images`` calibration
photos cached first, as a trainer that has been running has them) and the real robot detector
(:class:`services.robot.detector.OnboardDetector`, which takes each head as the robot does). For
every shot photo and head (after ``--iterations`` fine-tuning steps) one table row: the head's
calibrated threshold for the class, the held-out photos with a box of it on one of its instances
(IoU >= 0.5) at that threshold, the highest score of such a box over the held-out photos, and the
highest score of a box of the class on none of its instances, with the labelled object that box
overlaps most (its class and IoU; "nothing" below IoU 0.1).

    .venv/bin/python -m research.probe_bench_annotation --iterations 100 300 1000
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
import time

import torch

from services.base.trainer import core_from_config
from services.robot.detector import OnboardDetector
from shared.config import load_config
from shared.detection.boxes import iou, on_instance, truth_of
from shared.detection.data import load_split, photos_of
from shared.detection.model import detect, load_checkpoint, read_bgr
from shared.paths import aquarium_dir, base_checkpoint
from shared.wire.protocol import Annotation
from research.probe_same_object import LOWEST

SHOT_PHOTOS, HELD_OUT_PHOTOS = 3, 6  # as benchmarks/detector.py (tests/test_research.py holds them equal)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=str(base_checkpoint()))
    p.add_argument("--novel", default="stingray", help="the bench's class (benchmarks/detector.py)")
    p.add_argument("--shots", type=int, nargs="+", default=[0, 1, 2],
                   help="which of the bench's three shot photos to annotate (the bench annotates 0)")
    p.add_argument("--iterations", type=int, nargs="+", default=[100, 300, 1000],
                   help="fine-tuning steps after the annotation at which a head is taken (the first: trainer.first_head_iters)")
    p.add_argument("--calibration-images", type=int, default=None,
                   help="calibration photos cached before the annotation (default trainer.calibration_images)")
    p.add_argument("--threads", type=int, default=1)
    return p.parse_args(argv)


def nearest_object(box, photo) -> str:
    """The labelled object of ``photo`` that ``box`` overlaps most: "fish@0.71"; "nothing" below IoU 0.1."""
    best = max(((iou(box, b), lab) for b, lab in zip(photo.boxes.tolist(), photo.labels)), default=(0.0, ""))
    return f"{best[1]}@{best[0]:.2f}" if best[0] >= 0.1 else "nothing"


def describe(boxes: list[dict], photo) -> str:
    """"40x22 at (0, 490) of 384x512": each annotated box's size and corner in the photo."""
    return ", ".join(f"{round(x2 - x1)}x{round(y2 - y1)} at ({round(x1)}, {round(y1)})"
                     for x1, y1, x2, y2 in (b["box"] for b in boxes)) + f" of {photo.width}x{photo.height}"


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(max(1, args.threads))
    if any(not 0 <= s < SHOT_PHOTOS for s in args.shots) or any(n < 0 for n in args.iterations):
        raise SystemExit(f"--shots are 0..{SHOT_PHOTOS - 1} (the bench's shot photos); --iterations >= 0")
    cfg = load_config(env={})
    if args.calibration_images is not None:
        cfg.override({("trainer", "calibration_images"): int(args.calibration_images)})
    shots = photos_of(str(aquarium_dir()), "train", args.novel, SHOT_PHOTOS)
    held = photos_of(str(aquarium_dir()), "valid", args.novel, HELD_OUT_PHOTOS)
    if len(shots) < max(args.shots) + 1 or not held:
        raise SystemExit(f"the data set has too few photos of {args.novel!r} for the bench")
    # every label of the held-out photos, not only the novel class's, to say what a false box lies on
    full = {str(im.path): im for im in load_split(str(aquarium_dir()), ["valid"])[0]}
    held_imgs = [(full[str(h.path)], read_bgr(h.path)) for h in held]

    start = time.perf_counter()
    core = core_from_config(cfg, load_checkpoint(args.checkpoint), keep_state=False, image_root=aquarium_dir())
    while core.cache_base_image():
        pass
    print(f"{args.novel}: {len(held)} held-out photos (make bench's); base pool {len(core.ft.pool)} images, "
          f"{len(core.calibration.photos)} calibration photos cached in {time.perf_counter() - start:.0f} s; "
          f"{args.threads} thread(s)")
    print()
    print("| shot photo | its box (px) | steps | threshold | held-out photos hit | best on an instance "
          "| best elsewhere | it lies on |")
    print("|---|---|---:|---:|---:|---:|---:|---|")
    for s in args.shots:
        shot = shots[s]
        trainer = copy.deepcopy(core)
        robot = OnboardDetector(load_checkpoint(args.checkpoint), "probe", cfg.detector.score_thresh)
        boxes = [{"box": [float(c) for c in b], "label": lab, "score": 1.0}
                 for b, lab in zip(shot.boxes.tolist(), shot.labels) if lab == args.novel]
        ann = Annotation(f"probe-{s}", "probe", 0, os.path.relpath(shot.path, aquarium_dir()), shot.width,
                         shot.height, boxes, time.time())
        if trainer.on_annotation("probe", ann.encode(), store=False) is None:
            raise SystemExit(f"the trainer refused the annotation of {shot.path}")
        done = 0
        for steps in sorted(set(args.iterations)):
            while done < steps and trainer.wants_training():
                done += trainer.train(1.0, steps - done)
            robot.on_head("probe", trainer.next_head())
            thresh = robot.thresholds.get(args.novel, robot.score_thresh)
            hit, on_best, off_best, off_on = 0, 0.0, 0.0, "-"
            for photo, img in held_imgs:
                gt = truth_of(photo.boxes.tolist(), photo.labels, args.novel)
                dets = [d for d in detect(robot.model, img, LOWEST, calibrated=False) if d.label == args.novel]
                on = [d.score for d in dets if on_instance(d.box, gt)]
                hit += any(v >= thresh for v in on)
                on_best = max([on_best, *on])
                for d in dets:
                    if not on_instance(d.box, gt) and d.score > off_best:
                        off_best, off_on = d.score, nearest_object(d.box, photo)
            print(f"| {os.path.basename(shot.path)[:8]} ({s}) | {describe(boxes, shot)} | {done} | {thresh:.2f} "
                  f"| {hit} / {len(held)} | {on_best:.2f} | {off_best:.2f} | {off_on} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
