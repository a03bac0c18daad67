"""Mission replay: a temporally coherent robot camera stream, with ground truth, from real photos.

Why: the on-board novelty filter and the human-in-the-loop UI need a stream that *behaves* like
a robot's camera (consecutive frames are nearly identical, the view drifts and zooms, long
stretches of nothing new, an occasional interesting object) and whose ground truth is known
exactly.  We get that from a detection data set: every source photo becomes a short camera move
(a crop window panning/zooming smoothly across it), images with only "boring" classes (default
``fish``) fill long stretches, and images that show other classes come occasionally.  Each
source box is carried through the crop, so per-frame boxes and the list of interesting frames
are exact.

Everything is deterministic by ``seed`` (same seed + same data -> byte-identical frames, boxes
and ground truth) and pure: no network, no writes except the explicit ``write_*`` methods.
Without a data set the same API serves a clearly labelled procedural stream
("SYNTHETIC STREAM - no data set found", :mod:`shared.data.synthetic`) so the demo still runs.

The data set (YOLO or COCO) is read by :func:`shared.data.datasets.load_dataset`, with image
sizes from file headers, so a replay's plan (frame count, boxes, ground truth) is built without
decoding any image; pixels are decoded by :func:`shared.data.images.read_image` on demand.
"""
from __future__ import annotations

import bisect
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from shared.data.datasets import Dataset, DatasetImage, load_dataset
from shared.data.images import read_image
from shared.data.synthetic import SYNTHETIC_LABEL, SYNTHETIC_OVERLAY, render_scene, seed_word, synthetic_dataset

__all__ = ["MissionReplay", "ReplayFrame", "Segment", "replay_from_config"]

_DEFAULT_BORING = ("fish",)
_NOISE_PAD = 64


# ----------------------------------------------------------------------------------------------
# Frame overlay
# ----------------------------------------------------------------------------------------------
def _draw_overlay(img: np.ndarray, text: str) -> None:
    h, w = img.shape[:2]
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 1.0, 1)
    scale = max(0.2, min(0.5, 0.92 * w / tw))
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    org = (max(2, (w - tw) // 2), th + 5)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


# ----------------------------------------------------------------------------------------------
# Replay
# ----------------------------------------------------------------------------------------------
@dataclass
class ReplayFrame:
    """One camera frame: BGR uint8 image, boxes in output pixels with their class names, and
    whether it shows an interesting class (the ground truth)."""

    index: int
    image: np.ndarray
    boxes: list[tuple[float, float, float, float]]
    labels: list[str]
    source: str
    interesting: bool
    class_ids: list[int] = field(default_factory=list)
    segment: int = 0


@dataclass(frozen=True)
class Segment:
    """One source image's camera move: frames ``start .. start+count-1``.

    ``windows[k] = (x0, y0, w, h)``: the crop of frame ``start+k`` in source pixels; the frame is
    that window scaled to the output size (output = (source - (x0, y0)) * out_w / w).
    """

    image_index: int
    start: int
    count: int
    interesting_source: bool
    windows: np.ndarray
    blur: float
    noise: float


def _parse_gap(gap) -> tuple[str, float, float]:
    """``(lo, hi)`` / int -> ("gap", lo, hi) boring images between interesting ones;
    float in (0, 1) -> ("p", p, 0): each image interesting with probability p."""
    bad = ValueError(f"interesting_gap must be (lo, hi), an int or a probability in (0, 1), not {gap!r}")
    if isinstance(gap, bool):
        raise bad
    if isinstance(gap, float):
        if 0 < gap < 1:
            return "p", float(gap), 0.0
        if not gap.is_integer():
            raise bad
        lo = hi = int(gap)
    elif isinstance(gap, (int, np.integer)):
        lo = hi = int(gap)
    else:
        try:
            lo, hi = (int(v) for v in gap)
        except (TypeError, ValueError):
            raise bad from None
    if lo < 0 or hi < lo:
        raise ValueError(f"interesting_gap must satisfy 0 <= lo <= hi, got {(lo, hi)}")
    return "gap", float(lo), float(hi)


class MissionReplay:
    """A deterministic robot-camera stream over a data set (or a synthetic one).

    The whole plan (image order, camera windows, per-frame boxes, ground truth) is built at
    construction from labels and image headers only; pixels are produced on demand.  Frames of
    one source image are consecutive and only the current source image is cached, so iterating
    costs one decode per source image and random access decodes as needed.  Not thread-safe
    (the one-image cache is shared): give each thread its own replay.

    Ordering: sources with any ``interesting_classes`` box are "interesting", all others
    (including images without boxes) are boring.  The stream is runs of boring images, each run
    followed by one interesting image; run lengths are drawn uniformly from ``interesting_gap``
    ``(lo, hi)`` (or, with a float ``p``, each image is interesting with probability ``p``).
    Interesting images are picked round-robin over their classes so rare classes show up too.
    The stream ends when the boring images run out (each used ``boring_reuse`` times, each time
    with a fresh camera move), so with few boring images only some interesting ones are used.
    """

    fps: float = 10.0

    def __init__(self, dataset: Dataset | str | Path | None = None, size: tuple[int, int] = (320, 320),
                 seed: int = 0, boring_classes: Sequence[str] | None = None,
                 interesting_classes: Sequence[str] | None = None,
                 frames_per_image: tuple[int, int] = (8, 15), interesting_gap=(5, 10),
                 max_images: int | None = None, splits: Sequence[str] | None = None,
                 boring_reuse: int = 1, min_visible: float = 0.25, min_side: float = 4.0,
                 blur: tuple[float, float] = (0.3, 0.9), noise: tuple[float, float] = (1.0, 3.0)):
        self.seed = int(seed)
        self._sw = seed_word(seed)
        w, h = (int(v) for v in size)
        if w < 8 or h < 8:
            raise ValueError(f"size must be at least 8x8, got {w}x{h}")
        self.size = (w, h)
        fl, fh = (int(v) for v in frames_per_image)
        if fl < 1 or fh < fl:
            raise ValueError(f"frames_per_image must satisfy 1 <= lo <= hi, got {frames_per_image}")
        if max_images is not None and int(max_images) < 1:
            raise ValueError(f"max_images must be >= 1, got {max_images}")
        if int(boring_reuse) < 1:
            raise ValueError(f"boring_reuse must be >= 1, got {boring_reuse}")
        gap_mode = _parse_gap(interesting_gap)

        if dataset is None:
            dataset = synthetic_dataset(self.seed)
        elif isinstance(dataset, (str, Path)):
            dataset = load_dataset(dataset, splits=splits)
        elif splits is not None and dataset.format != "synthetic":
            keep = set(splits) | ({"val"} if "valid" in splits else set()) | ({"valid"} if "val" in splits else set())
            imgs = [im for im in dataset.images if im.split in keep]
            if not imgs:
                raise ValueError(f"no images of splits {list(splits)} in {dataset.root}")
            dataset = Dataset(dataset.class_names, imgs, dataset.root, dataset.format, dataset.warnings,
                              dataset.skipped, dataset.dropped_boxes, dataset.scenes)
        if not dataset.images:
            raise ValueError(f"data set {dataset.root} has no images")
        self.dataset = dataset
        self.synthetic = dataset.format == "synthetic"
        self.class_names = list(dataset.class_names)

        names = self.class_names
        if boring_classes is None:
            boring = [c for c in _DEFAULT_BORING if c in names]
        else:
            boring = [str(c).strip() for c in ([boring_classes] if isinstance(boring_classes, str) else boring_classes)]
            self._check_names(boring, "boring")
        if interesting_classes is None:
            interesting = [c for c in names if c not in boring]
        else:
            interesting = [str(c).strip() for c in
                           ([interesting_classes] if isinstance(interesting_classes, str) else interesting_classes)]
            self._check_names(interesting, "interesting")
            both = sorted(set(boring) & set(interesting))
            if both:
                raise ValueError(f"classes both boring and interesting: {both}")
        self.boring_classes = tuple(boring)
        self.interesting_classes = tuple(interesting)
        self._interesting_ids = np.array(sorted(names.index(c) for c in interesting), dtype=np.int64)
        self.min_visible = float(min_visible)
        self.min_side = float(min_side)
        self.warnings: list[str] = list(dataset.warnings)
        self.decode_failures = 0
        self._failed_segments: set[int] = set()

        ss = np.random.SeedSequence([self._sw, 0x4D52])
        order_rng, cam_rng = (np.random.default_rng(s) for s in ss.spawn(2))
        order = self._order(order_rng, gap_mode, int(boring_reuse), max_images)
        self._build_plan(order, cam_rng, (fl, fh), blur, noise)
        self._noise_bank = np.random.default_rng([self._sw, 0x4E42]).standard_normal(
            (h + _NOISE_PAD, w + _NOISE_PAD, 3), dtype=np.float32)
        self._cache_key: int | None = None
        self._cache_img: np.ndarray | None = None
        self._cache_f = (1.0, 1.0)
        n_src = len({s.image_index for s in self.segments})
        if self.synthetic:
            self.description = (f"{SYNTHETIC_LABEL}: procedural stream, {len(self)} frames from {n_src} scenes, "
                                f"{len(self._interesting_list)} interesting (seed {self.seed})")
        else:
            self.description = (f"mission replay of {dataset.format.upper()} data set {dataset.root}: "
                                f"{len(self)} frames from {n_src} of {len(dataset.images)} images, "
                                f"{len(self._interesting_list)} interesting (seed {self.seed})")

    # -- construction helpers ---------------------------------------------------------------
    def _check_names(self, given: list[str], what: str) -> None:
        unknown = [c for c in given if c not in self.class_names]
        if unknown:
            raise ValueError(f"unknown {what} class(es) {unknown}; the data set has {self.class_names}")

    @classmethod
    def default(cls, seed: int = 0, **kw) -> "MissionReplay":
        """The aquarium set (``shared.paths.aquarium_dir()``, env ``AIRINT_DATASET``) if it exists,
        else the synthetic stream -- so demos run on machines without the data."""
        from shared.paths import aquarium_dir

        path = aquarium_dir()
        if path.exists():
            return cls(load_dataset(path, splits=kw.pop("splits", None)), seed=seed, **kw)
        kw.pop("splits", None)
        return cls(None, seed=seed, **kw)

    def _order(self, rng: np.random.Generator, gap_mode, reuse: int, max_images: int | None) -> list[int]:
        ids = self._interesting_ids
        interesting_src, boring_src = [], []
        cls_of: dict[int, set[int]] = {}
        for k, im in enumerate(self.dataset.images):
            cs = {b[0] for b in im.boxes} & set(ids.tolist())
            if cs:
                interesting_src.append(k)
                cls_of[k] = cs
            else:
                boring_src.append(k)
        boring: list[int] = []
        if boring_src:
            for _ in range(reuse):
                boring.extend(int(v) for v in rng.permutation(boring_src))
        # round-robin over interesting classes, each with its own shuffled pool
        shuffled = [int(v) for v in rng.permutation(interesting_src)] if interesting_src else []
        pools = {int(c): [k for k in shuffled if int(c) in cls_of[k]] for c in ids}
        used: set[int] = set()
        turn: list[int] = []  # classes still to serve in this round

        def next_interesting() -> int | None:
            while True:
                while turn:
                    pool = pools[turn.pop()]
                    while pool and pool[-1] in used:
                        pool.pop()
                    if pool:
                        used.add(pool[-1])
                        return pool.pop()
                live = [c for c, p in pools.items() if any(k not in used for k in p)]
                if not live:
                    return None
                turn.extend(int(c) for c in rng.permutation(live))

        limit = max_images if max_images is not None else 1 << 62
        seq: list[int] = []
        if not boring:
            while len(seq) < limit:
                k = next_interesting()
                if k is None:
                    break
                seq.append(k)
            return seq
        bi = 0
        mode, a, b = gap_mode
        while len(seq) < limit and bi < len(boring):
            if mode == "gap":
                run = int(rng.integers(int(a), int(b) + 1))
                take = boring[bi:bi + run][: limit - len(seq)]
                seq.extend(take)
                bi += len(take)
                if len(take) < run:
                    break  # boring images (or the limit) ran out mid-run: end on boring
            else:
                if rng.random() >= a:
                    seq.append(boring[bi])
                    bi += 1
                    continue
            if len(seq) < limit:
                k = next_interesting()
                if k is None:
                    seq.extend(boring[bi:][: limit - len(seq)])
                    break
                seq.append(k)
        return seq

    def _build_plan(self, order: list[int], rng: np.random.Generator, fpi: tuple[int, int],
                    blur: tuple[float, float], noise: tuple[float, float]) -> None:
        ow, oh = self.size
        ar = ow / oh
        segs: list[Segment] = []
        self._frame_boxes: list[np.ndarray] = []
        self._frame_cls: list[np.ndarray] = []
        interesting_flags: list[bool] = []
        start = 0
        for k in order:
            im = self.dataset.images[k]
            n = int(rng.integers(fpi[0], fpi[1] + 1))
            wins = self._camera_move(rng, im.width, im.height, ar, n)
            seg = Segment(k, start, n, bool({b[0] for b in im.boxes} & set(self._interesting_ids.tolist())),
                          wins, float(rng.uniform(*blur)), float(rng.uniform(*noise)))
            segs.append(seg)
            src = np.array([b[1:] for b in im.boxes], dtype=np.float64).reshape(-1, 4)
            cls = np.array([b[0] for b in im.boxes], dtype=np.int64)
            for x0, y0, ww, wh in wins:
                s = ow / ww
                t = (src - np.array([x0, y0, x0, y0])) * s
                c = t.copy()
                c[:, [0, 2]] = np.clip(c[:, [0, 2]], 0, ow)
                c[:, [1, 3]] = np.clip(c[:, [1, 3]], 0, oh)
                tw, th = t[:, 2] - t[:, 0], t[:, 3] - t[:, 1]
                cw, ch = c[:, 2] - c[:, 0], c[:, 3] - c[:, 1]
                keep = (cw >= self.min_side) & (ch >= self.min_side) & (cw * ch >= self.min_visible * tw * th)
                self._frame_boxes.append(c[keep])
                self._frame_cls.append(cls[keep])
                interesting_flags.append(bool(np.isin(cls[keep], self._interesting_ids).any()))
            start += n
        self.segments: tuple[Segment, ...] = tuple(segs)
        self._starts = [s.start for s in segs]
        self._n = start
        self._interesting = np.array(interesting_flags, dtype=bool)
        self._interesting_list = [int(i) for i in np.flatnonzero(self._interesting)]

    @staticmethod
    def _camera_move(rng: np.random.Generator, W: int, H: int, ar: float, n: int) -> np.ndarray:
        """Crop windows ``(x0, y0, w, h)`` for a smooth pan and/or zoom with the output aspect.

        Zoom is interpolated geometrically and the centre linearly; since both end windows lie
        inside the image, every intermediate one does too (geometric <= arithmetic mean).
        """
        fw = min(float(W), H * ar)
        kind = ("pan", "zoom_in", "zoom_out", "pan_zoom")[int(rng.integers(4))]
        if kind == "pan":
            z0 = z1 = rng.uniform(1.2, 1.6)
        elif kind == "zoom_in":
            z0, z1 = rng.uniform(1.0, 1.15), rng.uniform(1.35, 1.7)
        elif kind == "zoom_out":
            z0, z1 = rng.uniform(1.35, 1.7), rng.uniform(1.0, 1.15)
        else:
            z0, z1 = rng.uniform(1.0, 1.6), rng.uniform(1.0, 1.6)
        w0, w1 = fw / z0, fw / z1
        h0, h1 = w0 / ar, w1 / ar

        def centre(w, h):
            return np.array([rng.uniform(w / 2, W - w / 2), rng.uniform(h / 2, H - h / 2)])

        def clamp(c, w, h):
            return np.array([min(max(c[0], w / 2), W - w / 2), min(max(c[1], h / 2), H - h / 2)])

        c0 = centre(w0, h0)
        ang = rng.uniform(0, 2 * math.pi)
        mag = rng.uniform(0.15, 0.35) * w0 if kind in ("pan", "pan_zoom") else rng.uniform(0.0, 0.06) * w0
        d = mag * np.array([math.cos(ang), math.sin(ang)])
        a, b = clamp(c0 + d, w1, h1), clamp(c0 - d, w1, h1)
        c1 = a if np.linalg.norm(a - c0) >= np.linalg.norm(b - c0) else b
        t = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
        ws = np.exp((1 - t) * math.log(w0) + t * math.log(w1))
        hs = ws / ar
        cs = (1 - t)[:, None] * c0 + t[:, None] * c1
        x0 = np.clip(cs[:, 0] - ws / 2, 0, W - ws)
        y0 = np.clip(cs[:, 1] - hs / 2, 0, H - hs)
        return np.stack([x0, y0, ws, hs], axis=1)

    # -- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[ReplayFrame]:
        for i in range(self._n):
            yield self.frame(i)

    def __getitem__(self, i: int) -> ReplayFrame:
        return self.frame(i)

    def _segment_of(self, i: int) -> int:
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"frame {i} out of range (0..{self._n - 1})")
        return bisect.bisect_right(self._starts, i) - 1

    def window(self, i: int) -> tuple[float, float, float, float]:
        """Crop window ``(x0, y0, x1, y1)`` of frame ``i`` in source-image pixels."""
        seg = self.segments[self._segment_of(i)]
        x0, y0, w, h = seg.windows[(i % self._n) - seg.start]
        return float(x0), float(y0), float(x0 + w), float(y0 + h)

    def source_of(self, i: int) -> DatasetImage:
        """The data set image that frame ``i`` is a view of."""
        return self.dataset.images[self.segments[self._segment_of(i)].image_index]

    def interesting_frames(self) -> list[int]:
        """Ground truth: indices of frames showing at least one interesting-class box."""
        if not self._failed_segments:
            return list(self._interesting_list)
        bad = self._failed_frame_mask()
        return [i for i in self._interesting_list if not bad[i]]

    def _failed_frame_mask(self) -> np.ndarray:
        bad = np.zeros(self._n, dtype=bool)
        for si in self._failed_segments:
            s = self.segments[si]
            bad[s.start:s.start + s.count] = True
        return bad

    def boxes(self, i: int) -> tuple[list[tuple[float, float, float, float]], list[int]]:
        """Boxes and class ids of frame ``i`` without rendering it."""
        si = self._segment_of(i)
        i %= self._n
        if si in self._failed_segments:
            return [], []
        return ([tuple(float(v) for v in b) for b in self._frame_boxes[i]],  # type: ignore[misc]
                [int(c) for c in self._frame_cls[i]])

    def _source_image(self, si: int) -> np.ndarray | None:
        if self._cache_key == si:
            return self._cache_img
        seg = self.segments[si]
        im = self.dataset.images[seg.image_index]
        if self.synthetic:
            img = render_scene(self.dataset.scenes[seg.image_index])  # type: ignore[index]
        else:
            img = read_image(im.path)
        if img is None:
            self._cache_key, self._cache_img = si, None
            if si not in self._failed_segments:
                self._failed_segments.add(si)
                self.decode_failures += 1
                msg = f"{im.path}: could not decode; frames {seg.start}..{seg.start + seg.count - 1} are placeholders"
                self.warnings.append(msg)
                warnings.warn(msg, UserWarning, stacklevel=3)
            return None
        fx, fy = img.shape[1] / im.width, img.shape[0] / im.height
        # Pre-shrink big photos once (INTER_AREA) so the per-frame warp never downsamples > 2x.
        s_min = self.size[0] / float(seg.windows[:, 2].max())
        g = min(1.0, 2.0 * s_min / max(fx, fy))
        if g < 0.999:
            nw, nh = max(1, round(img.shape[1] * g)), max(1, round(img.shape[0] * g))
            img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
            fx, fy = nw / im.width, nh / im.height
        self._cache_key, self._cache_img, self._cache_f = si, img, (fx, fy)
        return img

    def frame(self, i: int) -> ReplayFrame:
        """Frame ``i`` (same bytes whether reached by iteration or random access)."""
        si = self._segment_of(i)
        i %= self._n
        seg = self.segments[si]
        ow, oh = self.size
        src = self._source_image(si)
        if src is None:
            img = np.full((oh, ow, 3), 40, np.uint8)
            _draw_overlay(img, "UNREADABLE SOURCE IMAGE")
            return ReplayFrame(i, img, [], [], str(self.dataset.images[seg.image_index].path), False, [], si)
        fx, fy = self._cache_f
        x0, y0, ww, _ = seg.windows[i - seg.start]
        s = ow / ww
        sx, sy = s / fx, s / fy
        # pixel-centre convention: continuous u_out = (u_src - x0) * s, index = u - 0.5
        M = np.array([[sx, 0.0, s * (0.5 / fx - x0) - 0.5],
                      [0.0, sy, s * (0.5 / fy - y0) - 0.5]], dtype=np.float64)
        img = cv2.warpAffine(src, M, (ow, oh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        if seg.blur > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), seg.blur)
        # sensor noise: a per-frame random window of a seeded noise bank (~10x cheaper than
        # drawing 300k normals per frame, and still different in every frame)
        dy, dx = np.random.default_rng([self._sw, 0x4E5A, i]).integers(0, _NOISE_PAD, 2)
        out = img.astype(np.float32)
        out += np.float32(seg.noise) * self._noise_bank[dy:dy + oh, dx:dx + ow]
        out += np.float32(0.5)
        img = np.clip(out, 0, 255, out=out).astype(np.uint8)
        if self.synthetic:
            _draw_overlay(img, SYNTHETIC_OVERLAY)
        cls = self._frame_cls[i]
        return ReplayFrame(
            index=i,
            image=img,
            boxes=[tuple(float(v) for v in b) for b in self._frame_boxes[i]],  # type: ignore[misc]
            labels=[self.class_names[int(c)] for c in cls],
            source="synthetic" if self.synthetic else str(self.dataset.images[seg.image_index].path),
            interesting=bool(self._interesting[i]),
            class_ids=[int(c) for c in cls],
            segment=si,
        )

    # -- output --------------------------------------------------------------------------------
    def write_ground_truth(self, path: str | Path) -> Path:
        """Interesting frame indices, one a line (the SubT ground-truth format)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{i}\n" for i in self.interesting_frames()), encoding="utf-8")
        return path

    def write_coco(self, path: str | Path) -> Path:
        """Per-frame boxes as COCO JSON (image ``id`` = frame index + 1, ``file_name``
        ``frame_%06d.jpg``, category ``id`` = class index + 1); ``load_dataset`` reads it back."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        ow, oh = self.size
        bad = self._failed_frame_mask() if self._failed_segments else None
        images, anns = [], []
        for i in range(self._n):
            images.append({"id": i + 1, "file_name": f"frame_{i:06d}.jpg", "width": ow, "height": oh,
                           "frame_index": i, "interesting": bool(self._interesting[i]) and not (bad is not None and bad[i]),
                           "source": "synthetic" if self.synthetic else str(self.source_of(i).path)})
            if bad is not None and bad[i]:
                continue
            for (x1, y1, x2, y2), c in zip(self._frame_boxes[i], self._frame_cls[i]):
                w, h = float(x2 - x1), float(y2 - y1)
                anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": int(c) + 1,
                             "bbox": [round(float(x1), 4), round(float(y1), 4), round(w, 4), round(h, 4)],
                             "area": round(w * h, 4), "iscrowd": 0})
        cats = [{"id": k + 1, "name": n, "supercategory": "interesting" if n in self.interesting_classes
                 else "boring"} for k, n in enumerate(self.class_names)]
        doc = {"info": {"description": self.description, "seed": self.seed, "synthetic": self.synthetic},
               "images": images, "annotations": anns, "categories": cats}
        path.write_text(json.dumps(doc, indent=None, separators=(",", ":")), encoding="utf-8")
        return path

    def write_frames(self, path: str | Path, jpeg_quality: int = 90, fps: float | None = None) -> Path:
        """All frames as ``frame_%06d.jpg`` in a folder, or as a video if ``path`` ends with
        ``.mp4`` (mp4v) or ``.avi`` (MJPG)."""
        path = Path(path)
        ext = path.suffix.lower()
        if ext in (".mp4", ".avi"):
            path.parent.mkdir(parents=True, exist_ok=True)
            fourcc = cv2.VideoWriter.fourcc(*("mp4v" if ext == ".mp4" else "MJPG"))
            vw = cv2.VideoWriter(str(path), fourcc, float(fps or self.fps), self.size)
            if not vw.isOpened():
                raise RuntimeError(f"{path}: cannot open a video writer ({'mp4v' if ext == '.mp4' else 'MJPG'})")
            try:
                for fr in self:
                    vw.write(fr.image)
            finally:
                vw.release()
            return path
        if path.suffix and not path.is_dir():
            raise ValueError(f"{path}: expected a folder or a .mp4/.avi path")
        path.mkdir(parents=True, exist_ok=True)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        for fr in self:
            out = path / f"frame_{fr.index:06d}.jpg"
            if not cv2.imwrite(str(out), fr.image, params):
                raise OSError(f"{out}: could not write frame")
        return path


def replay_from_config(cfg, size: tuple[int, int] | None = None) -> MissionReplay:
    """The mission replay the ``[replay]`` section describes (synthetic if no data set is found)."""
    from shared.config import ConfigError

    r, cam = cfg.replay, cfg.camera
    size = size or (cam.width or 320, cam.height or 320)
    kw = dict(size=size, seed=r.seed, boring_classes=tuple(r.boring),
              interesting_classes=tuple(r.interesting) or None, max_images=r.max_images or None)
    if r.dataset:
        if not Path(r.dataset).exists():
            raise ConfigError(f"replay.dataset: {r.dataset} does not exist")
        return MissionReplay(load_dataset(r.dataset), **kw)
    return MissionReplay.default(**kw)
