"""``airint replay export``: write a mission replay (frames or video, COCO boxes, ground truth).

Its flags (--out, --dataset/--seed/--size/--boring/--interesting/--max-images/--splits, --video)
are ``cli/args.py``'s ``replay_export``; :func:`replay_from_args` turns them into the replay and
:func:`run` writes it.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.data.datasets import load_dataset
from shared.data.replay import MissionReplay

PROG = "airint replay export"
_SYNTHETIC_WORDS = ("synthetic", "none")


def _names(values: list[str] | None) -> list[str] | None:
    """Accept both ``--boring fish shark`` and ``--boring fish,shark``."""
    if values is None:
        return None
    return [n.strip() for v in values for n in v.split(",") if n.strip()]


def replay_from_args(args: argparse.Namespace) -> MissionReplay:
    """Build the replay the shared flags describe.

    An explicit ``--dataset`` that does not exist is an error (``FileNotFoundError``), never a
    silent switch to the synthetic stream; only the *default* location falls back.
    """
    kw = dict(size=tuple(getattr(args, "size", None) or (320, 320)), seed=int(getattr(args, "seed", 0) or 0),
              boring_classes=_names(getattr(args, "boring", None)),
              interesting_classes=_names(getattr(args, "interesting", None)),
              max_images=getattr(args, "max_images", None))
    splits = _names(getattr(args, "splits", None))
    ds = getattr(args, "dataset", None)
    if ds is None:
        return MissionReplay.default(splits=splits, **kw)
    if str(ds).strip().lower() in _SYNTHETIC_WORDS:
        return MissionReplay(None, **kw)
    return MissionReplay(load_dataset(Path(ds), splits=splits), **kw)


def run(args: argparse.Namespace) -> int:
    """Export; one summary line on stdout, or one error line on stderr and exit code 2."""
    try:
        if not 1 <= int(args.jpeg_quality) <= 100:
            raise ValueError(f"--jpeg-quality must be 1..100, got {args.jpeg_quality}")
        if not float(args.fps) > 0:
            raise ValueError(f"--fps must be > 0, got {args.fps}")
        rep = replay_from_args(args)
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out} exists and is not a folder")
        out.mkdir(parents=True, exist_ok=True)
        media = out / ("mission.mp4" if args.video else "frames")
        rep.write_frames(media, jpeg_quality=int(args.jpeg_quality), fps=float(args.fps))
        rep.write_coco(out / "boxes.coco.json")
        rep.write_ground_truth(out / "interesting.txt")
    except (FileNotFoundError, ValueError, OSError, RuntimeError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    src = "SYNTHETIC stream (no data set found)" if rep.synthetic else f"data set {rep.dataset.root}"
    failed = f", {rep.decode_failures} unreadable source images" if rep.decode_failures else ""
    print(f"replay export: {len(rep)} frames, {len(rep.interesting_frames())} interesting, {src}, "
          f"seed {rep.seed}, {rep.size[0]}x{rep.size[1]}{failed} -> {media}, {out / 'boxes.coco.json'}, "
          f"{out / 'interesting.txt'}")
    return 0
