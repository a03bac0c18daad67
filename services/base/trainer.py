"""``airint base trainer``: learn the operator's classes from their boxes and push the head to robots.

An annotation on ``{p}/base/annotation`` is applied once (by id): its image's frozen-part outputs
are cached, a class never seen before is imprinted at once, and the head goes out after
``trainer.first_head_iters`` fine-tuning steps (about 0.4 s; the bare imprint fires on half the
frames without the class); then the last layer is fine-tuned on the pool (weighted mixture:
annotated images ``r`` times as often as each image of the base pool: an N-shot set of every base
class, ``trainer.base_shots``, cached one image a pass once the trainer runs) and published every
``head_period_s`` while it changes. Each head carries a score threshold per taught class, calibrated on
``trainer.calibration_images`` base photos outside the pool (cached after it, one a pass): where at most
``calibration_false_alarms`` of them get a box of the class (shared.detection.calibrate); a head also goes
out when that calibration is cached, so the thresholds reach the robots though fine-tuning may have stopped;
a restarted trainer's first heads wait until enough of it is cached again (its robots hold calibrated heads).
A published taught row takes ``trainer.imprint_blend`` of its ImageNet part from the imprint of all its shots
(:meth:`TrainerCore.head_predictor`); the fine-tuning goes on from its own rows.
The head key is also a queryable, so a robot that
(re)starts pulls the latest. The pool is durable: annotations are kept in
``{state_dir}/trainer/``, together with the head version, and replayed on restart (the UI also
re-sends stored annotations when our liveliness token appears; ids make that harmless).
"""
from __future__ import annotations

import copy
import json
import logging
import random
import time
from pathlib import Path

import zenoh

from shared.wire.bus import Mailbox, RateMeter, declare_publisher, open_session, subscribe
from shared.config import ConfigError
from shared.detection.data import load_split
from shared.detection.calibrate import Calibration, detector_rows
from shared.detection.model import CosineBoxPredictor, last_layer, load_checkpoint, model_id, read_bgr, robot_view
from shared.detection.fewshot import (FineTuner, WeightedMixtureSampler, blend_imprint, cache_image, class_imprints,
                                     imprint, k_shot_images)
from shared.detection.headsync import head_message
from shared.paths import aquarium_dir, base_checkpoint
from shared.wire.protocol import Annotation, Keys, ProtocolError, TrainerStatus, decode
from services.runtime import Rejections, start_service, stop_event

log = logging.getLogger("trainer")


class TrainerCore:
    """The trainer's logic, free of Zenoh: feed it annotations, step it, ask it for heads."""

    def __init__(self, model, state_dir: Path | None, image_root: Path, ratio: float = 1.0, lr: float = 0.01,
                 batch: int = 4, idle_after_iters: int = 10000, head_dtype: str = "float16", seed: int = 0,
                 imprint: str = "centred", fixed: str = "base", regression: str = "base-mean",
                 calibration_false_alarms: float = 0.05, calibration_floor: float = 0.1,
                 calibration_min_images: int = 10, mirror_shots: bool = True, imprint_blend: float = 0.3):
        if imprint not in ("centred", "plain"):
            raise ConfigError(f"trainer.imprint must be \"centred\" or \"plain\", got {imprint!r}")
        if fixed not in ("base", "none"):
            raise ConfigError(f"trainer.fixed must be \"base\" or \"none\", got {fixed!r}")
        if regression not in ("base-mean", "train"):
            raise ConfigError(f"trainer.regression must be \"base-mean\" or \"train\", got {regression!r}")
        self.model = model.eval()
        self.model_id = model_id(model)
        self.base_classes = last_layer(model).class_names
        self.predictor = last_layer(model)
        # the checkpoint's own last layer, which every robot holds too: heads carry only the slots
        # that differ from it (shared.detection.headsync)
        self.reference = copy.deepcopy(self.predictor)
        self.image_root = Path(image_root)
        self.centred = imprint == "centred"
        self.mirror_shots = bool(mirror_shots)  # trainer.mirror_shots (shared.detection.fewshot.cache_image)
        if not 0.0 <= float(imprint_blend) <= 1.0:
            raise ConfigError(f"trainer.imprint_blend must be in [0, 1], got {imprint_blend!r}")
        self.imprint_blend = float(imprint_blend)  # trainer.imprint_blend (shared.detection.fewshot.blend_imprint)
        # background and base rows stay fixed (fixed = "base"): fine-tuning on a few K-shot base
        # images otherwise forgot the base classes (base AP 2.0 -> 0.4-0.8; docs/detector.md)
        frozen = [0] + [self.predictor.slot_of(c) for c in self.base_classes] if fixed == "base" else []
        self.ft = FineTuner(self.predictor, lr=lr, seed=seed, fixed_slots=frozen,
                            train_regression=regression == "train")
        self.sampler = WeightedMixtureSampler(ratio=ratio, seed=seed)
        self.batch, self.idle_after_iters, self.head_dtype = batch, idle_after_iters, head_dtype
        self.state_dir = Path(state_dir) if state_dir else None
        self.applied: set[str] = set()
        self.base_pending: list[tuple] = []  # (key, image, box indices) still to cache: queue_base_images
        self.pool_paths: set[str] = set()     # the pool's base images (never calibration photos)
        try:
            self.calibration = Calibration(calibration_false_alarms, calibration_floor, calibration_min_images,
                                           view=robot_view(model))
        except ValueError as e:
            raise ConfigError(f"trainer.calibration_*: {e}") from None
        self.calibration_pending: list = []   # base photos still to score for it: queue_calibration_images
        self.head_calibration = 0             # calibration photos the latest head's thresholds came from
        self.shots: dict[str, int] = {}
        self.version = 0
        self.iters_since_change = 0
        self.changed_since_publish = False
        self.annotations = 0
        self.bad = Rejections(log)
        self.state = "idle"
        if self.state_dir:
            (self.state_dir / "annotations").mkdir(parents=True, exist_ok=True)
            meta = self.state_dir / "head.json"
            if meta.exists():
                saved = json.loads(meta.read_text())
                if saved.get("model_id") == self.model_id:
                    self.version = int(saved.get("version", 0))

    @property
    def rejected(self) -> int:
        return self.bad.total

    # -- pool ----------------------------------------------------------------------------------
    def queue_base_images(self, images, shots: int, seed: int = 0) -> int:
        """Queue the base classes' K-shot set (the background every minibatch mixes in, and what
        keeps the base classes); :meth:`cache_base_image` caches them one at a time, so a trainer
        with a large pool serves annotations at once. Returns how many images were queued."""
        for c in self.base_classes:
            for i, idx in k_shot_images(images, c, shots, seed):
                self.base_pending.append((f"base:{i}:{c}", images[i], list(idx)))
                self.pool_paths.add(str(images[i].path))
        return len(self.base_pending)

    def queue_calibration_images(self, images, n: int, seed: int = 0) -> int:
        """Queue ``n`` base photos for the thresholds' calibration (:mod:`shared.detection.calibrate`),
        cached after the pool: photos with at least one base-class box (what their labels explain;
        one of a new class left unlabelled would only raise its threshold) and not in the pool (queue
        the pool first), drawn at random with ``seed``. Returns how many were queued."""
        cand = [im for im in images if len(im.labels) and str(im.path) not in self.pool_paths]
        random.Random(f"calibration-{seed}").shuffle(cand)
        self.calibration_pending.extend(cand[:max(0, int(n))])
        return min(len(cand), max(0, int(n)))

    @property
    def caching(self) -> bool:
        """Base images still queued for the pool or the calibration."""
        return bool(self.base_pending or self.calibration_pending)

    def cache_base_image(self) -> bool:
        """Cache the next queued base image into the pool, or once the pool is done into the
        calibration; False if none was left. An unreadable image is logged and skipped (the pool or
        the calibration is smaller, nothing else changes)."""
        if self.base_pending:
            (key, im, idx), into = self.base_pending.pop(0), "pool"
        elif self.calibration_pending:
            im, into = self.calibration_pending.pop(0), "calibration"
        else:
            return False
        try:
            img = read_bgr(im.path)
        except (ValueError, OSError) as e:
            log.warning("base image %s not readable, left out of the %s: %s", im.path, into, e)
            return True
        if into == "pool":
            self.add_base_caches([cache_image(self.model, img, im.boxes[idx], [im.labels[j] for j in idx], key=key,
                                              kind="base")])
        else:
            self.calibration.add(detector_rows(self.model, img))
        return True

    def add_base_caches(self, caches) -> None:
        """Put base images already cached (:func:`cache_image` on this model) into the pool."""
        for c in caches:
            self.ft.add(c)
            self.sampler.add(c.key, "base")

    def add_base_images(self, images, shots: int, seed: int = 0) -> int:
        """The base classes' K-shot set, cached now (:meth:`queue_base_images`); returns the images."""
        n = self.queue_base_images(images, shots, seed)
        while self.cache_base_image():
            pass
        return n

    def restore(self) -> int:
        """Replay the stored annotations (restart): the pool comes back, the version goes on."""
        if not self.state_dir:
            return 0
        n = 0
        for p in sorted((self.state_dir / "annotations").glob("*.msgpack"), key=lambda p: p.stat().st_mtime):
            n += self.on_annotation(str(p), p.read_bytes(), store=False) is not None
        return n

    def on_annotation(self, key: str, payload: bytes, store: bool = True) -> list[str] | None:
        """Apply an annotation once; returns the classes it imprinted (publish now if any), or None."""
        try:
            ann = decode(Annotation, payload)
        except ProtocolError as e:
            self.bad.reject("annotation", key, e)
            return None
        if ann.id in self.applied:
            return None
        path = Path(ann.image)
        path = path if path.is_absolute() else self.image_root / path
        try:
            img = read_bgr(path)
        except (ValueError, OSError) as e:
            self.bad.reject("annotation_image", key, ValueError(f"annotation {ann.id}: image {path} not readable: {e}"))
            return None
        if (img.shape[1], img.shape[0]) != (ann.width, ann.height):
            log.warning("annotation %s: image is %dx%d, annotation says %dx%d; boxes scaled", ann.id,
                        img.shape[1], img.shape[0], ann.width, ann.height)
        sx, sy = img.shape[1] / ann.width, img.shape[0] / ann.height
        boxes = [[b["box"][0] * sx, b["box"][1] * sy, b["box"][2] * sx, b["box"][3] * sy] for b in ann.boxes]
        labels = [b["label"] for b in ann.boxes]
        import numpy as np
        cache = cache_image(self.model, img, np.asarray(boxes, np.float32).reshape(-1, 4), labels,
                            key=f"ann:{ann.id}", kind="novel", mirror=self.mirror_shots)
        self.state = "imprinting"
        imprinted = []
        for lab in sorted(set(labels)):
            if self.predictor.slot_of(lab) is None:
                # grows the layer when full; centred on this image's background RoIs
                imprint(self.predictor, lab, cache.gt_features(lab),
                        cache.background_features() if self.centred else None)
                imprinted.append(lab)
            self.shots[lab] = self.shots.get(lab, 0) + labels.count(lab)
        self.ft.add(cache)
        self.sampler.add(cache.key, "novel")
        self.applied.add(ann.id)
        self.annotations += 1
        self.iters_since_change = 0
        self.changed_since_publish = True
        if store and self.state_dir:
            safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in ann.id)[:120]
            tmp = self.state_dir / "annotations" / f".{safe}.tmp"
            tmp.write_bytes(payload)
            tmp.replace(self.state_dir / "annotations" / f"{safe}.msgpack")
        log.info("annotation %s: %d boxes %s%s", ann.id, len(labels), sorted(set(labels)),
                 f"; imprinted {imprinted}" if imprinted else "")
        return imprinted

    # -- fine-tuning -------------------------------------------------------------------------------
    def wants_training(self) -> bool:
        return bool(self.sampler.novel) and self.iters_since_change < self.idle_after_iters

    def train(self, seconds: float = 0.1, max_iters: int | None = None) -> int:
        """Fine-tune for about ``seconds`` (at most ``max_iters`` steps); returns iterations done."""
        n, end = 0, time.perf_counter() + seconds
        self.state = "training"
        while time.perf_counter() < end and self.wants_training() and (max_iters is None or n < max_iters):
            self.ft.step(self.sampler.sample(self.batch))
            self.iters_since_change += 1
            self.changed_since_publish = True
            n += 1
        if not self.wants_training():
            self.state = "idle"
        return n

    # -- heads -------------------------------------------------------------------------------------
    def taught(self) -> list[str]:
        return [c for c in self.predictor.class_names if c not in self.base_classes]

    def calibration_news(self) -> bool:
        """The calibration has been cached since the latest head, which a taught class would want:
        publish a head, or its robots keep boxing it at the old threshold until the next annotation."""
        return (not self.calibration_pending and self.calibration.ready and bool(self.taught())
                and self.head_calibration < len(self.calibration.photos))

    def calibration_coming(self) -> bool:
        """Too few calibration photos cached for thresholds, but enough queued: a head with a taught class
        sent now would carry none, and the robots would box the class at their own threshold until the
        next head (the service's loop holds a restarted trainer's first heads back meanwhile)."""
        c = self.calibration
        return not c.ready and len(c.photos) + len(self.calibration_pending) >= c.min_images

    def head_predictor(self) -> CosineBoxPredictor:
        """The last layer as the robots get it: the fine-tuned rows of the taught classes with
        ``imprint_blend`` of their ImageNet part from their imprint over every shot so far
        (:func:`~shared.detection.fewshot.blend_imprint`); a copy, the fine-tuning goes on from its own rows."""
        caches = [c for c in self.ft.pool.values() if c.kind == "novel"]
        imprints = class_imprints(caches, self.taught(), self.predictor, self.centred) if self.imprint_blend else {}
        return blend_imprint(self.predictor, imprints, self.imprint_blend)

    def calibrate(self, head: CosineBoxPredictor) -> dict[str, float]:
        """Set and return the taught classes' thresholds calibrated for ``head`` (:meth:`head_predictor`;
        {} while the calibration has fewer than its ``min_images`` photos: the robots then box them at
        their own threshold)."""
        head.score_thresholds = self.calibration.thresholds(head, self.taught())
        self.predictor.score_thresholds = dict(head.score_thresholds)  # the status shows them
        return dict(head.score_thresholds)

    def next_head(self) -> bytes:
        """The last layer as the next head version (encoded HeadUpdate, :meth:`head_predictor`), with
        the taught classes' thresholds calibrated for it (:meth:`calibrate`); persists the version."""
        head = self.head_predictor()
        self.calibrate(head)
        self.head_calibration = len(self.calibration.photos)
        self.version += 1
        msg = head_message(head, self.version, self.model_id, self.head_dtype, self.ft.iteration,
                           reference=self.reference)
        payload = msg.encode()
        self.changed_since_publish = False
        if self.state_dir:
            tmp = self.state_dir / "head.json.tmp"
            tmp.write_text(json.dumps({"version": self.version, "model_id": self.model_id}))
            tmp.replace(self.state_dir / "head.json")
            (self.state_dir / "head.msgpack.tmp").write_bytes(payload)
            (self.state_dir / "head.msgpack.tmp").replace(self.state_dir / "head.msgpack")
        return payload

    def status(self, it_per_s: float = 0.0) -> TrainerStatus:
        loss = self.ft.last_loss
        return TrainerStatus(stamp=time.time(), state=self.state, iteration=self.ft.iteration,
                             loss=float(loss) if loss == loss else 0.0, head_version=self.version,
                             model_id=self.model_id, classes={k: float(v) for k, v in self.shots.items()},
                             pool_images=len(self.ft.pool), it_per_s=float(it_per_s), annotations=self.annotations,
                             thresholds=dict(self.predictor.score_thresholds),
                             calibration_images=len(self.calibration.photos),
                             bad_messages=self.bad.total)


def queue_base_pool(core: TrainerCore, t) -> int:
    """Queue the base pool that the config's trainer section names (``base_dataset``, default the
    aquarium set if present; ``base_splits``; ``base_shots``), then the calibration photos
    (``calibration_images``, from the same images); returns the pool's images queued (0: none)."""
    dataset = t.base_dataset or (str(aquarium_dir()) if aquarium_dir().exists() else "")
    if not dataset or (t.base_shots <= 0 and t.calibration_images <= 0):
        return 0
    images, _ = load_split(dataset, t.base_splits, keep=core.base_classes)
    queued = core.queue_base_images(images, t.base_shots) if t.base_shots > 0 else 0
    core.queue_calibration_images(images, t.calibration_images)
    return queued


def core_from_config(cfg, model=None, keep_state: bool = True, image_root: Path | None = None) -> TrainerCore:
    """The trainer ``cfg.trainer`` describes, its base pool and calibration photos queued. ``model``: instead of
    ``trainer.checkpoint``; ``keep_state`` False: no annotations or head versions kept (the research probes);
    ``image_root``: where annotation image paths are relative to, instead of the configured one."""
    t = cfg.trainer
    model = model if model is not None else load_checkpoint(base_checkpoint(t.checkpoint), cfg.backbone.weights)
    image_root = image_root or t.image_root or cfg.base.data_dir or "var/base"
    state = Path(cfg.runtime.state_dir) / "trainer" if keep_state else None
    core = TrainerCore(model, state, Path(image_root), t.ratio, t.lr, t.batch, t.idle_after_iters,
                       t.head_dtype, imprint=t.imprint, fixed=t.fixed,
                       regression=t.regression, calibration_false_alarms=t.calibration_false_alarms,
                       calibration_floor=t.calibration_floor, mirror_shots=t.mirror_shots,
                       imprint_blend=t.imprint_blend)
    queued = queue_base_pool(core, t)
    if queued or core.calibration_pending:
        log.info("base pool: %d images (%d-shot per base class), then %d calibration photos, cached while the "
                 "trainer runs", queued, t.base_shots, len(core.calibration_pending))
    return core


def run(cfg, stop, core: TrainerCore | None = None) -> int:
    """The trainer until ``stop`` is set (tests pass their own event and core)."""
    keys, t = Keys(cfg.bus.prefix), cfg.trainer
    core = core or core_from_config(cfg)
    latest = {"head": None}
    if core.state_dir and (core.state_dir / "head.msgpack").exists() and core.version:
        latest["head"] = (core.state_dir / "head.msgpack").read_bytes()
    warmup = max(0, int(t.first_head_iters))
    # A class's bare imprint fires on about half the frames without it; a few fine-tuning steps
    # against the pool's background take that away (docs/detector.md, "The first head"). So a
    # head with a new class goes out after ``warmup`` iterations, not at once; until then the
    # robots keep the head they have (and a query gets the last one published).
    def first_head_due() -> int | None:
        """The fine-tuning iteration at which a head with a new class goes out; None: at once."""
        return core.ft.iteration + warmup if warmup and core.wants_training() else None

    # A restarted trainer's robots hold a head calibrated before the restart, and its calibration
    # photos are cached anew (about 0.75 s each): its first heads wait for enough of them, as an
    # uncalibrated head would have the robots box the taught classes at their own, far lower threshold
    # (the blended rows score high on much that is not the class). A trainer's first start keeps its
    # first head fast instead: its robots have nothing of the class to lose.
    def holding() -> bool:
        return bool(restored) and core.calibration_coming()

    def first_head_or_now() -> int | None:
        """first_head_due, or the current iteration (no more steps) while a head must wait for the calibration."""
        due = first_head_due()
        return core.ft.iteration if due is None and holding() else due

    first_head_at: int | None = None   # the pending head's iteration (first_head_due)
    warm_from = 0                      # the iteration its steps against the whole pool count from
    restored = core.restore()
    if restored:
        log.info("restored %d annotations; head version %d", restored, core.version)
        first_head_at, warm_from = first_head_or_now(), core.ft.iteration
        if first_head_at is None:
            latest["head"] = core.next_head()  # put once the session is open
    annotations = Mailbox()

    def on_query(query: zenoh.Query) -> None:  # reply with bytes we already hold: never blocks
        if latest["head"] is not None:
            query.reply(keys.head(), latest["head"])

    with open_session(cfg.zenoh) as session:
        sub = subscribe(session, keys.annotation(), annotations)
        queryable = session.declare_queryable(keys.head(), on_query)
        head_pub = declare_publisher(session, keys.head(), "weights")
        status_pub = declare_publisher(session, keys.trainer_status(), "status")
        token = session.liveliness().declare_token(keys.alive("base", "trainer"))
        if latest["head"] is not None:
            head_pub.put(latest["head"])
        log.info("model %s; listening on %s; head on %s", core.model_id, keys.annotation(), keys.head())
        meter, last_pub, last_status = RateMeter(), time.monotonic(), 0.0
        # Heads cross the radio link, and fine-tuning changes them less and less once the pool
        # stops changing: the period doubles after each periodic head, back to head_period_s
        # when an annotation arrives (issue 17's byte budget; docs/detector.md).
        period = t.head_period_s

        def publish(why: str) -> None:
            nonlocal last_pub
            latest["head"] = core.next_head()
            head_pub.put(latest["head"])
            last_pub = time.monotonic()
            own = core.predictor.score_thresholds
            log.info("head v%d published (%s)%s", core.version, why,
                     f"; thresholds {', '.join(f'{c} {v:.2f}' for c, v in own.items())}" if own else "")

        while not stop.is_set():
            # the base pool is cached one image a pass (one cache_image), between annotations and steps;
            # the calibration photos not while a new class waits for its first head (due in about 0.4 s)
            # unless that head waits for them (holding: a restarted trainer), the pool's images even then,
            # and that head's warm-up counts from the whole pool: fine-tuned against part of it, the first
            # head would be another than the trainer's (a trainer annotated within seconds of its start)
            pooling = bool(core.base_pending)
            if (first_head_at is None or pooling or holding()) and core.cache_base_image():
                if pooling and not core.base_pending:
                    log.info("base pool cached: %d images", sum(c.kind == "base" for c in core.ft.pool.values()))
                    if first_head_at is not None:  # the same warm-up, counted from the whole pool
                        first_head_at, warm_from = core.ft.iteration + first_head_at - warm_from, core.ft.iteration
                elif not core.caching:
                    log.info("calibration cached: %d photos", len(core.calibration.photos))
            for key, payload in annotations.drain():
                imprinted = core.on_annotation(key, payload)
                if imprinted is not None:
                    period = t.head_period_s
                if imprinted:  # a new class: its first head goes out soon
                    first_head_at, warm_from = first_head_or_now(), core.ft.iteration
                    if first_head_at is None:
                        publish("imprint")
            # a new class trains while the pool is still being cached; a first head held for the
            # calibration waits with exactly its warm-up steps (none beyond them)
            left = None if first_head_at is None else first_head_at - core.ft.iteration
            if core.wants_training() and (left is None or left > 0 or core.base_pending):
                for _ in range(core.train(0.1, None if left is None else max(1, left))):
                    meter.tick()
            elif not core.caching:
                annotations.wait(0.1)
            now = time.monotonic()
            if first_head_at is not None and not core.base_pending and not holding() \
                    and (core.ft.iteration >= first_head_at or not core.wants_training()):
                steps = core.ft.iteration - warm_from
                first_head_at = None
                publish(f"new class, {steps} iterations against the whole pool; loss {core.ft.last_loss:.3f}")
            elif first_head_at is None and core.calibration_news():
                publish(f"calibration cached: {len(core.calibration.photos)} photos")
            elif core.changed_since_publish and first_head_at is None and now - last_pub >= period:
                period = min(2 * period, max(t.head_period_s, t.head_period_max_s))
                publish(f"iteration {core.ft.iteration}, loss {core.ft.last_loss:.3f}; next in {period:.0f} s")
            if now - last_status >= t.status_period_s:
                status_pub.put(core.status(meter.rate()).encode())
                last_status = now
        token.undeclare()
        queryable.undeclare()
        sub.undeclare()
    log.info("stopped at head version %d", core.version)
    return 0


def main(cfg) -> int:
    start_service("trainer", cfg)
    return run(cfg, stop_event())
