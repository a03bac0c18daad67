"""Research probe: after one box on a new object, how often the robot boxes it (and its class) in later frames.

Not part of the product (docs/detector.md, "Where a new class is lost"). It plays the default
mission replay (all source photos; the camera pans and zooms across each for 8-15 frames) and,
for every camera move over a photo that shows a novel class, starts from the base checkpoint's
last layer and

1. annotates one box of that class on the move's first frame through the real trainer
   (:class:`services.base.trainer.TrainerCore`: centred imprint, then ``--iterations`` steps of
   the weighted mixture with the trainer's base pool, ``--base-shots`` (default
   ``trainer.base_shots``), ``--ratio`` r), its head as the trainer publishes it (``--imprint-blend``);
2. runs the robot's detector (:func:`shared.detection.model.detect`, threshold 0.5) on the move's other
   frames and on every 25th frame of the replay that shows no novel class.

It also runs the detector on the frames of the replay's *other* moves over photos of the same
class (other objects: "later starfish scenes" in the demo), and counts such a move as hit when
one of its frames is. A frame counts as hit when a box of the class scoring at least the
threshold lies on an instance of it (IoU >= 0.5); a frame without novel classes is a false
alarm when any box of the class reaches the threshold. ``--iterations 0`` measures the imprint alone; ``--thresholds``
gives one table row per score threshold (the robot's is 0.5, ``detector.score_thresh``), and
``--false-alarm-rates`` one per rate at which each head's own threshold is calibrated on the trainer's
calibration photos (``--calibration-images`` base photos outside the pool, as ``trainer.calibration_images``:
shared.detection.calibrate); the replay's frames of those photos are left out of the false alarms.
``--scores FILE`` writes every move's scores (JSON) for other thresholds.

    .venv/bin/python -m research.probe_same_object --iterations 2000

``--max-photos N`` (the replay's first N photos), ``--max-moves N`` (the first N moves probed;
the other moves of the class still count) and a few ``--iterations`` make a quick run.
"""
from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from services.base.trainer import TrainerCore
from shared.data.datasets import load_dataset
from shared.data.replay import MissionReplay
from shared.detection.boxes import on_instance, truth_of
from shared.detection.calibrate import photo_scores, threshold_at
from shared.detection.data import load_split
from shared.detection.model import detect, last_layer, load_checkpoint, robot_view, set_test_proposals
from shared.paths import aquarium_dir, base_checkpoint
from shared.wire.protocol import Annotation

LOWEST = 0.05  # scores below this are never boxes (the model's box_score_thresh)


def best_on_instance(model, frame, cls: str) -> float:
    """The highest score of a ``cls`` box on an instance of it (``shared.detection.boxes.on_instance``); 0 if none."""
    gt = truth_of(frame.boxes, frame.labels, cls)
    return max([d.score for d in detect(model, frame.image, LOWEST) if d.label == cls and on_instance(d.box, gt)],
               default=0.0)


def best_anywhere(model, frame, cls: str) -> float:
    return max([d.score for d in detect(model, frame.image, LOWEST) if d.label == cls], default=0.0)


def frame_labels(replay: MissionReplay, i: int) -> set[str]:
    """The classes frame ``i`` shows, from the replay's plan (no rendering)."""
    return {replay.class_names[c] for c in replay.boxes(i)[1]}


def share(hits: np.ndarray, t: float) -> float:
    """The share of ``hits`` at or above ``t``; nan for none (no other move of the class)."""
    return float(np.mean(hits >= t)) if len(hits) else float("nan")


def pct(v: float) -> str:
    return "-" if np.isnan(v) else f"{v:.0%}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m research.probe_same_object", description=__doc__.split("\n")[0])
    ap.add_argument("--novel", default="puffin,starfish,stingray")
    ap.add_argument("--iterations", type=int, default=2000, help="fine-tuning steps after the imprint (0 = imprint only)")
    ap.add_argument("--ratio", type=float, default=None, help="trainer.ratio (default: the config's)")
    ap.add_argument("--mirror-shots", action=argparse.BooleanOptionalAction, default=True,
                    help="trainer.mirror_shots: the box also embedded in the mirrored frame (the trainer's default)")
    ap.add_argument("--imprint-blend", type=float, default=None, metavar="SHARE",
                    help="trainer.imprint_blend: the head scored as the trainer publishes it (default: the config's)")
    ap.add_argument("--base-shots", type=int, default=None,
                    help="the trainer's base pool, an N-shot set of each base class (default: trainer.base_shots)")
    ap.add_argument("--seed", type=int, default=0, help="replay seed")
    ap.add_argument("--thresholds", type=float, nargs="+", default=[0.5], help="score thresholds to report")
    ap.add_argument("--false-alarm-rates", type=float, nargs="*", default=[],
                    help="rows with each head's threshold calibrated at these rates (trainer.calibration_false_alarms)")
    ap.add_argument("--calibration-images", type=int, default=None,
                    help="calibration photos (default: trainer.calibration_images)")
    ap.add_argument("--floor", type=float, default=None, help="lowest calibrated threshold (default: trainer.calibration_floor)")
    ap.add_argument("--scores", default="", help="write every move's scores to this JSON file")
    ap.add_argument("--dataset", default="", help="YOLO data set (default ../shared/data/aquarium)")
    ap.add_argument("--checkpoint", default=str(base_checkpoint()), help="base detector checkpoint")
    ap.add_argument("--proposals", type=int, default=0,
                    help="RPN proposals per frame on the robot's side (default: the checkpoint's, 150)")
    ap.add_argument("--max-photos", type=int, default=0, help="play only the replay's first N photos (0 = all)")
    ap.add_argument("--max-moves", type=int, default=0, help="probe only the first N moves over a novel class (0 = all)")
    ap.add_argument("--false-alarm-every", type=int, default=25,
                    help="false alarms on every Nth frame of the replay that shows no novel class")
    args = ap.parse_args(argv)
    from shared.config import load_config
    tcfg = load_config(env={}).trainer
    args.base_shots = tcfg.base_shots if args.base_shots is None else args.base_shots
    args.calibration_images = tcfg.calibration_images if args.calibration_images is None else args.calibration_images
    args.floor = tcfg.calibration_floor if args.floor is None else args.floor
    args.ratio = tcfg.ratio if args.ratio is None else args.ratio
    args.imprint_blend = tcfg.imprint_blend if args.imprint_blend is None else args.imprint_blend
    if args.false_alarm_rates and args.calibration_images <= 0:
        ap.error("--false-alarm-rates needs calibration photos (--calibration-images > 0)")
    if args.iterations < 0 or args.base_shots < 0 or args.max_photos < 0 or args.max_moves < 0 or args.false_alarm_every < 1:
        ap.error("--iterations, --base-shots, --max-photos and --max-moves must be >= 0, --false-alarm-every >= 1")
    torch.set_num_threads(1)
    novel = [c.strip() for c in args.novel.split(",") if c.strip()]
    dataset = args.dataset or str(aquarium_dir())
    model = load_checkpoint(args.checkpoint)
    set_test_proposals(model, args.proposals)
    base_layer = copy.deepcopy(last_layer(model))
    replay = MissionReplay(load_dataset(dataset), size=(320, 320), seed=args.seed, boring_classes=("fish",),
                           max_images=args.max_photos or None)
    # the moves over a novel class (the frames of the move that show it), found from the plan
    moves: dict[tuple[int, str], list] = {}
    for si, seg in enumerate(replay.segments):
        for i in range(seg.start, seg.start + seg.count):
            for c in novel:
                if c in frame_labels(replay, i):
                    moves.setdefault((si, c), []).append(i)
    moves = {k: [replay.frame(i) for i in v] for k, v in sorted(moves.items()) if len(v) >= 3}
    base_images, _ = load_split(dataset, ["train"], keep=base_layer.class_names)
    # the base pool and the calibration photos, drawn as the trainer draws them and cached once (the frozen
    # part is the same for every move); the calibration photos never count as false-alarm frames
    t0 = time.time()
    cached = TrainerCore(model, None, Path("."), ratio=args.ratio)
    cached.queue_base_images(base_images, args.base_shots)
    cached.queue_calibration_images(base_images, args.calibration_images)
    calibration_paths = {str(Path(im.path).resolve()) for im in cached.calibration_pending}
    while cached.cache_base_image():
        pass
    pool, calibration = list(cached.ft.pool.values()), cached.calibration.photos
    without = [replay.frame(i) for i in range(0, len(replay), args.false_alarm_every)
               if not set(novel) & frame_labels(replay, i)
               and str(Path(replay.source_of(i).path).resolve()) not in calibration_paths]
    probed = list(moves.items())[: args.max_moves or None]
    rows = []
    with tempfile.TemporaryDirectory(prefix="probe-same-object-") as tmpdir:
        tmp = Path(tmpdir)
        for (segment, cls), frames in probed:
            model.roi_heads.box_predictor = copy.deepcopy(base_layer)  # every object starts from the base model
            core = TrainerCore(model, None, tmp, ratio=args.ratio, mirror_shots=args.mirror_shots,
                               imprint_blend=args.imprint_blend)
            core.add_base_caches(pool)
            first = frames[0]
            cv2.imwrite(str(tmp / "scene.jpg"), first.image, [cv2.IMWRITE_JPEG_QUALITY, 85])
            box = truth_of(first.boxes, first.labels, cls)[0]
            h, w = first.image.shape[:2]
            core.on_annotation("probe", Annotation("probe", "robot", 1, "scene.jpg", w, h,
                                                   [{"box": box, "label": cls, "score": 1.0}], 0.0).encode())
            for _ in range(args.iterations):
                core.ft.step(core.sampler.sample(core.batch))
            model.roi_heads.box_predictor = core.head_predictor()  # the head as the robot gets it
            later = np.array([best_on_instance(model, f, cls) for f in frames[1:]])
            alarms = np.array([best_anywhere(model, f, cls) for f in without])
            others = np.array([max(best_on_instance(model, f, cls) for f in fs)
                               for (seg, c), fs in moves.items() if c == cls and seg != segment])
            calib = photo_scores(last_layer(model), calibration, [last_layer(model).slot_of(cls)],
                                 robot_view(model))[:, 0].numpy()
            rows.append((cls, later, alarms, others, calib, segment))
            t = args.thresholds[0]
            print(f"probe: move {segment} ({cls}): {int((later >= t).sum())} of {len(later)} later frames hit at {t:g}, "
                  f"other moves of the class hit {int((others >= t).sum())} of {len(others)}, "
                  f"false alarms {pct(share(alarms, t))} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    print(f"{len(rows)} camera moves over photos of {', '.join(novel)}; false alarms on {len(without)} frames "
          f"without them; {args.iterations} iterations, r = {args.ratio:g}, base pool {len(pool)} images "
          f"({args.base_shots}-shot), {len(calibration)} calibration photos")
    print("| threshold | class | moves | later frames hit | moves with a hit | other moves of the class hit | false alarms |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    # a row per fixed threshold, then per calibration rate (each head at its own threshold: the mean shown)
    settings = [(f"{t:g}", False, lambda r, t=t: t) for t in args.thresholds]
    settings += [(f"calibrated at {q:.1%}", True, lambda r, q=q: threshold_at(r[4], q, args.floor))
                 for q in args.false_alarm_rates]
    for name, calibrated, thr in settings:
        for c in novel + ["all"]:
            sel = [(r, thr(r)) for r in rows if c in ("all", r[0])]
            if sel:
                later = np.array([share(r[1], t) for r, t in sel])
                others = [share(r[3], t) for r, t in sel if len(r[3])]
                alarms = [share(r[2], t) for r, t in sel if len(r[2])]
                mean_t = f" (mean {np.mean([t for _, t in sel]):.2f})" if calibrated else ""
                print(f"| {name}{mean_t} | {c} | {len(sel)} | {later.mean():.0%} | {np.mean(later > 0):.0%} | "
                      f"{pct(np.mean(others)) if others else '-'} | {pct(np.mean(alarms)) if alarms else '-'} |")
    if args.scores:
        import json
        Path(args.scores).write_text(json.dumps({
            "settings": {k: v for k, v in vars(args).items() if k != "scores"},
            "false_alarm_frames": len(without),
            "moves": [{"segment": int(r[5]), "class": r[0], "later": r[1].tolist(), "false_alarms": r[2].tolist(),
                       "others": r[3].tolist(), "calibration": r[4].tolist()} for r in rows]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
