"""Trainer and onboard detector over real Zenoh: annotation -> imprint -> head -> robot detects.

Uses the committed base checkpoint and the aquarium photos (skipped if either is missing).
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses
import threading
import time

import cv2
import msgpack
import numpy as np
import pytest
import torch

from shared.detection.boxes import on_instance, truth_of
from shared.wire.bus import Mailbox, open_session, put, subscribe, wait_until
from shared.config import load_config
from shared.detection.data import load_split
from shared.detection.model import last_layer, load_checkpoint, model_id
from shared.detection.headsync import head_message, predictor_from_head
from shared.paths import aquarium_dir, base_checkpoint
from shared.wire.protocol import (Annotation, Detections, Frame, HeadUpdate, Keys, SceneAck, Status, TrainerStatus,
                             decode)
from services.base.trainer import TrainerCore, run as run_trainer
from services.robot.detector import OnboardDetector, run as run_detector
from tests.badinput import OVERSIZED, bad_payloads
from tests.procs import Service, free_port

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]
CKPT = os.environ.get("AIRINT_TEST_CHECKPOINT") or base_checkpoint()
KEYS = Keys("airint")
ROBOT = "testbot"
NOVEL = "stingray"

if not os.path.exists(CKPT) or not aquarium_dir().exists():
    pytest.skip("needs the committed base checkpoint and the aquarium data set", allow_module_level=True)
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def images():
    train, _ = load_split(str(aquarium_dir()), ["train"], keep=[NOVEL])
    valid, _ = load_split(str(aquarium_dir()), ["valid"], keep=[NOVEL])
    shots = [im for im in train if NOVEL in im.labels][:3]
    held_out = [im for im in valid if NOVEL in im.labels][:6]
    return shots, held_out


@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(load_config(env={}).zenoh, mode="router", listen=[endpoint], connect=[])
    yield endpoint
    session.close()


class Running:
    """A service's ``run(cfg, stop, core)`` in a thread."""

    def __init__(self, fn, cfg, core):
        self.core, self.stop = core, threading.Event()
        self.thread = threading.Thread(target=fn, args=(cfg, self.stop, core), daemon=True)
        self.thread.start()

    def close(self):
        self.stop.set()
        self.thread.join(20)
        assert not self.thread.is_alive()


def annotation(im, i: int) -> Annotation:
    boxes = [{"box": [float(c) for c in b], "label": l, "score": 1.0} for b, l in zip(im.boxes.tolist(), im.labels)]
    rel = os.path.relpath(im.path, aquarium_dir())
    return Annotation(f"ann-{i}", "robot1", i, rel, im.width, im.height, boxes, time.time())


def frame(im, seq: int) -> Frame:
    img = cv2.imread(im.path)
    ok, jpg = cv2.imencode(".jpg", img)
    return Frame(ROBOT, seq, time.time(), jpg.tobytes(), img.shape[1], img.shape[0])


def test_annotation_to_robot_head_with_restarts(router, images, tmp_path):
    shots, held_out = images
    cfg = load_config(env={}).override({("zenoh", "connect"): [router], ("bus", "robot_id"): ROBOT,
                                        ("runtime", "state_dir"): str(tmp_path), ("trainer", "head_period_s"): 1.0,
                                        ("detector", "score_thresh"): 0.3})

    def trainer_core():
        core = TrainerCore(load_checkpoint(CKPT), tmp_path / "trainer", aquarium_dir(), idle_after_iters=300)
        base_images, _ = load_split(str(aquarium_dir()), ["train"], keep=core.base_classes)
        core.queue_calibration_images(base_images, 12)  # cached in the loop, one a pass (the default is 120)
        return core

    probe = open_session(cfg.zenoh)
    dets, heads = Mailbox(), Mailbox()
    subs = [subscribe(probe, KEYS.detections(ROBOT), dets), subscribe(probe, KEYS.head(), heads)]
    trainer = Running(run_trainer, cfg, trainer_core())
    robot = Running(run_detector, cfg, OnboardDetector(load_checkpoint(CKPT), ROBOT, 0.3))
    try:
        assert robot.core.model_id == trainer.core.model_id
        time.sleep(1.0)
        t0 = time.monotonic()
        put(probe, KEYS.annotation(), annotation(shots[0], 0).encode(), "control")
        assert wait_until(lambda: robot.core.head_version >= 1, 20), "the imprinted head did not reach the robot"
        imprint_latency = time.monotonic() - t0
        assert NOVEL in robot.core.informed
        put(probe, KEYS.annotation(), annotation(shots[0], 0).encode(), "control")  # the same id again: no-op
        # the robot goes away; more shots arrive; a restarted robot pulls the latest head by query
        robot.close()
        for i, im in enumerate(shots[1:], start=1):
            put(probe, KEYS.annotation(), annotation(im, i).encode(), "control")
        assert wait_until(lambda: trainer.core.annotations == len(shots) and trainer.core.version >= 3, 30)
        robot = Running(run_detector, cfg, OnboardDetector(load_checkpoint(CKPT), ROBOT, 0.3))
        v_now = trainer.core.version
        assert wait_until(lambda: robot.core.head_version >= v_now, 20), "restarted robot did not pull the head"
        # a trainer restart keeps the pool and continues the version sequence
        assert wait_until(lambda: not trainer.core.wants_training(), 60)
        v_before = trainer.core.version
        trainer.close()
        trainer = Running(run_trainer, cfg, trainer_core())
        assert wait_until(lambda: trainer.core.annotations == len(shots), 30)
        # the replayed pool's head goes out after trainer.first_head_iters steps, as a new version, and
        # only once enough calibration photos are cached again for its class's threshold: meanwhile the
        # robot keeps the head it has (an uncalibrated one would be boxed at the robot's own threshold)
        seen = [decode(HeadUpdate, p) for _, p in heads.drain()]
        assert wait_until(lambda: seen.extend(decode(HeadUpdate, p) for _, p in heads.drain())
                          or any(m.version > v_before for m in seen), 60)
        first = min((m for m in seen if m.version > v_before), key=lambda m: m.version)
        assert NOVEL in predictor_from_head(first, robot.core.reference).score_thresholds, "restarted head uncalibrated"
        assert trainer.core.shots[NOVEL] == sum(im.labels.count(NOVEL) for im in shots)
        assert wait_until(lambda: robot.core.head_version == trainer.core.version, 20)
        # once its calibration photos are cached the trainer sends a head with the class's threshold, though
        # fine-tuning may have stopped by then (shared.detection.calibrate)
        assert wait_until(lambda: not trainer.core.caching and NOVEL in robot.core.thresholds, 60), \
            (trainer.core.caching, trainer.core.predictor.score_thresholds, robot.core.thresholds)
        assert robot.core.thresholds == pytest.approx(trainer.core.predictor.score_thresholds, abs=1e-3)
        # heads on the wire are valid and small; versions are increasing
        versions = [m.version for m in seen] + [decode(HeadUpdate, p).version for _, p in heads.drain()]
        assert versions and versions == sorted(versions)
        print(f"annotation -> imprinted head on the robot: {imprint_latency:.2f} s")
        # the robot runs the taught head on held-out photos: their detections carry its version and
        # the taught class. Whether it boxes the held-out stingrays is a rate, not a guarantee, and
        # below issue 16's target (about 10 % of the photos showing a novel class at the robot's
        # threshold): `make bench` ("annotation -> first robot box") and `airint eval fsod` measure
        # it; docs/detector.md, "Novel classes that keep what ImageNet knows".
        dets.drain()
        v_synced = robot.core.head_version
        for seq, im in enumerate(held_out[:3]):
            put(probe, KEYS.frame(ROBOT), frame(im, seq).encode(), "frame")
            assert wait_until(lambda: robot.core.frames > seq, 20), f"held-out frame {seq} was not detected on"
        got = {}
        assert wait_until(lambda: got.update({d.seq: d for d in (decode(Detections, p) for _, p in dets.drain())})
                          or len(got) == 3, 10), sorted(got)
        assert all(v_synced <= d.head_version <= trainer.core.version for d in got.values())   # it trains on
        assert all(NOVEL in d.informed and NOVEL in d.thresholds for d in got.values())
        boxes = [b for d in got.values() for b in d.boxes if b["label"] == NOVEL]
        on = [b for d in got.values() for b in d.boxes if b["label"] == NOVEL and
              on_instance(b["box"], truth_of(held_out[d.seq].boxes.tolist(), held_out[d.seq].labels, NOVEL))]
        print(f"held-out {NOVEL} photos: {len(boxes)} {NOVEL} boxes on 3 frames, {len(on)} on an instance")
    finally:
        robot.close()
        trainer.close()
        for s in subs:
            s.undeclare()
        probe.close()


@pytest.mark.parametrize("warmup", [0, 150])
def test_a_new_class_first_head_comes_after_the_warmup_steps(router, images, tmp_path, warmup):
    """The bare imprint fires on about half the frames without the class (docs/detector.md), so
    by default a head with a new class goes out only after ``trainer.first_head_iters`` steps."""
    shots, _ = images
    cfg = load_config(env={}).override({("zenoh", "connect"): [router], ("runtime", "state_dir"): str(tmp_path),
                                        ("trainer", "head_period_s"): 60.0, ("trainer", "first_head_iters"): warmup})
    probe = open_session(cfg.zenoh)
    heads = Mailbox()
    sub = subscribe(probe, KEYS.head(), heads)
    core = TrainerCore(load_checkpoint(CKPT), tmp_path / "trainer", aquarium_dir(), idle_after_iters=2000)
    trainer = Running(run_trainer, cfg, core)
    try:
        time.sleep(1.0)
        put(probe, KEYS.annotation(), annotation(shots[0], 0).encode(), "control")
        got = []
        assert wait_until(lambda: got.extend(decode(HeadUpdate, p) for _, p in heads.drain()) or got, 20), \
            "no head after the annotation"
        first = got[0]
        assert first.version == 1 and NOVEL in first.slot_names
        if warmup:
            assert first.iteration == warmup    # exactly the warm-up, then out (head_period_s is 60 s)
        else:
            assert first.iteration == 0         # the bare imprint, at once
    finally:
        trainer.close()
        sub.undeclare()
        probe.close()


def test_a_first_head_is_fine_tuned_against_the_whole_pool_even_right_after_the_start(router, images, tmp_path):
    """An annotation that arrives while the base pool is still being cached: the pool's images are cached
    before its first head, whose warm-up steps all run against the whole pool (the calibration waits)."""
    from services.base.trainer import queue_base_pool

    shots, _ = images
    warmup = 50
    cfg = load_config(env={}).override({("zenoh", "connect"): [router], ("runtime", "state_dir"): str(tmp_path),
                                        ("trainer", "head_period_s"): 60.0, ("trainer", "first_head_iters"): warmup,
                                        ("trainer", "calibration_images"): 4})

    class Recording(TrainerCore):
        def on_annotation(self, key, payload, store=True):
            self.pending_at_annotation = len(self.base_pending)
            return super().on_annotation(key, payload, store)

        def cache_base_image(self):
            done = super().cache_base_image()
            if done and not self.base_pending and not hasattr(self, "pool_done_at"):
                self.pool_done_at = self.ft.iteration
            return done

        def next_head(self):
            self.heads.append((len(self.base_pending), self.ft.iteration))
            return super().next_head()

    core = Recording(load_checkpoint(CKPT), tmp_path / "trainer", aquarium_dir(), idle_after_iters=2000)
    core.heads = []
    assert queue_base_pool(core, cfg.trainer) == len(core.base_pending) > 2
    probe = open_session(cfg.zenoh)
    heads = Mailbox()
    sub = subscribe(probe, KEYS.head(), heads)
    trainer = Running(run_trainer, cfg, core)
    try:
        time.sleep(1.0)  # the subscriptions meet; the pool's ~8 images take ~0.3 s each
        put(probe, KEYS.annotation(), annotation(shots[0], 0).encode(), "control")
        got = []
        assert wait_until(lambda: got.extend(decode(HeadUpdate, p) for _, p in heads.drain()) or got, 30), \
            "no head after the annotation"
        assert core.pending_at_annotation > 0, "the pool was cached before the annotation: nothing was tested"
        pending, iteration = core.heads[0]
        assert pending == 0 and got[0].iteration == iteration == core.pool_done_at + warmup
    finally:
        trainer.close()
        sub.undeclare()
        probe.close()


# -- bad input: real service processes, every subscribed key, every kind of bad payload --------
STATUS_FAST = {"AIRINT__RUNTIME__STATUS_PERIOD_S": "0.2", "AIRINT__TRAINER__STATUS_PERIOD_S": "0.2"}


class StatusProbe:
    """The latest counters a service publishes: its ``status`` (``service`` given) or the trainer status."""

    def __init__(self, session, key: str, service: str | None = None):
        self.service, self.box, self.latest = service, Mailbox(), {}
        self.sub = subscribe(session, key, self.box)

    def get(self, name: str) -> float:
        for _, p in self.box.drain():
            if self.service is None:
                self.latest = decode(TrainerStatus, p).to_wire()
            elif (st := decode(Status, p)).service == self.service:
                self.latest = st.counters
        return self.latest.get(name, -1)


def test_detector_survives_bad_heads_replies_statuses_and_frames(router, images):
    """Robot detector process: airint/model/head samples and query replies, trainer status, frames."""
    model = load_checkpoint(CKPT)
    mid = model_id(model)
    good_head = head_message(last_layer(model), 1, mid)
    heads = {**bad_payloads(good_head.encode()),
             "bad_checksum": dataclasses.replace(good_head, checksum="0" * 64).encode(),
             "other_model": head_message(last_layer(model), 1, "another-model").encode()}
    n_decode_errors = len(heads) - 2                      # checksum and model id are checked when applying
    probe = open_session(load_config(env={}).zenoh, connect=[router])
    replies = list(heads.values())                        # the fake trainer answers each head query with one

    def on_query(q):
        if replies:
            q.reply(KEYS.head(), replies.pop(0))
        else:
            q.reply_err(b"no head for you")

    queryable = probe.declare_queryable(KEYS.head(), on_query)
    status = StatusProbe(probe, KEYS.status(ROBOT), "detector")
    dets = Mailbox()
    det_sub = subscribe(probe, KEYS.detections(ROBOT), dets)
    det = Service("detector", ["robot", "detector", "--robot-id", ROBOT, "--connect", router],
                  {**STATUS_FAST, "AIRINT__DETECTOR__HEAD_REQUERY_S": "60"})

    counter = status.get
    try:
        assert det.wait_for_output("frames of", 60), det.output
        # query replies: the start query takes the first; each newer announced head_version one more
        for version in range(1, len(heads) + 1):
            assert wait_until(lambda: counter("heads_rejected") >= version, 10), (version, det.output)
            put(probe, KEYS.trainer_status(), TrainerStatus(time.time(), "idle", head_version=version + 1).encode(),
                "status")
        assert not replies and counter("head_version") == 0
        # an error reply is counted, and nothing else happens
        put(probe, KEYS.trainer_status(), TrainerStatus(time.time(), "idle", head_version=len(heads) + 2).encode(),
            "status")
        assert wait_until(lambda: counter("head_query_errors") == 1, 10), det.output
        # the same heads published on the key
        for payload in heads.values():
            put(probe, KEYS.head(), payload, "weights")
        assert wait_until(lambda: counter("heads_rejected") == 2 * len(heads), 15), det.output
        assert wait_until(lambda: counter("bad_messages") == 2 * n_decode_errors, 5), det.output
        # trainer status and frames are latest-wins slots: one at a time, each counted before the next
        expected = 2 * n_decode_errors
        bad_frame = Frame(ROBOT, 1, time.time(), b"\xff\xd8notajpeg", 10, 10).encode()
        for key, good in ((KEYS.trainer_status(), TrainerStatus(time.time(), "idle", head_version=1).encode()),
                          (KEYS.frame(ROBOT), frame(images[1][0], 0).encode())):
            extra = {"not_a_jpeg": bad_frame} if key == KEYS.frame(ROBOT) else {}
            for kind, payload in {**bad_payloads(good), **extra}.items():
                put(probe, key, payload, "status")
                expected += 1
                assert wait_until(lambda: counter("bad_messages") == expected, 10), (key, kind, det.output)
        assert det.alive()
        assert (counter("bad_head"), counter("bad_trainer_status"), counter("bad_frame")) == (2 * n_decode_errors, 6, 7)
        for kind in ("head", "trainer_status", "frame"):
            assert f"rejected {kind}" in det.output
        assert "checksum mismatch" in det.output and "another-model" in det.output
        # and good input still works: a real head is applied, a real frame detected
        put(probe, KEYS.head(), good_head.encode(), "weights")
        assert wait_until(lambda: counter("head_version") == 1 and counter("heads_applied") == 1, 10), det.output
        dets.drain()
        put(probe, KEYS.frame(ROBOT), frame(images[1][0], 5).encode(), "frame")
        assert dets.wait(20), det.output
        assert [decode(Detections, p).seq for _, p in dets.drain()] == [5]
        assert counter("bad_messages") == expected and det.alive()
    finally:
        det.stop()
        queryable.undeclare()
        det_sub.undeclare()
        status.sub.undeclare()
        probe.close()
    assert det.proc.returncode == 0, det.output


def test_trainer_survives_bad_annotations_and_odd_head_queries(router, images, tmp_path):
    """Base trainer process: airint/base/annotation, and its airint/model/head queryable."""
    shots, _ = images
    good = annotation(shots[0], 0)
    bad = {**bad_payloads(good.encode()),
           "missing_image": dataclasses.replace(good, id="ann-missing", image="no/such/image.jpg").encode(),
           "box_outside": msgpack.packb({**good.to_wire(), "id": "ann-out", "width": 10, "height": 10})}
    probe = open_session(load_config(env={}).zenoh, connect=[router])
    status = StatusProbe(probe, KEYS.trainer_status())
    heads = Mailbox()
    head_sub = subscribe(probe, KEYS.head(), heads)
    trainer = Service("trainer", ["base", "trainer", "--connect", router, "--state-dir", str(tmp_path),
                                  "--image-root", str(aquarium_dir())],
                      {**STATUS_FAST, "AIRINT__TRAINER__BASE_SHOTS": "0"})
    odd_queries = [(KEYS.head(), b"\xc1"), (KEYS.head(), OVERSIZED), (KEYS.head() + "?;;&&=x=;", b""),
                   (KEYS.head() + "?version=notanumber", SceneAck(ROBOT, 1).encode()), ("airint/**", None),
                   ("airint/model/*", b"")]

    def ask_all() -> list[list[bytes]]:
        return [[r.ok.payload.to_bytes() for r in probe.get(sel, payload=payload, timeout=5) if r.ok is not None]
                for sel, payload in odd_queries]

    try:
        assert trainer.wait_for_output("listening on", 60), trainer.output
        assert ask_all() == [[]] * len(odd_queries)           # no head yet: no answer, and no harm done
        for payload in bad.values():
            put(probe, KEYS.annotation(), payload, "control")
        assert wait_until(lambda: status.get("bad_messages") == len(bad), 15), trainer.output
        assert status.get("annotations") == 0 and status.get("head_version") == 0 and trainer.alive()
        assert "rejected annotation #" in trainer.output and "rejected annotation_image" in trainer.output
        # a real annotation afterwards is accepted: imprinted, a head published
        put(probe, KEYS.annotation(), good.encode(), "control")
        assert heads.wait(20), trainer.output
        assert decode(HeadUpdate, heads.drain()[0][1]).version == 1
        assert wait_until(lambda: status.get("annotations") == 1, 10), trainer.output
        # every odd query now gets exactly one valid head
        answers = ask_all()
        assert [len(a) for a in answers] == [1] * len(odd_queries), trainer.output
        assert all(decode(HeadUpdate, a[0]).version >= 1 for a in answers)
        assert status.get("bad_messages") == len(bad) and trainer.alive()
    finally:
        trainer.stop()
        head_sub.undeclare()
        status.sub.undeclare()
        probe.close()
    assert trainer.proc.returncode == 0, trainer.output
