"""Detector benchmark figures for ``make bench``: ``bench_detector() -> dict``.

* ``detector_fps_320_1thread``: onboard detector (base checkpoint, BatchNorms folded as on the
  robot) frames/s on the camera's frames (``frame_size``: config camera.width x height, 320x320
  by default; the model resizes them to its input), 1 thread; ``detector_fps_320_1thread_unfolded``:
  the same model unfolded, measured in turns with it; ``detector_fps_320_1thread_taught_class``:
  the folded model with one class imprinted, in the same turns (a crop model embeds
  ``detector_crops_per_frame_taught_class`` crops a frame only then: docs/detector.md, "Crops");
* ``finetune_it_per_s``: last-layer iterations/s on cached box-head features (4 images x 128 RoIs);
* ``full_forward_it_per_s``: the same step through full forward passes (what the cache saves);
* ``annotation_to_detection_s``: an annotation put on Zenoh -> the robot's first detection of the
  new class (``BENCH_CLASS``) on a held-out photo (router, trainer and detector in this process, loopback);
  ``annotation_to_detection_by_class``: the same for each class of the data set the checkpoint does not
  know (each from its own first training photo, on its own six held-out photos, a fresh trainer each);
* ``head_payload_bytes`` (the trainer's head after the run, as sent: the slots that differ from the
  checkpoint) and ``head_payload_bytes_20_classes`` (20 taught classes, as sent; ``_whole``: a
  whole 20-class layer, as heads were sent before 2026-12-18).
"""
from __future__ import annotations

import copy
import os
import statistics
import threading
import time
from pathlib import Path

import numpy as np
import torch

from shared.detection.boxes import on_instance, truth_of
from shared.paths import aquarium_dir, base_checkpoint

CHECKPOINT = base_checkpoint()
SHOT_PHOTOS, HELD_OUT_PHOTOS = 3, 6  # the photos of a class annotated / watched (research/probe_bench_annotation.py)
BENCH_CLASS = "stingray"  # the class of the headline figures (annotation_to_detection_s, the bare imprint's)


def novel_classes(model, dataset: str | Path | None = None) -> list[str]:
    """The classes of ``dataset`` (default the aquarium set) that ``model`` was not trained on: the classes an
    operator would teach it."""
    from shared.detection.data import load_split
    from shared.detection.model import last_layer

    _, names = load_split(str(dataset or aquarium_dir()), ["train"])
    known = set(last_layer(model).class_names)
    return [c for c in names if c not in known]


def _images(novel: str = BENCH_CLASS):
    from shared.detection.data import photos_of

    return (photos_of(str(aquarium_dir()), "train", novel, SHOT_PHOTOS),
            photos_of(str(aquarium_dir()), "valid", novel, HELD_OUT_PHOTOS))


def _with_taught_class(robot_model, model, shot):
    """A copy of the (folded) robot model whose last layer has one class imprinted from ``shot``'s
    boxes (cached on the unfolded ``model``, as the trainer does), crops switched on if it reads them."""
    from shared.detection.fewshot import cache_image, imprint
    from shared.detection.model import last_layer, read_bgr, sync_crop_need

    c = cache_image(model, read_bgr(shot.path), shot.boxes, list(shot.labels))
    taught = copy.deepcopy(robot_model)
    lab = sorted(set(shot.labels))[0]
    imprint(last_layer(taught), f"taught-{lab}", c.gt_features(lab), c.background_features())
    sync_crop_need(taught)
    return taught


def bench_fps(models, images, n: int = 30, size: tuple[int, int] | None = None) -> list[float]:
    """Frames/s of each model (median frame time), the models taking turns frame by frame so
    that a machine slowing down meanwhile slows them alike. ``size``: the photos resized to
    (width, height) first, as the camera sends them (default: as they are)."""
    import cv2

    from shared.detection.model import detect, read_bgr

    frames = [read_bgr(im.path) for im in images]
    if size:
        frames = [cv2.resize(f, size) for f in frames]
    for m in models:
        detect(m, frames[0])
    times: list[list[float]] = [[] for _ in models]
    for i in range(n):
        for m, ts in zip(models, times):
            t = time.perf_counter()
            detect(m, frames[i % len(frames)])
            ts.append(time.perf_counter() - t)
    return [1.0 / statistics.median(ts) for ts in times]


def bench_finetune(model, images, steps: int = 200) -> tuple[float, float]:
    import copy

    from shared.detection.model import last_layer, read_bgr
    from shared.detection.fewshot import FineTuner, cache_image, full_forward_loss, sample_rois, labels_for

    pred = copy.deepcopy(last_layer(model))
    ft = FineTuner(pred, seed=0)
    keys = []
    for i, im in enumerate(images[:4]):
        c = cache_image(model, read_bgr(im.path), im.boxes, im.labels, key=str(i))
        pred.add_class(im.labels[0])  # idempotent
        ft.add(c)
        keys.append(str(i))
    ft.step(keys)
    t = time.perf_counter()
    for _ in range(steps):
        ft.step(keys)
    cached = steps / (time.perf_counter() - t)
    # the same work through full forwards (backbone + box head per image), a few steps
    n, t = 3, time.perf_counter()
    for _ in range(n):
        for k in keys:
            c = ft.pool[k]
            idx = sample_rois(labels_for(c, pred), 128, 0.25, ft.gen)
            full_forward_loss(model, read_bgr(images[int(k)].path), c, idx)
    full = n / (time.perf_counter() - t)
    return cached, full


def bench_annotation_to_detection(timeout: float = 60.0, first_head_iters: int | None = None,
                                  novel: str = BENCH_CLASS) -> tuple[float, float, int, float]:
    """Seconds from an annotation of ``novel``'s first training photo to the first robot box of its class
    on one of its instances in the held-out photos (IoU >= 0.5; NaN if none within ``timeout``), to its
    first box anywhere, and to the head on the robot; and the head's bytes. ``first_head_iters``: the
    trainer's warm-up (default: the config's)."""
    from shared.wire.bus import Mailbox, open_session, put, subscribe
    from shared.config import load_config
    from shared.detection.model import load_checkpoint, read_bgr
    from shared.wire.protocol import Annotation, Detections, Frame, Keys, decode
    from services.base.trainer import core_from_config, run as run_trainer
    from services.robot.detector import OnboardDetector, run as run_detector
    import cv2
    import socket
    import tempfile

    shots, held = _images(novel)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    base_cfg = load_config(env={})
    router = open_session(base_cfg.zenoh, mode="router", listen=[endpoint], connect=[])
    tmp = tempfile.mkdtemp(prefix="airint-bench-")
    cfg = base_cfg.override({("zenoh", "connect"): [endpoint], ("bus", "robot_id"): "benchbot",
                             ("runtime", "state_dir"): tmp, ("detector", "score_thresh"): 0.3})
    if first_head_iters is not None:
        cfg = cfg.override({("trainer", "first_head_iters"): int(first_head_iters)})
    keys = Keys(cfg.bus.prefix)
    # the trainer as the config makes it (ratio, blend, calibration...), its standing base pool
    # (trainer.base_shots) cached before the annotation as a running trainer has it cached by then
    trainer = core_from_config(cfg.override({("trainer", "idle_after_iters"): 500}), model=load_checkpoint(CHECKPOINT),
                               image_root=aquarium_dir())
    while trainer.cache_base_image():
        pass
    robot = OnboardDetector(load_checkpoint(CHECKPOINT), "benchbot", 0.3)
    stops = [threading.Event(), threading.Event()]
    threads = [threading.Thread(target=run_trainer, args=(cfg, stops[0], trainer), daemon=True),
               threading.Thread(target=run_detector, args=(cfg, stops[1], robot), daemon=True)]
    for th in threads:
        th.start()
    probe = open_session(cfg.zenoh)
    dets = Mailbox()
    sub = subscribe(probe, keys.detections("benchbot"), dets)
    frames = []
    for im in held:
        ok, jpg = cv2.imencode(".jpg", read_bgr(im.path))
        frames.append((jpg.tobytes(), im))
    try:
        time.sleep(1.5)
        im = shots[0]
        boxes = [{"box": [float(c) for c in b], "label": l, "score": 1.0} for b, l in zip(im.boxes.tolist(), im.labels)]
        ann = Annotation("bench-0", "robot1", 0, os.path.relpath(im.path, aquarium_dir()), im.width, im.height,
                         boxes, time.time())
        t0 = time.monotonic()
        put(probe, keys.annotation(), ann.encode(), "control")
        latency, any_box, seq, t_head = float("nan"), float("nan"), 0, float("nan")
        while time.monotonic() - t0 < timeout:
            if robot.head_version and np.isnan(t_head):
                t_head = time.monotonic() - t0
            for _, p in dets.drain():
                d = decode(Detections, p)
                src = frames[d.seq % len(frames)][1]
                gt = truth_of(src.boxes.tolist(), src.labels, novel)
                for b in d.boxes:
                    if b["label"] != novel:
                        continue
                    if np.isnan(any_box):
                        any_box = time.monotonic() - t0
                    if np.isnan(latency) and on_instance(b["box"], gt):
                        latency = time.monotonic() - t0
            if not np.isnan(latency):
                break
            jpg, src = frames[seq % len(frames)]
            put(probe, keys.frame("benchbot"), Frame("benchbot", seq, time.time(), jpg, src.width, src.height).encode(),
                "frame")
            seq += 1
            time.sleep(0.2)  # a 5 fps camera
        from shared.detection.headsync import head_message
        from shared.detection.model import last_layer
        # as the trainer sends it: the slots that differ from the checkpoint's last layer
        head_bytes = len(head_message(last_layer(trainer.model), max(1, trainer.version), trainer.model_id,
                                      reference=trainer.reference).encode())
    finally:
        for s in stops:
            s.set()
        for th in threads:
            th.join(20)
        sub.undeclare()
        probe.close()
        router.close()
    return latency, any_box, head_bytes, t_head


def _delays(latency: float, any_box: float, t_head: float) -> dict:
    """bench_annotation_to_detection's seconds as results.json keeps them (None: no such box in 60 s)."""
    def s(v):
        return None if np.isnan(v) else round(v, 2)
    return {"annotation_to_detection_s": s(latency), "annotation_to_any_box_s": s(any_box),
            "annotation_to_robot_head_s": round(t_head, 2)}


def bench_detector(quick: bool = False) -> dict:
    """All detector figures (1 torch thread). Missing checkpoint or data set: ``{"skipped": why}``."""
    from shared.detection.model import CosineBoxPredictor, fold_batchnorm, last_layer, load_checkpoint, sync_crop_need
    from shared.detection.headsync import head_message

    if not CHECKPOINT.exists() or not aquarium_dir().exists():
        return {"skipped": f"needs {CHECKPOINT.name} (models/base/) and the aquarium data set"}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model = load_checkpoint(CHECKPOINT)
        shots, held = _images()
        out = {"input_size": model.config.input_size, "threads": 1}
        # the robot's detector folds the BatchNorms into the convs (shared.detection.model.fold_batchnorm)
        robot_model = copy.deepcopy(model)
        fold_batchnorm(robot_model)
        # as the robot does (OnboardDetector): a crop model crops only once a class is taught
        sync_crop_need(robot_model)
        sync_crop_need(model)
        from shared.config import load_config

        cam = load_config(env={}).camera  # the robot's detector sees the camera's frames, not the photos
        size = (cam.width, cam.height) if cam.width and cam.height else None
        out["frame_size"] = list(size) if size else None
        # a crop model embeds its best proposals' crops only once a class is taught (CropRoIPool):
        # the same robot model with one class imprinted from a training photo, in the same turns
        taught = _with_taught_class(robot_model, model, shots[0])
        folded, plain, with_class = bench_fps([robot_model, model, taught], held, 10 if quick else 30, size=size)
        out["detector_fps_320_1thread"] = round(folded, 2)
        out["detector_fps_320_1thread_unfolded"] = round(plain, 2)
        out["detector_fps_320_1thread_taught_class"] = round(with_class, 2)
        pool = taught.roi_heads.box_roi_pool  # _with_taught_class switched its crops on if it reads them
        out["detector_crops_per_frame_taught_class"] = pool.top if getattr(pool, "wanted", False) else 0
        cached, full = bench_finetune(model, shots + held, 50 if quick else 200)
        out["finetune_it_per_s"] = round(cached, 1)
        out["full_forward_it_per_s"] = round(full, 2)
        latency, any_box, head_bytes, t_head = bench_annotation_to_detection()
        out.update(_delays(latency, any_box, t_head))
        out["head_payload_bytes"] = head_bytes
        # every class an operator could teach this model, not only the stingray above: each from the first
        # training photo that shows it, on its own held-out photos (a fresh trainer and robot each)
        by_class = {}
        for c in novel_classes(model):
            if c == BENCH_CLASS:
                by_class[c] = _delays(latency, any_box, t_head)
            else:
                lat, anyb, _, th = bench_annotation_to_detection(novel=c)
                by_class[c] = _delays(lat, anyb, th)
        out["annotation_to_detection_by_class"] = by_class
        # the same with the bare imprint as the first head (trainer.first_head_iters = 0, the
        # behaviour before 2026-12-16): it scores half the frames without the class high, so since the
        # calibrated thresholds (2026-12-22) its own threshold is about 1 and its boxes wait for the next head
        latency, any_box, _, t_head = bench_annotation_to_detection(first_head_iters=0)
        out["bare_imprint"] = _delays(latency, any_box, t_head)
        own = last_layer(model)  # the model's own widths (a semantic model's last layer is wider)
        p20 = CosineBoxPredictor(own.in_features, [f"c{i}" for i in range(20)], novel_capacity=0, split=own.split)
        out["head_payload_bytes_20_classes_whole"] = len(head_message(p20, 1, "0123456789abcdef").encode())
        # what the trainer sends with 20 taught classes: their rows only (the base rows stay home)
        taught = copy.deepcopy(own)
        for i in range(20):
            taught.add_class(f"n{i}", torch.randn(own.in_features))
        out["head_payload_bytes_20_classes"] = len(head_message(taught, 1, "0123456789abcdef", reference=own).encode())
        return out
    finally:
        torch.set_num_threads(threads)


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(bench_detector(quick="--quick" in sys.argv), indent=1))
