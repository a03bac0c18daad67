"""After one box on a new object, does the robot box that object in the next frames of the move?

A research probe, not part of the product (docs/detector.md, "Where a new class is lost"). It
plays the default mission replay (all source photos; the camera pans and zooms across each for
8-15 frames) and, for every camera move over a photo that shows a novel class, starts from the
base checkpoint's last layer and

1. annotates one box of that class on the move's first frame through the real trainer
   (:class:`services.base.trainer.TrainerCore`: centred imprint, then ``--iterations`` steps of
   the weighted mixture with the base K-shot pool, ``--ratio`` r);
2. runs the robot's detector (:func:`shared.detection.model.detect`, threshold 0.5) on the move's other
   frames and on every 25th frame of the replay that shows no novel class.

It also runs the detector on the frames of the replay's *other* moves over photos of the same
class (other objects: "later starfish scenes" in the demo), and counts such a move as hit when
one of its frames is. A frame counts as hit when a box of the class scoring at least the
threshold lies on an instance of it (IoU >= 0.5); a frame without novel classes is a false
alarm when any box of the class reaches the threshold. ``--iterations 0`` measures the imprint alone; ``--thresholds``
gives one table row per score threshold (the robot's is 0.5, ``detector.score_thresh``).

    .venv/bin/python research/probe_same_object.py --iterations 2000
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from services.base.trainer import DEFAULT_CHECKPOINT, TrainerCore  # noqa: E402
from shared.detection.boxes import on_instance, truth_of  # noqa: E402
from shared.detection.data import load_split  # noqa: E402
from shared.detection.model import detect, last_layer, load_checkpoint, set_test_proposals  # noqa: E402
from shared.paths import aquarium_dir  # noqa: E402
from shared.wire.protocol import Annotation  # noqa: E402
from shared.data.replay import MissionReplay, load_dataset  # noqa: E402

LOWEST = 0.05  # scores below this are never boxes (the model's box_score_thresh)


def best_on_instance(model, frame, cls: str) -> float:
    """The highest score of a ``cls`` box on an instance of it (``shared.detection.boxes.on_instance``); 0 if none."""
    gt = truth_of(frame.boxes, frame.labels, cls)
    return max([d.score for d in detect(model, frame.image, LOWEST) if d.label == cls and on_instance(d.box, gt)],
               default=0.0)


def best_anywhere(model, frame, cls: str) -> float:
    return max([d.score for d in detect(model, frame.image, LOWEST) if d.label == cls], default=0.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--novel", default="puffin,starfish,stingray")
    ap.add_argument("--iterations", type=int, default=2000, help="fine-tuning steps after the imprint (0 = imprint only)")
    ap.add_argument("--ratio", type=float, default=3.0, help="trainer.ratio")
    ap.add_argument("--seed", type=int, default=0, help="replay seed")
    ap.add_argument("--thresholds", type=float, nargs="+", default=[0.5], help="score thresholds to report")
    ap.add_argument("--dataset", default="", help="YOLO data set (default ../shared/data/aquarium)")
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="base detector checkpoint")
    ap.add_argument("--proposals", type=int, default=0,
                    help="RPN proposals per frame on the robot's side (default: the checkpoint's, 150)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    novel = [c.strip() for c in args.novel.split(",") if c.strip()]
    dataset = args.dataset or str(aquarium_dir())
    model = load_checkpoint(args.checkpoint)
    set_test_proposals(model, args.proposals)
    base_layer = copy.deepcopy(last_layer(model))
    replay = MissionReplay(load_dataset(dataset), size=(320, 320), seed=args.seed, boring_classes=("fish",))
    moves: dict[tuple[int, str], list] = {}
    for i in range(len(replay)):
        f = replay.frame(i)
        for c in novel:
            if c in f.labels:
                moves.setdefault((f.segment, c), []).append(f)
    without = [f for f in (replay.frame(i) for i in range(0, len(replay), 25)) if not set(novel) & set(f.labels)]
    base_images, _ = load_split(dataset, ["train"], keep=base_layer.class_names)
    tmp = Path(tempfile.mkdtemp())
    rows = []
    t0 = time.time()
    for (segment, cls), frames in sorted(moves.items()):
        if len(frames) < 3:
            continue
        model.roi_heads.box_predictor = copy.deepcopy(base_layer)  # every object starts from the base model
        core = TrainerCore(model, None, tmp, ratio=args.ratio)
        core.add_base_images(base_images, 3)
        first = frames[0]
        cv2.imwrite(str(tmp / "scene.jpg"), first.image, [cv2.IMWRITE_JPEG_QUALITY, 85])
        box = truth_of(first.boxes, first.labels, cls)[0]
        h, w = first.image.shape[:2]
        core.on_annotation("probe", Annotation("probe", "robot", 1, "scene.jpg", w, h,
                                               [{"box": box, "label": cls, "score": 1.0}], 0.0).encode())
        for _ in range(args.iterations):
            core.ft.step(core.sampler.sample(core.batch))
        later = np.array([best_on_instance(model, f, cls) for f in frames[1:]])
        alarms = np.array([best_anywhere(model, f, cls) for f in without])
        others = np.array([max(best_on_instance(model, f, cls) for f in fs)
                           for (seg, c), fs in sorted(moves.items()) if c == cls and seg != segment and len(fs) >= 3])
        rows.append((cls, later, alarms, others))
        t = args.thresholds[0]
        print(f"probe: move {segment} ({cls}): {int((later >= t).sum())} of {len(later)} later frames hit at {t:g}, "
              f"other moves of the class hit {int((others >= t).sum())} of {len(others)}, "
              f"false alarms {np.mean(alarms >= t):.0%} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    print(f"{len(rows)} camera moves over photos of {', '.join(novel)}; false alarms on {len(without)} frames "
          f"without them; {args.iterations} iterations, r = {args.ratio:g}")
    print("| threshold | class | moves | later frames hit | moves with a hit | other moves of the class hit | false alarms |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for t in args.thresholds:
        for c in novel + ["all"]:
            sel = [r for r in rows if c in ("all", r[0])]
            if sel:
                share = np.array([np.mean(r[1] >= t) for r in sel])
                print(f"| {t:g} | {c} | {len(sel)} | {share.mean():.0%} | {np.mean(share > 0):.0%} | "
                      f"{np.mean([np.mean(r[3] >= t) for r in sel]):.0%} | {np.mean([np.mean(r[2] >= t) for r in sel]):.0%} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
